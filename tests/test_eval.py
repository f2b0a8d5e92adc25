"""Evaluation metrics against hand-computed examples (and checks/common.py's Hoover protocol)."""
from __future__ import annotations

import math
import pathlib
import sys

import numpy as np
import pytest
import torch

from env3d_torch import data_root
from env3d_torch.eval import (
    absolute_trajectory_error, chain_relative, classification_scores, confusion_matrix, e_abs, e_rel, e_rot,
    e_trans, error_transform, hoover_angle_error, hoover_compare, hoover_sweep, region_adjacency,
    relative_pose_error, rotation_angle,
)

CHECKS = pathlib.Path(__file__).resolve().parents[1] / ".." / "shared" / "checks"


def common_module():
    if not (CHECKS / "common.py").is_file():
        pytest.skip(f"checks missing: {CHECKS / 'common.py'}")
    sys.path.insert(0, str(CHECKS.resolve()))
    try:
        import common  # noqa: F401
    finally:
        sys.path.pop(0)
    return common


def pose(deg_z: float = 0.0, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    c, s = math.cos(math.radians(deg_z)), math.sin(math.radians(deg_z))
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


def skew_exp(w: torch.Tensor) -> torch.Tensor:
    z = torch.zeros((), dtype=w.dtype)
    S = torch.stack([torch.stack([z, -w[2], w[1]]), torch.stack([w[2], z, -w[0]]), torch.stack([-w[1], w[0], z])])
    return torch.linalg.matrix_exp(S)


def make_T(p: torch.Tensor) -> torch.Tensor:
    """6 params (rotation vector, translation) -> 4x4, differentiable."""
    top = torch.cat([skew_exp(p[:3]), p[3:, None]], 1)
    return torch.cat([top, torch.tensor([[0, 0, 0, 1.0]], dtype=p.dtype)], 0)


# ------------------------------------------------------------------------- source metrics
def test_error_transform_by_hand():
    # T_g = Rz(90), T_e = translation (0,1,0): E = Rz(-90) [I | (0,1,0)] -> t(E) = Rz(-90) (0,1,0) = (1,0,0)
    E = error_transform(pose(90), pose(0, (0, 1, 0)))
    assert np.allclose(E[:3, 3], [1, 0, 0]) and np.allclose(E[:3, :3], pose(-90)[:3, :3])
    assert e_trans(E) == pytest.approx(1.0)
    assert e_rot(E) == pytest.approx(2.0 * math.pi / 2)          # d_bar = 2 m times 90 deg
    assert e_rot(E, d_bar=1.0) == pytest.approx(math.pi / 2)
    # same translation, extra 30 deg about z in the estimate: e_t = 0, e_r = 2 * pi/6
    E = error_transform(pose(0, (1, 0, 0)), pose(30, (1, 0, 0)))
    assert e_trans(E) == pytest.approx(0.0, abs=1e-12) and e_rot(E) == pytest.approx(math.pi / 3)
    assert rotation_angle(pose(180)) == pytest.approx(math.pi)
    assert rotation_angle(np.eye(3)) == 0.0
    with pytest.raises(ValueError, match="d_bar"):
        e_rot(E, d_bar=0)
    with pytest.raises(ValueError, match="T_g"):
        error_transform(np.eye(3), np.eye(4))


def test_e_rel_and_e_abs_by_hand():
    Q = np.stack([pose(0, (0, 0, 0)), pose(0, (1, 0, 0)), pose(0, (2, 0, 0))])
    P = np.stack([pose(0, (0, 0, 0)), pose(0, (1, 0, 0)), pose(0, (2.5, 0, 0))])
    r = e_rel(Q, P)
    # pair 0: both move 1 m -> 0; pair 1: 1 m vs 1.5 m -> 0.5 m
    assert np.allclose(r["e_t"], [0.0, 0.5]) and r["e_t_mean"] == pytest.approx(0.25) and r["e_r_mean"] == 0.0
    a = e_abs(Q, P)
    assert float(a["e_t"]) == pytest.approx(0.5) and a["n"] == 2 and a["e_t_per_frame"] == pytest.approx(0.25)
    # relative input: products Q_1 Q_2 (6.30-6.31) give the same end point
    a2 = e_abs(np.linalg.inv(Q[:-1]) @ Q[1:], np.linalg.inv(P[:-1]) @ P[1:], relative=True)
    assert float(a2["e_t"]) == pytest.approx(0.5) and a2["n"] == 2
    # a rotation error of 10 deg in the second step: e_r = 2 m * 10 deg
    P2 = np.stack([pose(0), pose(0, (1, 0, 0)), pose(10, (2, 0, 0))])
    r = e_rel(Q, P2)
    assert np.allclose(r["e_r"], [0.0, 2 * math.radians(10)]) and np.allclose(r["angle"][1], math.radians(10))
    assert e_rel(Q[:1], P[:1])["n"] == 0 and e_rel(Q[:1], P[:1])["e"] == 0.0
    assert e_abs(Q[:1], P[:1])["e_t_per_frame"] == 0.0
    with pytest.raises(ValueError, match="same shape"):
        e_rel(Q, P[:2])


def test_rpe_by_hand():
    gt = np.stack([pose(0, (k, 0, 0)) for k in range(5)])
    est = gt.copy()
    est[2:, 0, 3] += 0.1        # a 10 cm jump between frame 1 and 2
    est[4, :3, :3] = pose(10)[:3, :3]  # a 10 deg rotation error at the last frame
    r = relative_pose_error(gt, est)
    assert r.pairs.tolist() == [[0, 1], [1, 2], [2, 3], [3, 4]]
    assert np.allclose(r.trans, [0, 0.1, 0, 0], atol=1e-12)
    assert np.allclose(r.rot_deg, [0, 0, 0, 10]) and np.allclose(r.rot, [0, 0, 0, math.radians(10)])
    assert r.summary["trans_mean"] == pytest.approx(0.025) and r.summary["trans_rmse"] == pytest.approx(0.05)
    assert r.summary["rot_deg_max"] == pytest.approx(10.0) and r.summary["pairs"] == 4
    # relative estimate T_{k,k+1} is chained, same result
    rel = np.linalg.inv(est[:-1]) @ est[1:]
    r2 = relative_pose_error(gt, rel)
    assert np.allclose(r2.trans, r.trans) and np.allclose(r2.rot, r.rot)
    # delta = 2: pairs (0,2) (1,3) (2,4); the jump is inside the first two
    r3 = relative_pose_error(gt, est, delta=2)
    assert r3.pairs.tolist() == [[0, 2], [1, 3], [2, 4]] and np.allclose(r3.trans, [0.1, 0.1, 0.0], atol=1e-12)
    # per second at 2 Hz: i -> j with t_j nearest t_i + 1 s; pairs ending on the last frame are dropped
    ts = np.arange(5) * 0.5
    r4 = relative_pose_error(gt, est, timestamps=ts, per_second=True)
    assert r4.pairs.tolist() == [[0, 2], [1, 3]] and np.allclose(r4.dt, [1.0, 1.0])
    assert np.allclose(r4.trans, [0.1, 0.1])


def test_rpe_matches_checks_rpe():
    common = common_module()
    rng = np.random.default_rng(2)
    from scipy.spatial.transform import Rotation

    gt = np.tile(np.eye(4), (6, 1, 1))
    gt[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.5, (6, 3))).as_matrix()
    gt[:, :3, 3] = rng.normal(0, 1, (6, 3))
    rel = np.linalg.inv(gt[:-1]) @ gt[1:]
    noise = np.tile(np.eye(4), (5, 1, 1))
    noise[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.05, (5, 3))).as_matrix()
    noise[:, :3, 3] = rng.normal(0, 0.02, (5, 3))
    est = rel @ noise
    et, er, _ = common.rpe(list(gt), list(est), np.arange(6) / 30)
    r = relative_pose_error(gt, est, relative=True)
    assert np.allclose(r.trans, et, atol=1e-12) and np.allclose(r.rot_deg, er, atol=1e-6)


