# TUM RGB-D layout sequence (Sturm et al. 2012) -> env3d_torch.data.tum.TumSequence(**keys except name).
#   env3d run data=tum data.path=/path/to/rgbd_dataset_freiburg1_xyz data.max_frames=100 out=outputs/xyz
name: tum                   # dataset selector read by the runner (not a TumSequence argument)
path: ${oc.env:ENV3D_DATA,../shared/data}/tum_fr1_rpy  # folder with depth.txt [rgb.txt, groundtruth.txt]
depth_scale: 5000.0         # raw depth units per metre (TUM: 5000; Kinect/Open3D mm files: 1000)
intrinsics: null            # fr1 | fr2 | fr3 | default | [fx, fy, cx, cy] pixels; null = from the folder name (fr1/freiburg1 ...), else default 525/525/319.5/239.5
max_difference: 0.02        # seconds; depth-colour association tolerance (TUM associate.py default 0.02)
max_frames: null            # int: keep the first N (associated) depth frames; null = all
with_color: false           # load rgb.txt images (keeps only depth frames with an associated colour frame)
gt_mode: nearest            # nearest | interpolate: ground-truth pose per depth frame (nearest stamp / lerp+slerp)
invalid_value: null         # raw depth value meaning "missing" besides 0; null = only 0
