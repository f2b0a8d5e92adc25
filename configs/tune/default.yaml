# `env3d tune`: random search over stage thresholds on labelled scenes (SPEC 4.6, issue 7).
method: random          # random (seeded random search) | surrogate (gradient ascent on a soft Hoover score, env3d_torch.tuning.surrogate)
trials: 20              # number of trials (method=random); trial 0 evaluates `start` (a deliberately poor config)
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
# method=surrogate: soft-threshold relaxation of alpha_th, s_th, k_rms, k_px, s_min (other keys keep `start`)
surrogate:
  steps: 120              # Adam steps on the soft score (each costs a few ms: no segmentation inside)
  lr: 0.15                # Adam learning rate on the logit coordinates of the search box
  temperature: 3.0        # sigmoid width factor at the first step (base widths: 0.03 rad, 0.03, 0.25 noise units, 25 px)
  final_temperature: 0.5  # ... at the last step (geometric schedule)
  checkpoints: 4          # evenly spaced trajectory points scored by the real segmenter (the trials after trial 0)
