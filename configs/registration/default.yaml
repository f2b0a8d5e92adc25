# register(frames_a, frames_b, method, init, threads, frir, icp) -- env3d_torch.registration.register
method: icp      # "icp" (default: wins on TUM fr1_rpy, docs/results_registration.md), "frir" (the source's FRIR), "frir+icp"
init: null       # optional (B,4,4) initial T_ab; null: pose_a^-1 pose_b from Frames.pose_guess if both have one, else identity
threads: 1       # torch intra-op threads while registering (1: fastest on a shared CPU); null keeps the global setting
frir: null       # keyword overrides of the FRIR stage for method "frir+icp" (keys of frir.yaml)
icp: null        # keyword overrides of the ICP stage for method "frir+icp" (keys of icp.yaml)
still_t: 0.0005  # frir+icp: keep FRIR's standstill result where it found (almost) no information points and ICP moved < still_t (m)
still_r: 0.00035 # ... and < still_r (rad, 0.02 deg)