def test_rpe_torch_gradcheck_and_types():
    rng = np.random.default_rng(0)
    gt = torch.as_tensor(np.stack([pose(5 * k, (0.1 * k, 0, 0)) for k in range(4)]))
    p0 = torch.tensor(rng.normal(0, 0.1, (3, 6)), dtype=torch.float64, requires_grad=True)

    def f(p):
        est = torch.stack([make_T(p[k]) for k in range(3)])
        r = relative_pose_error(gt, est, relative=True)
        return r.trans.sum() + r.rot.sum()

    assert torch.autograd.gradcheck(f, (p0,))
    r = relative_pose_error(gt, gt)
    assert isinstance(r.trans, torch.Tensor) and float(r.trans.max()) == 0.0
    r = relative_pose_error(gt.numpy(), gt.numpy())
    assert isinstance(r.trans, np.ndarray)
    r = relative_pose_error(gt[:1], gt[:1])
    assert r.trans.shape == (0,) and r.summary["trans_rmse"] == 0.0
    with pytest.raises(ValueError, match="timestamps"):
        relative_pose_error(gt, gt, per_second=True)
    with pytest.raises(ValueError, match="est"):
        relative_pose_error(gt, gt[:2])
    with pytest.raises(ValueError, match="delta"):
        relative_pose_error(gt, gt, delta=0)
    with pytest.raises(ValueError, match="gt_T_wc"):
        relative_pose_error(gt[:, :3], gt)


