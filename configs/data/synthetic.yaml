# Synthetic labelled scene sequence -> env3d_torch.data.synthetic.make_preset(preset, view, seed) +
# render_sequence(scene, kind=trajectory, n=n_frames, sensor=sensor). Seed: the root `seed`.
#   env3d run data=synthetic data.preset=table data.view=far data.sensor=tof
name: synthetic             # dataset selector read by the runner
preset: kitchen             # kitchen | table | office | cupboard (the source's 4 scenes)
view: near                  # near (every surface <= 1.8 m deep) | far (<= 3.0 m)
height: 480                 # image rows (pixels); intrinsics = default_K(height, width): 525/525/319.5/239.5 at 640x480
width: 640                  # image columns (pixels)
trajectory: pan_tilt        # pan_tilt | orbit | random_walk | standstill (30 Hz)
n_frames: 30                # number of frames
sensor: structured_light    # structured_light (sigma = 1.425e-3 z^2 m, 1/5000 m steps, grazing holes > 80 deg, 7.5 cm shadows) | tof | null (exact depth)
