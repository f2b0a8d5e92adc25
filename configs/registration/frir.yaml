# frir_register(depth_a, depth_b, K, init, ...) -- FRIR, SPEC 4.4 / dissertation Algorithms 3-4
init: null            # optional (B,4,4) initial T_ab (identity when null)
v_max_t: 0.1          # maximal camera speed (m/s); d_max^t = v_max_t * frame_dt (source: 0.1 m/s)
v_max_r: 0.1          # maximal angular speed (rad/s); d_max^r = v_max_r * frame_dt (source: 0.1 rad/s)
frame_dt: 0.0333333333  # time between the two frames (s; 30 Hz sensor)
d_th: 0.02            # differential image threshold on ||a_i - b_i|| (m, eq. 6.10; not given in the source)
d_r: 2                # window radius (pixels) of the edge weight (6.11) and of the front-edge search (6.13)
w_min: 1              # edge weight lower bound, count of f=0 pixels in the window (6.12; source: 1)
w_max: 17             # edge weight upper bound (6.12; source: 17)
d_th_t: 0.05          # depth jump (m) that makes a window contain a (front) edge (6.13; not given in the source)
n_max: 2048           # most information points kept per frame and image (uniform thinning)
r_max: 6              # cap of the candidate-search pixel radius (bounds the search, no |I^A| x |I^B| matrix)
eps: 1.0e-05          # convergence on the update (rotation rad + translation m)
max_iter: 20          # most iterations (bounds halve each iteration, 6.21-6.22)
min_info: 20          # fewer information points in A or B -> degenerate (result = init): standstill, featureless
min_corr: 10          # fewer candidate pairs end the iteration; none accepted -> degenerate