def test_e_rot_gradcheck():
    p0 = torch.tensor([0.3, -0.2, 0.5, 0.1, 0.2, -0.3], dtype=torch.float64, requires_grad=True)
    Tg = torch.as_tensor(pose(20, (1, 2, 3)))
    assert torch.autograd.gradcheck(lambda p: e_rot(error_transform(Tg, make_T(p))) + e_trans(error_transform(Tg, make_T(p))), (p0,))


def test_ate_by_hand():
    gt = np.array([[0.0, 0, 0], [1, 0, 0]])
    est = np.array([[0.0, 0, 0], [2, 0, 0]])
    a = absolute_trajectory_error(gt, est, align=None)
    assert np.allclose(a.errors, [0, 1]) and a.rmse == pytest.approx(math.sqrt(0.5)) and a.max == 1 and a.mean == 0.5
    # rigid alignment centres both: residuals 0.5 and 0.5
    a = absolute_trajectory_error(gt, est)
    assert np.allclose(a.errors, [0.5, 0.5]) and a.rmse == pytest.approx(0.5)
    a = absolute_trajectory_error(gt, est, with_scale=True)
    assert a.rmse == pytest.approx(0.0, abs=1e-12) and float(a.scale) == pytest.approx(0.5)
    # a rigidly moved copy aligns exactly; 'first' alignment with poses as well
    rng = np.random.default_rng(1)
    G = np.stack([pose(10 * k, rng.normal(0, 1, 3)) for k in range(6)])
    M = pose(33, (1, -2, 0.5))
    E = np.linalg.inv(M) @ G
    assert absolute_trajectory_error(G, E).rmse == pytest.approx(0.0, abs=1e-9)
    assert absolute_trajectory_error(G, E, align="first").rmse == pytest.approx(0.0, abs=1e-9)
    assert absolute_trajectory_error(G, E, align=None).rmse > 0.5
    a = absolute_trajectory_error(np.zeros((0, 3)), np.zeros((0, 3)))
    assert a.rmse == 0.0 and len(a.errors) == 0
    with pytest.raises(ValueError, match="same number"):
        absolute_trajectory_error(G, E[:3])
    with pytest.raises(ValueError, match="align"):
        absolute_trajectory_error(G, E, align="best")


def test_ate_gradcheck():
    rng = np.random.default_rng(4)
    gt = torch.tensor(rng.normal(0, 1, (5, 3)), dtype=torch.float64)
    est = (gt + 0.05 * torch.tensor(rng.normal(0, 1, (5, 3)))).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda e: absolute_trajectory_error(gt, e).errors.sum(), (est,))


def test_evaluate_tum_files(tmp_path):
    from env3d_torch.data.tum import write_tum_trajectory
    from env3d_torch.eval import evaluate_tum_files

    gt = np.stack([pose(2 * k, (0.1 * k, 0, 0)) for k in range(40)])
    ts = np.arange(40) / 10.0
    write_tum_trajectory(tmp_path / "gt.txt", ts, gt)
    est = gt.copy()
    est[:, 1, 3] += 0.05                  # constant offset: ATE 0 after alignment, RPE 0
    write_tum_trajectory(tmp_path / "est.txt", ts[::2] + 0.004, est[::2])  # every 2nd pose, 4 ms late
    r = evaluate_tum_files(tmp_path / "gt.txt", tmp_path / "est.txt")
    assert r["pairs"] == 20 and r["ate_rmse"] < 1e-6 and r["rpe_trans_mean"] < 1e-6 and r["e_abs_t"] < 1e-6
    assert r["rpe_per_second_pairs"] > 0
    with pytest.raises(ValueError, match="associate"):
        evaluate_tum_files(tmp_path / "gt.txt", tmp_path / "est.txt", offset=5.0)


