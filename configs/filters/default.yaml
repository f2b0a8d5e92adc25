# Depth filters (SPEC 4.3, source 6.3). Keys are exactly the keyword arguments of
# env3d_torch.filters.filter_depth(frames, cascade, passthrough, amplitude, jump_edge, speckle,
# statistical_outlier); each filter section is that filter's keyword arguments (source defaults).
cascade: auto           # auto (tof if frames carry amplitude, else structured_light) | tof | structured_light | none | list of {name: ..., kwargs}
passthrough:            # passthrough_filter kwargs (used where the cascade has it)
  z_min: 0.0            # m, smallest kept depth (source: none, 0)
  z_max: 5.0            # m, largest kept depth (source: 5 m for structured-light cameras)
jump_edge:              # jump_edge_filter kwargs (eq. 6.3)
  xi_th: 2.9670597283903604  # rad, remove if xi > xi_th (source setting 170 deg; larger = more conservative)
amplitude:              # amplitude_filter kwargs (eq. 6.2)
  a_th: 0.03            # amplitude units (normalised), remove if A < a_th (source optimum 0.03)
speckle:                # speckle_filter kwargs (Algorithm 2)
  d_th: 0.2             # m, 4-neighbours closer than this (Euclidean 3-D) join a region (source optimum 0.2 m)
  s_min: 50             # px, regions with fewer pixels are removed (source setting 50)
  backend: auto         # connected components: auto (= opencv) | opencv | scipy | torch (all exact; not in source)
statistical_outlier:    # statistical_outlier_filter kwargs (eq. 4.18-4.19, baseline)
  k: 8                  # count, nearest neighbours in the pixel window (3x3 for k <= 8)
  std_ratio: 1.0        # std multiples above the per-frame mean distance (PCL/Open3D rule; used when d_th is null)
  d_th: null            # m, absolute mean-distance threshold of eq. 4.19 (source optimum 0.2 m); null = std rule
