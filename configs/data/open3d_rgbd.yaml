# Open3D RGB-D sample (depth/, color/, trajectory.log GT, odometry.log) -> env3d_torch.data.readers.read_open3d_rgbd(**keys except name).
name: open3d_rgbd           # dataset selector (not a reader argument)
path: ${oc.env:ENV3D_DATA,../shared/data}/open3d_rgbd  # the sample folder
depth_scale: 1000.0         # raw depth units per metre (millimetre PNGs: 1000)
intrinsics: null            # null = camera_primesense.json (525/525/319.5/239.5) | fr1 | default | [fx, fy, cx, cy] px
with_color: true            # load the JPG colour images
max_frames: null            # int: keep the first N frames; null = all (5)