def test_chain_relative():
    rel = np.stack([pose(90, (1, 0, 0)), pose(0, (1, 0, 0))])
    P = chain_relative(rel)
    assert P.shape == (3, 4, 4) and np.allclose(P[2, :3, 3], [1, 1, 0])


# ------------------------------------------------------------------------- Hoover
def grid(rows):
    return np.array([[int(c) for c in r.split()] for r in rows])


GT = grid(["10 10 10 11 11 11",
           "10 10 10 11 11 11",
           "10 10 10 11 11 11",
           "10 10 10 11 11 11"])


def test_hoover_by_hand():
    r = hoover_compare(GT, GT)
    assert (r["correct"], r["over"], r["under"], r["missed"], r["noise"]) == (2, 0, 0, 0, 0) and r["correct_rate"] == 1
    # region 10 split in two segments of 6 px, each inside it: over-segmented; 11 correct
    S = grid(["1 1 1 5 5 5", "1 1 1 5 5 5", "2 2 2 5 5 5", "2 2 2 5 5 5"])
    r = hoover_compare(GT, S)
    assert (r["correct"], r["over"], r["under"], r["missed"], r["noise"]) == (1, 1, 0, 0, 0)
    # one segment over everything: under-segmentation of both regions
    r = hoover_compare(GT, np.zeros_like(GT))
    assert (r["correct"], r["over"], r["under"], r["missed"], r["noise"]) == (0, 0, 1, 0, 0)
    # segment 7 covers only half of region 11 (6 of 12 < 0.8 * 12): 11 missed, 7 noise
    S = grid(["0 0 0 7 7 7", "0 0 0 7 7 7", "0 0 0 -1 -1 -1", "0 0 0 -1 -1 -1"])
    r = hoover_compare(GT, S)
    assert (r["correct"], r["over"], r["under"], r["missed"], r["noise"]) == (1, 0, 0, 1, 1)
    # ... and is correct at T = 0.51? no: 6 >= 0.51*12 = 6.12 fails; with 7 px it passes
    S[2, 3] = 7
    assert hoover_compare(GT, S, T=0.51)["correct"] == 2 and hoover_compare(GT, S, T=0.8)["correct"] == 1
    # pixels of GT labels < 10 are ignored, and so is a segment lying only on them
    G2 = GT.copy()
    G2[:, 0] = 0
    S2 = GT.copy()
    S2[:, 0] = 99
    r = hoover_compare(G2, S2)
    assert (r["correct"], r["noise"], r["seg_regions"]) == (2, 0, 2)
    # library label convention: -1 none, ids >= 0 -> ignore_below=0
    r = hoover_compare(np.where(G2 >= 10, G2 - 10, -1), S2, ignore_below=0)
    assert r["correct"] == 2
    with pytest.raises(ValueError, match="T"):
        hoover_compare(GT, GT, T=0.5)
    with pytest.raises(ValueError, match="shape"):
        hoover_compare(GT, GT[:2])
    e = hoover_compare(np.zeros((4, 4), np.int64), -np.ones((4, 4), np.int64))
    assert e["gt_regions"] == 0 and e["correct_rate"] == 0.0


def test_hoover_batch_sweep_and_torch():
    S = grid(["1 1 1 5 5 5", "1 1 1 5 5 5", "2 2 2 5 5 5", "2 2 2 5 5 5"])
    b = hoover_compare(torch.as_tensor(np.stack([GT, GT])), torch.as_tensor(np.stack([GT, S])))
    assert b["correct"] == 3 and b["over"] == 1 and b["gt_regions"] == 4 and len(b["per_image"]) == 2
    sw = hoover_sweep([GT, GT], [GT, S], T=[0.6, 0.8, 0.95])
    assert sw["correct"].tolist() == [3, 3, 3] and sw["T"].tolist() == [0.6, 0.8, 0.95]
    for t in (0.6, 0.8, 0.95):
        assert hoover_compare([GT, GT], [GT, S], T=t)["over"] == 1


