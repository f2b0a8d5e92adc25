# Normals stage (env3d_torch.normals.normals(frames, method=..., **cfg[method])); SPEC 4.1/4.2.
# Keys under each method are exactly the keyword arguments of normals_nnb / normals_integral /
# normals_pca. Defaults chosen on the noisy 30-degree wall at 1.5 m (docs/results_normals.md).
method: nnb            # nnb | integral | pca
num_threads: 1         # torch intra-op threads during the call (null = leave torch's setting); 1 is fastest on a shared CPU
nnb:
  radius: 3            # search radius r of the ordered mask (Algorithm 1), pixels; source: tunable, no value given
  s_f: 1               # frame step, pixels (1 = every frame)
  s_p: 1               # point step along a frame, pixels (1 = every point: full 7x7 window)
  z_th: 0.05           # depth gate |z_q - z_p| < z_th, metres
  compile: false       # torch.compile fast path (same normals): null = auto (no-grad frames >= 100k px, the function default), true = any size, false = eager. The pipeline computes normals only for a few preview PNGs, where the 10-60 s first compile costs more than it saves
integral:
  window: 7            # smoothing box side, pixels (odd); support is (2*window-1)^2
  depth_change_factor: 0.02  # adjacent-pixel depth jump threshold relative to depth (PCL max_depth_change_factor)
pca:
  radius: 3            # pixels, as nnb
  s_f: 1               # pixels
  s_p: 1               # pixels
  z_th: 0.05           # metres
  min_neighbors: 3     # fewest gated neighbours (without p) for a normal, count
