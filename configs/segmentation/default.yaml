# GRG segmentation (env3d_torch.segment); keys = the keyword arguments of segment().
alpha_th: 0.611      # rad; mean-normal angle criterion (6.53); source 0.611
s_th: 0.873          # share of smooth border pairs for a merge (6.55); source 0.873 (printed as rad, read as share)
d_th: 0.9            # cosine; smooth normal pair in the sequential reference (6.54); source: not given
s_min: 150           # px; minimum segment size; source 150 (at 640x480)
s_min_plane: 150     # px; minimum size of a plane verified by its residual (lower it, e.g. 30, for clean scanners); source 150
cell: 10             # px; block size at 640x480 (scaled with sqrt(pixel count), >= 4); CAPE 20, PEAC 10; not in source
k_rms: 2.0           # noise multiples; plane test of a block / segment (RMS residual <= k_rms sigma_eff)
k_px: 3.0            # noise multiples; pixel-to-model distance for growing / borders
k_merge: 1.2         # ratio; union RMS may exceed the worse part's RMS by this factor in a merge
k_fill: 3.0          # factor on k_px for the final border fill
k_fit: 3.0           # noise multiples (of max(sigma_eff cos, rms)); reported plane n, d refitted without the segment's pixels beyond this distance (2 rounds; 0 = fit all pixels); not in source
eiv_var: 50.0        # squared noise bounds (sigma_eff^2); a RANSAC plane whose narrow in-plane variance is below this (a strip < ~25 noise widths wide) takes the errors-in-variables normal (depth noise along the rays), else PCA; 0 = never; not in source
k_step: 2.5          # noise multiples (of max(sigma_eff cos, the parts' rms)); touching plane segments offset by more than this where they meet (border bands 1-3 px inside each, measured against the other's plane) do not merge: parallel faces a step apart (a door 2 cm before a carcass: ~3 pixel noise widths at 2 m); 0 = off; not in source
strip_keep: 0.7      # share (0-1]; the reported plane of a strip (see strip_var: a table leg, a shelf front) is fitted to this share of its pixels nearest to it, reselected until stable (least trimmed squares; a grazing side-face band no longer tilts it); 1 = off; not in source
strip_var: 10.0      # squared noise bounds (sigma_eff(z)^2 at the centroid); a plane segment whose narrow in-plane variance is below this (narrower than ~11 noise widths) is a strip for strip_keep; not in source
sigma_a: 1.425e-3    # 1/m; depth noise model sigma(z) = sigma_0 + sigma_a z^2 (Kinect, Khoshelham)
sigma_0: 2.0e-4      # m; depth noise floor (quantisation)
jump_k: 8.0          # pixel footprints (z/f); depth jump threshold is jump_k z/f + 6 sigma_eff(z)
cell_iters: 8         # rings of parallel block growing (the pixel stages do the rest)
fill_iters: 4        # rings of the final border fill
reclaim_iters: 8     # rings of the boundary reclamation (pixels re-take the neighbour plane they fit best; 0 = off); not in source
reclaim_refits: 2    # plane refits from the reclaimed pixels, each followed by another round of rings (0 = none); not in source
plane_ratio: 0.02    # normal PCA: plane if l2/l3 < plane_ratio
cyl_ratio: 0.5       # normal PCA: cylinder candidate if l1/l2 < cyl_ratio (the circle fit decides)
cyl_share: 0.9      # share of a curved component a cylinder must explain within k_px noise; not in source
cyl_convex: 0.95    # share of cylinder points whose radial direction faces the camera (only the outside is visible); not in source
cyl_sagitta: 2.0    # noise multiples (sigma_eff); a cylinder's visible arc must bulge this far beyond its chord (sagitta r (1 - cos(arc/2)), arc 2-98 % of its points, at most r): a flatter one is a plane within the noise (synthetic cylinder hypotheses: 2.5-43, the false one of a grazing shelf edge 1.2; scripts/diag_cylinder_tests.py); not in source
curved_rms_ratio: 0.8  # a curved (quadric/cylinder) fit replaces the plane only if its RMS < this x the plane RMS; not in source
classify: true       # false = planes only
seed: 0              # RANSAC seed (torch.Generator)
compile: null        # torch.compile kernel of the block statistics: null = auto (on the CPU with numba the numba kernel: no compile, within ~1-2 ms of the compiled one at 640x480; elsewhere frames >= 100k px from the 3rd frame of one size in a process), true = from the first frame, false = never; same results to float rounding; compiling costs 5-8 s once per process and size (the pipeline turns it off)
mode: full           # "full" (planes, cylinders, other) or "planes" (no cylinder / curved classification; only plane segments, the rest unlabelled)
connected: true      # every segment one 4-connected region (as region growing makes them; the range-segmentation protocol counts connected regions): a segment left in several pieces (coplanar parts joined across a gap, a plane on both sides of an occluder) becomes one segment per piece of >= s_min px (planes: min(s_min, s_min_plane)); smaller pieces stay with its largest piece; not in source
bridge_gap: 2        # px; connected: two pieces of one plane segment stay one segment where a 4-connected path of gap pixels, each within this distance of both pieces (a gap at most this wide) and on the plane (k_px noise units; a pixel of another segment also within one noise unit of its own model's fit), links them and one plane fits both (bridge_rms): a face seen past the end of an occluder (a cupboard side panel past a shelf), a one-pixel unlabelled gap; 0 = off; not in source
bridge_rms: 1.1      # ratio; the joined pieces' joint plane fit RMS <= this x their pooled RMS, and each piece's RMS about the joint plane <= this x the larger of its own fit's and the joint fit's (two faces at an angle or a step apart in one model fit one plane worse); not in source
layers: true         # plane segments holding two faces a step apart (doors 2 cm before a carcass at 2-3 m: within the pixel noise of one plane) are split where the segment's smoothed residual field is bimodal: Otsu split of the distances of the same-segment window means to its plane, two-plane refinement, kept when the separation >= layer_sep and the step >= k_step noise widths (max of sigma_eff cos and the sides' RMS, as the final merge); not in source
layer_sep: 4.5       # ratio; separation distance / RMS of the two sides in the smoothed field a layer split needs (one noisy plane: ~2.65; a wall bowed by 2.5 cm stays below 4.5, tests; 99 % of the unsplit segments of ABW, TUM, other real Kinect frames and the synthetic presets <= 3.6-4.4, scripts/diag_layers.py); not in source
layer_radius: 2      # px; radius of the same-segment window that smooths the points for the layer split ((2r+1)^2 pixels); not in source
resplit: true        # curved stage: re-split components that are no plane / cylinder at half the block size, then RANSAC planes (false: faster, loses small planes; fastest with mode=planes); not in source
hulls: true          # contour polygons with holes
colors: true         # dominant colour when the frames carry colour
return_normals: false  # also return per-pixel normals (B,3,H,W) (costs ~10 ms per frame)
eps_px: 1.5          # px; Douglas-Peucker tolerance of the contour polygons
num_threads: 1       # torch intra-op threads while segmenting (0 = leave torch's setting)
workers: 1           # processes for the frames of a batch (the caller is one of them; 0 = one per CPU core); CPU, Linux (fork), the main thread, inputs without gradients, else the caller runs every frame; the same results as one frame after another; the pool is forked at the first use (~0.1-2 s) and kept
