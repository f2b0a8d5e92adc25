# Which stages run and how frames are batched (SPEC 3). Keys: env3d_torch.Pipeline(...) keyword
# arguments (stages, segment_every, carve_every, transfer_hz, num_threads, overlap) plus the runner's batch_size,
# save_images, tensorboard, prefetch.
stages: [filters, registration, point_map, segmentation, map, transfer]  # refinement: add "refine"
batch_size: 16              # frames per batch for the per-frame stages (offline mode)
segment_every: 15           # frames; segmentation + geometric-map update every N frames (A6: whole model every 0.5 s = 15 at 30 Hz; source 0.222 s)
carve_every: 16             # frames; carve the point map (A4) with every N-th frame, 0 = never (= batch_size: one PK merge per batch; not in source; integration runs every frame, A3)
transfer_hz: 2.0            # Hz, rate of differential geometric-map transfer (A7, source 2 Hz)
overlap: true               # run segmentation on a worker thread beside registration + point map (same results; uses a 2nd core; not in source)
num_threads: 1              # torch intra-op threads while processing, 0 = leave torch's setting (1: fastest on a shared CPU; not in source)
save_images: 4              # count, frames whose label/normal PNGs are written
tensorboard: true           # write TensorBoard events (timings, map sizes, label overlays) to out/tb
prefetch: true              # load the next batch in a background thread while this one is processed
