# CAPE example frame with OpenCV calibration -> env3d_torch.data.readers.read_cape(**keys except name).
name: cape                  # dataset selector (not a reader argument)
path: ${oc.env:ENV3D_DATA,../shared/data}/cape_example  # folder with depth_N.png, rgb_N.png, calib_params.xml
index: 0                    # frame number N of depth_N.png / rgb_N.png
depth_scale: 1000.0         # raw depth units per metre (millimetres: 1000)
with_color: true            # colour each depth pixel by projecting it into the RGB camera (R, t, K_rgb)
