# icp_register(depth_a, depth_b, K, init, ...) -- projective point-to-plane ICP (KinectFusion style)
init: null                  # optional (B,4,4) initial T_ab (identity when null)
n_levels: 3                 # pyramid levels used (coarsest = finest_level + n_levels - 1)
finest_level: 2             # finest level = input / 2**finest_level (2: 160x120 for 640x480); upper bound, see min_level_width
iterations: [2, 1, 4]       # Gauss-Newton iterations per level, finest first
d_max: [0.05, 0.1, 0.2]     # correspondence distance gate per level, finest first (m; source's ICP baseline: 0.2 m)
alpha_th: 30.0              # normal compatibility gate (deg between target normal and rotated source normal), < 90
huber_delta: 0.003          # Huber scale of the point-to-plane residual (m, at 1 m depth when huber_scaled)
jump_th: 0.05               # relative depth jump (unitless) breaking pyramid blocks and normals
curv_th: 0.015              # crease gate: no normal where |z/z_l + z/z_r - 2| >= curv_th * z^(curv_pow-1) (unitless, per axis); null = off
curv_pow: 3.0               # depth exponent of the curv_th bound (unitless)
z_max: 5.0                  # passthrough: depth beyond this is ignored (m; source: 5 m for structured light)
pyramid_first: block        # finest level: "block" (validity-aware 4x4 block means: averages the sensor noise), "subsample" (strided, cheapest, see icp_subsample.yaml), "mean", "sub_mean"
eps: 1.0e-05                # convergence threshold on the update |xi| (rad / m); a level ends early when all pairs are below
damping: 1.0e-06            # Levenberg damping of the 6x6 normal equations (relative to their trace)
min_corr: 30                # fewer correspondences -> no update and degenerate (count)
degenerate_th: 0.0001       # smallest/largest eigenvalue of the depth-scaled 6x6 information matrix below which the pair is degenerate
depth_weight_pow: 4.0       # residual weight z^-pow (inverse variance of sigma ~ z^(pow/2); structured light sigma ~ z^2 -> 4; 0 = off)
huber_scaled: true          # scale huber_delta with the same noise model (delta * z^(pow/2))
src_stride: 2               # finest level: every src_stride-th source pixel per axis is associated (target stays dense)
min_level_width: 160        # the finest level is downsampled only while its width stays >= this (pixels; 640 -> 160x120, 128 -> full resolution); 0 = off
