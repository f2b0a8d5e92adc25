# Point classification preset for far scenes (<= 3.0 m), Table 6.4 of the source (SPEC 4.5).
# low == high: no curved classes at this range (planes vs edges/corners).
pc:
  r_n: 0.045         # metres
  r_f: 0.045         # metres
  c_min_low: 0.12    # c_max below: plane (dimensionless)
  c_min_high: 0.12   # c_max above: edge/corner
  x_cy_s: 7.0        # ratio c_max/c_min: cylinder vs sphere
  x_e_co: 2.75       # ratio c_max/c_min: edge vs corner
rsd:
  r_n: 0.045         # metres
  r_f: 0.045         # metres
  r_min_low: 0.09    # metres
  r_min_high: 0.09   # metres
  x_cy_s: 4.75       # ratio r_max/r_min
  x_e_co: 3.5        # ratio r_max/r_min
fpfh:
  r_n: 0.05          # metres
  r_f: 0.07          # metres
