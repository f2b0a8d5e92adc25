# `env3d tune`: random search over stage thresholds on labelled scenes (SPEC 4.6, issue 7).
trials: 20              # number of trials; trial 0 evaluates `start` (a deliberately poor config)
seed: 0                 # seed of the sampler and of the synthetic scenes
metric: hoover_correct  # hoover_correct (share of GT regions correct at tolerance T) | f_macro
tolerance: 0.8          # Hoover overlap tolerance T
height: 240             # image size of the synthetic scenes used for tuning (pixels)
width: 320
tune_scenes: [kitchen/near, table/near, office/far]      # scenes the search sees (preset/view)
holdout_scenes: [cupboard/near, kitchen/far, table/far]  # scenes only used to report the result
abw_tune: [0, 1, 2, 3, 4]       # data=abw: ABW image indices for the search
abw_holdout: [5, 6, 7, 8, 9]    # data=abw: held-out ABW images
# search space: dotted config key -> [low, high] (uniform); ints are sampled as ints
space:
  segmentation.alpha_th: [0.1, 0.9]      # rad, region-growing angle to the segment mean normal (source 0.611)
  segmentation.s_th: [0.3, 0.99]         # share of smooth border pairs needed to merge (source 0.873)
  segmentation.k_rms: [0.8, 4.0]         # noise multiples, plane test of a block / segment
  segmentation.k_px: [1.0, 6.0]          # noise multiples, pixel-to-model distance for growing
  segmentation.s_min: [20, 400]          # px, minimum segment size (source 150)
# the deliberately poor starting point (trial 0): tight noise gates, huge minimum size
start:
  segmentation.alpha_th: 0.15
  segmentation.s_th: 0.99
  segmentation.k_rms: 0.8
  segmentation.k_px: 1.0
  segmentation.s_min: 400
