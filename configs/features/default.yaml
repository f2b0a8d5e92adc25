# classify_points(frames, method=..., preset=..., num_threads=...); thresholds come from the preset file
# (near.yaml / far.yaml) and can be overridden by keyword.
method: pc           # pc (principal curvatures, the source's choice) | rsd
preset: near         # near (<= 1.8 m) | far (<= 3.0 m)
num_threads: 1       # torch intra-op threads during the call (null = leave torch's setting)