def test_region_adjacency_by_hand():
    L = grid(["10 10 1 11 11", "10 10 1 11 11", "0 0 0 0 0", "12 12 12 12 12"])
    # 10 and 11 are 2 px apart across the edge band (label 1); 12 is 2 rows below 10 and 11
    assert region_adjacency(L, radius=1).tolist() == []
    assert region_adjacency(L, radius=2).tolist() == [[10, 11], [10, 12], [11, 12]]
    assert region_adjacency(np.zeros((3, 3), np.int64)).shape == (0, 2)


def test_hoover_angle_error():
    # region 10: plane z = 1 (cols 0-5); region 11: plane z = 1 + (x - x0) (45 deg), cols 6-11
    H, W = 6, 12
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    x = (u - 5.5) * 0.01
    z = np.where(u < 6, 1.0, 1.0 + (x - x[0, 6]))
    P = np.stack([x, (v - 2.5) * 0.01, z], -1)
    G = np.where(u < 6, 10, 11)
    r = hoover_angle_error(P, G, G)
    assert r["pairs"] == 1 and r["mean_deg"] == pytest.approx(0.0, abs=1e-6)
    # segment 11' takes one column of region 10 (still correct at T = 0.8: 6/7 and 5/6): its plane tilts
    S = G.copy()
    S[:, 5] = 11
    assert hoover_compare(G, S)["correct"] == 2
    r = hoover_angle_error(torch.as_tensor(P).permute(2, 0, 1), G, S)
    assert r["pairs"] == 1 and 0.5 < r["mean_deg"] < 45
    # no correct detection -> no pair, zeros
    assert hoover_angle_error(P, G, np.zeros_like(G))["pairs"] == 0
    with pytest.raises(ValueError, match="points"):
        hoover_angle_error(P[:3], G, G)


def _checks_hoover_agree(common, G, S, Ts=(0.51, 0.6, 0.7, 0.8, 0.9, 0.95)):
    for T in Ts:
        a = common.hoover_compare(G, S, T=T)
        b = hoover_compare(G, S, T=T)
        assert {k: b[k] for k in a} == a, (T, a, b)


