# Point classification preset for near scenes (<= 1.8 m), Table 6.4 of the source (SPEC 4.5).
# classify_points(frames, method="pc"|"rsd", preset="near", **overrides) reads the block of its method.
pc:
  r_n: 0.03          # neighbourhood radius for the normals, metres (-> pixel radius at the median depth)
  r_f: 0.03          # feature radius, metres (metric ball inside the ordered pixel mask)
  c_min_low: 0.02    # c_max below: plane (dimensionless eigenvalue of projected-normal covariance)
  c_min_high: 0.09   # c_max above: edge/corner; between: cylinder/sphere
  x_cy_s: 7.0        # c_max/c_min above: cylinder, else sphere
  x_e_co: 2.75       # c_max/c_min above: edge, else corner
rsd:
  r_n: 0.03          # metres
  r_f: 0.03          # metres (= d_max of the distance bins)
  r_min_low: 0.035   # r_min below: edge/corner, metres
  r_min_high: 0.08   # r_min above: plane, metres; between: cylinder/sphere
  x_cy_s: 4.75       # r_max/r_min above: cylinder, else sphere
  x_e_co: 3.5        # r_max/r_min above: edge, else corner
fpfh:
  r_n: 0.03          # metres
  r_f: 0.055         # metres
