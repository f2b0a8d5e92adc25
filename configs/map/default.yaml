# Hybrid map (SPEC 4.7, 4.8). Keys are exactly the keyword arguments of
# env3d_torch.maps.PointMap(...) and env3d_torch.maps.GeometricMap(...).
point_map:
  voxel: 0.01          # m, voxel edge length (source: 1 cm grid)
  carve_margin: 0.05   # m, a voxel this far in front of the measured depth was seen through (not in source; A4 reading)
  miss_limit: 2        # count, misses before a voxel is removed (not in source)
  carve_window: 3      # px (odd), min valid depth over this window protects voxels at depth edges
  max_range: 5.0       # m, points farther from the camera are not integrated (source passthrough z < 5 m)
  stride: 2            # px, integrate every stride-th row/column (4x fewer points; pixel spacing 2 z/f = 4 mm at 1 m, 1 cm at 2.5 m, so 1 cm voxels stay dense; source: every pixel)
  carve_subsample: 2   # count, each carve tests one half of the voxels (hash subsets, cycling; a voxel is tested every 2nd carve, i.e. every 32 frames with carve_every 16; 1 = all, <= 64; not in source)
  device: null         # torch device of the map state (null = cpu)
  dtype: float32       # dtype of returned points (state sums are float64)
geometric_map:
  alpha_th: 0.97       # cosine, normals / cylinder axes agree (source alpha_th = 0.97, read as a cosine)
  d_th: 0.05           # m, centroid-to-plane distance both ways (sound reading of 6.61; source beta_th = 0.05)
  beta_th: null        # rad, optional angle form of 6.61 (offset nearly in the plane); null = off
  margin: 0.02         # m, hulls closer than this merge (closing of the union); not in source
  r_th: 0.1            # m, cylinder radius difference (source 0.1 m)
  o_th: 0.1            # m, cylinder origins within r + o_th (source o_th = r + 0.1 m)
  gamma_th: 0.97       # cosine, origin offset along the axis (source 0.97)
  p_th: 0.05           # m, new origin within this distance of the map axis (addition, not in source)
  simplify_eps: 0.02   # m, Douglas-Peucker tolerance of united hulls (2 voxels, ~ Kinect noise at 3 m; class default 0.005; TUM fr1/rpy 200 frames: GK binary 36 -> 21 kB, JSON 138 -> 77 kB; not in source)
  hull_tol: 0.01       # fraction, union growth below this keeps the old hull (saves bandwidth)
  arc_step: 0.15       # rad, largest angle between rolled-back cylinder hull points
  min_area: 0.0001     # m^2, smaller polygons / holes are dropped
  min_segment_area: 0.002  # m^2, smaller segments are not inserted (clutter; 0.002 keeps the kitchen cans, 0.005 lost one; not in source)
  id_start: 1          # first entry id (use another range for operator-side maps)
  min_fusions: 2       # count, segments fused into an entry before it is confirmed (not in source; 1 = all confirmed)
  prune_after: 1.0     # s, unconfirmed entries first seen longer ago are removed (two 2-Hz updates; not in source); null = never
