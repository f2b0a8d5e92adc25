# Which stages run and how frames are batched (SPEC 3).
stages: [filters, registration, point_map, segmentation, map, transfer]  # refinement: add "refine"
batch_size: 8               # frames per batch for the per-frame stages (offline mode)
segment_every: 1            # run segmentation + geometric-map update every N frames
transfer_hz: 2.0            # rate of differential geometric-map transfer (A7), Hz
save_images: 4              # number of frames whose label/normal PNGs are written
tensorboard: true           # write TensorBoard events (timings, map sizes, label overlays) to out/tb
