# PCL organized Kinect clouds (.pcd) -> env3d_torch.data.readers.read_pcl_organized(**keys except name).
name: pcl                   # dataset selector (not a reader argument)
paths: ${oc.env:ENV3D_DATA,../shared/data}/pcl_organized  # a .pcd file, a list of files, or a folder (all *.pcd)
intrinsics: fit             # fit (least squares from the organized xyz, exact) | kinect (525/525/319.5/239.5) | [fx, fy, cx, cy] px
with_color: true            # attach the rgb field as colour
