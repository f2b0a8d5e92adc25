# Differentiable primitive refinement (env3d_torch.refine_primitives). Keys = its keyword arguments.
# The SPEC gives no values for this stage (it is the project's addition to SPEC 4.6 step 6);
# defaults are ours unless marked "sensor".
iterations: 10          # LM steps (count); unrolled in the autograd graph in mode "unrolled"
mode: unrolled          # "unrolled" (differentiate all steps) | "implicit" (solve, then one exact Newton/IFT step)
loss: huber             # robust loss: "huber" (k = 1.345) | "cauchy" (c = 2.3849) | "l2"
scale: null             # robust scale; kinect model: sigma at 1 m in metres, constant model: metres; null = MAD per iteration
lr: 1.0                 # LM step length factor (1 = full step)
min_points: 30          # fewer valid points than this -> degenerate (count)
max_points: 1024        # points fitted per segment, seeded subsample (count)
sigma_model: kinect     # per-point noise model: "kinect" (sigma ~ z^2) | "constant"
loss_k: null            # robust-loss threshold in units of the scale; null = per-loss default
damping: 0.001          # initial Marquardt damping, relative to diag(H) (dimensionless)
tol: 1.0e-07            # step size below which a segment counts as converged (rad / m)
reinit: false           # also try a closed-form restart (plane PCA / Kasa circle) when clearly better
reinit_ratio: 0.5       # restart when its median residual < reinit_ratio x the input's (dimensionless)
collinear_th: 1.0e-04   # eigenvalue ratio lambda_2/lambda_1 of the point scatter below which points are collinear
min_arc: 0.35           # cylinders spanning a smaller arc around the axis are degenerate (rad)
max_radius: 5.0         # refined radii above this are rejected (m)
max_turn: 0.5           # refined normal/axis turning further than this from the input is rejected (rad)
planar_th: 0.1          # lambda_min/lambda_mid of a plane's point scatter above this -> degenerate (dimensionless)
cos_min: 0.1            # cylinders: residuals along the viewing rays (depth units); incidence cosine clamp of the Jacobian; null = orthogonal distances (dimensionless)
sensor_sigma: 1.425e-03 # sensor: Kinect depth noise sigma = 1.425e-3 z^2 (m at 1 m)
max_scale_factor: 3.0   # MAD scale capped at this x sensor_sigma (kinect model only; dimensionless)
seed: 0                 # seed of the deterministic point subsample
