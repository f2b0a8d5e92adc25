# env3d-torch root config. One group per stage; override any key on the command line, e.g.
#   env3d run data=tum data.path=/path/to/rgbd_dataset_freiburg1_xyz data.max_frames=100 out=outputs/xyz
#   env3d run extra_config=outputs/tune/best.yaml ...      (merge a YAML written by `env3d tune`)
defaults:
  - data: synthetic          # synthetic | tum | ...
  - filters: structured_light  # structured_light | tof | default
  - optional normals: default
  - optional registration: default
  - optional segmentation: default
  - optional refine: default
  - map: default
  - pipeline: default
  - tune: default
  - _self_

out: outputs/run            # output folder
seed: 0                     # seed of every random choice (synthetic data, RANSAC, tuning)
extra_config: null          # path of a YAML merged on top of this config (e.g. DIR/best.yaml from `env3d tune`)
device: cpu                 # torch device for every stage