def test_hoover_agrees_with_checks_random():
    common = common_module()
    rng = np.random.default_rng(7)
    for _ in range(150):
        H, W = 6, 8
        G = rng.choice([0, 1, 10, 11, 12, 13], size=(H, W), p=[0.1, 0.05, 0.3, 0.25, 0.2, 0.1])
        # segmentations made from GT by merges / splits / noise so that all classes occur
        S = G.copy()
        if rng.random() < 0.5:
            S[S == 11] = 10
        if rng.random() < 0.5:
            S[(S == 12) & (np.arange(W)[None] < W // 2)] = 20
        flip = rng.random((H, W)) < rng.uniform(0, 0.3)
        S[flip] = rng.integers(-1, 25, flip.sum())
        _checks_hoover_agree(common, G, S)


def test_hoover_agrees_with_checks_abw():
    common = common_module()
    root = data_root() / "abw"
    if not (root / "abw.test.0.gt-seg").is_file():
        pytest.skip(f"data missing: {root}")
    from PIL import Image

    rng = np.random.default_rng(0)
    for i in (0, 11):
        G = np.array(Image.open(root / f"abw.test.{i}.gt-seg")).astype(np.int64)
        ids = np.unique(G[G >= 10])
        S = G.copy()
        S[S == ids[1]] = ids[0]                                  # under-segmentation
        S[(S == ids[2]) & (np.arange(512)[None] < np.median(np.nonzero(G == ids[2])[1]))] = 500  # over
        S[rng.random(S.shape) < 0.03] = -1
        S[100:160, 200:260] = 600                                # a noise block
        S[G < 10] = -1
        _checks_hoover_agree(common, G, S, (0.51, 0.8, 0.95))
        _checks_hoover_agree(common, G, G, (0.8,))


# ------------------------------------------------------------------------- classification
def test_classification_by_hand():
    gt = np.array([0, 0, 0, 1, 1, 2])
    pred = np.array([0, 0, 1, 1, 2, 2])
    A = confusion_matrix(gt, pred)
    assert A.tolist() == [[2, 1, 0], [0, 1, 1], [0, 0, 1]]
    s = classification_scores(A)
    # rows (2+1, 1+1, 1) -> R = (2/3, 1/2, 1); columns (2, 1+1, 1+1) -> P = (1, 1/2, 1/2)
    # R_mac = 13/18, P_mac = 2/3, F_mac = 2 P R / (P + R) = (26/27) / (25/18) = 52/75
    assert s["R_mic"] == pytest.approx(4 / 6) and s["P_mic"] == pytest.approx(4 / 6)
    assert np.allclose(s["R"], [2 / 3, 0.5, 1]) and np.allclose(s["P"], [1, 0.5, 0.5])
    assert s["R_mac"] == pytest.approx(13 / 18) and s["P_mac"] == pytest.approx(2 / 3)
    assert s["F_mac"] == pytest.approx(52 / 75)
    # per class F: 2*1*(2/3)/(5/3) = 0.8, 0.5, 2*0.5*1/1.5 = 2/3
    assert np.allclose(s["F"], [0.8, 0.5, 2 / 3]) and s["F_mac_mean"] == pytest.approx((0.8 + 0.5 + 2 / 3) / 3)
    # beta = 2: F = 5 P R / (4 P + R) = 5 (2/3)(13/18) / (8/3 + 13/18) = (65/27) / (61/18) = 130/183
    s2 = classification_scores(A, beta=2)
    assert s2["F_mac"] == pytest.approx(130 / 183)
    # an extra class absent from both gt and pred changes nothing
    s4 = classification_scores(confusion_matrix(gt, pred, n_classes=4))
    assert s4["R_mac"] == pytest.approx(13 / 18) and s4["P_mac"] == pytest.approx(2 / 3) and np.isnan(s4["R"][3])
    # torch input, (B,H,W) shape
    At = confusion_matrix(torch.as_tensor(gt).reshape(1, 2, 3), torch.as_tensor(pred).reshape(1, 2, 3))
    assert At.tolist() == A.tolist()


def test_classification_absent_and_ignored():
    # class 1 predicted but absent from gt: R_1 undefined, P_1 = 0
    A = confusion_matrix([0, 0], [0, 1])
    assert A.tolist() == [[1, 1], [0, 0]]
    s = classification_scores(A)
    assert s["R_mac"] == pytest.approx(0.5) and s["P_mac"] == pytest.approx(0.5) and np.isnan(s["R"][1])
    z = classification_scores(A, absent="zero")
    assert z["R_mac"] == pytest.approx(0.25) and z["P_mac"] == pytest.approx(0.5)
    # ignore = -1: unlabelled gt dropped; unpredicted samples dropped or counted as unassigned
    gt = np.array([0, 0, 1, -1])
    pred = np.array([0, -1, 1, 1])
    assert confusion_matrix(gt, pred).tolist() == [[1, 0], [0, 1]]
    Au = confusion_matrix(gt, pred, count_unassigned=True)
    assert Au.tolist() == [[1, 0, 1], [0, 1, 0]]
    su = classification_scores(Au)
    assert su["R"].tolist() == [0.5, 1.0] and su["R_mic"] == pytest.approx(2 / 3) and su["P_mic"] == 1.0
    e = classification_scores(np.zeros((3, 3), np.int64))
    assert all(e[k] == 0.0 for k in ("R_mic", "R_mac", "P_mac", "F_mac"))
    e = classification_scores(confusion_matrix(np.zeros(0, np.int64), np.zeros(0, np.int64)))
    assert e["F_mac"] == 0.0 and e["n"] == 0
    with pytest.raises(ValueError, match="gt"):
        confusion_matrix([0, 5], [0, 1], n_classes=3)
    with pytest.raises(ValueError, match="shape"):
        confusion_matrix([0, 1], [0])
    with pytest.raises(ValueError, match="conf"):
        classification_scores(np.zeros((2, 4)))
    with pytest.raises(TypeError, match="gt"):
        confusion_matrix(np.array([0.5, 1.0]), np.array([0, 1]))
