"""TUM reader, trajectory IO and the real-dataset readers."""
from __future__ import annotations

import math
import pathlib

import numpy as np
import pytest
import torch

from env3d_torch import Frames, data_root, unproject
from env3d_torch.data.tum import (
    INTRINSICS, TumSequence, associate, interpolate_poses, read_file_list, read_tum_trajectory,
    resolve_intrinsics, write_tum_trajectory,
)
from env3d_torch.data import readers

DATA = data_root()


def need(*parts) -> pathlib.Path:
    p = DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"data missing: {p}")
    return p


def reference_associate(first: dict, second: dict, max_difference: float, offset: float = 0.0):
    """TUM associate.py's rule, written out literally (all pairs, sort, greedy)."""
    fk, sk = list(first), list(second)
    cand = sorted((abs(a - (b + offset)), a, b) for a in fk for b in sk if abs(a - (b + offset)) < max_difference)
    out = []
    for _, a, b in cand:
        if a in fk and b in sk:
            fk.remove(a)
            sk.remove(b)
            out.append((a, b))
    return sorted(out)


def Rz(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


# ------------------------------------------------------------------------------ tiny TUM folder
@pytest.fixture()
def tiny(tmp_path):
    """A hand-made TUM-layout folder; its association is derived by hand in the tests."""
    import cv2

    root = tmp_path / "rgbd_dataset_freiburg2_tiny"
    (root / "depth").mkdir(parents=True)
    (root / "rgb").mkdir()
    d_ts = ["1.000000", "1.008000", "1.050000"]
    c_ts = ["1.006000", "1.020000", "1.100000"]
    for k, t in enumerate(d_ts):
        img = np.full((6, 8), 5000 * (k + 1), np.uint16)
        img[0, 0] = 0
        img[1, 1] = 7   # the invalid_value test marks this raw value as missing
        cv2.imwrite(str(root / "depth" / f"{t}.png"), img)
    for k, t in enumerate(c_ts):
        img = np.zeros((6, 8, 3), np.uint8)
        img[..., 2] = 255  # red in BGR
        img[..., 1] = 10 * k
        cv2.imwrite(str(root / "rgb" / f"{t}.png"), img)
    (root / "depth.txt").write_text("# depth maps\n# timestamp filename\n" + "".join(f"{t} depth/{t}.png\n" for t in d_ts))
    (root / "rgb.txt").write_text("# color images\n" + "".join(f"{t}\trgb/{t}.png\n" for t in c_ts))
    # ground truth: translation x = t - 1 (m), rotation about z by 1000 deg/s * (t - 1)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t in (0.99, 1.0, 1.01, 1.02, 1.05, 1.06):
        a = math.radians(1000 * (t - 1))
        lines.append(f"{t:.4f} {t - 1:.4f} 0 0 0 0 {math.sin(a / 2):.12f} {math.cos(a / 2):.12f}")
    (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return root


def test_associate_greedy_by_hand():
    # candidates (|a-b| < 0.02): (1.000,1.006) .006, (1.008,1.006) .002, (1.008,1.020) .012;
    # (1.000,1.020) = 0.020 is not < 0.02. Greedy by difference: (1.008,1.006) first, which blocks both
    # others -> one match, and depth 1.000 stays unmatched although 1.006 is its nearest colour frame.
    i, j = associate([1.000, 1.008, 1.050], [1.006, 1.020, 1.100], 0.02)
    assert i.tolist() == [1] and j.tolist() == [0]
    # a wider tolerance lets 1.000 take 1.020 and 1.050 take 1.020? no: 1.020 is used by 1.008 ...
    # candidates at 0.06: sorted .002 (1.008,1.006), .006 (1.000,1.006), .012 (1.008,1.020),
    # .02 (1.000,1.020), .03 (1.050,1.020), .05 (1.050,1.100), ... -> (1.008,1.006), (1.000,1.020), (1.050,1.100)
    i, j = associate([1.000, 1.008, 1.050], [1.006, 1.020, 1.100], 0.06)
    assert list(zip(i.tolist(), j.tolist())) == [(0, 1), (1, 0), (2, 2)]
    assert associate([], [1.0])[0].size == 0
    with pytest.raises(ValueError, match="max_difference"):
        associate([1.0], [1.0], 0.0)


def test_associate_matches_reference_rule_random():
    rng = np.random.default_rng(3)
    for trial in range(20):
        a = np.round(np.sort(rng.uniform(0, 2, rng.integers(1, 40))), 3)
        b = np.round(np.sort(rng.uniform(0, 2, rng.integers(1, 40))), 3)  # rounding makes ties
        a, b = np.unique(a), np.unique(b)
        md = [0.01, 0.03, 0.2][trial % 3]
        off = 0.0 if trial % 4 else 0.005
        i, j = associate(a, b, md, off)
        ref = reference_associate({float(x): 0 for x in a}, {float(x): 0 for x in b}, md, off)
        assert [(float(a[p]), float(b[q])) for p, q in zip(i, j)] == ref


def test_tiny_sequence(tiny):
    seq = TumSequence(tiny)
    assert len(seq) == 3
    assert seq.intrinsics == INTRINSICS["fr2"]  # from 'freiburg2' in the folder name
    fr = seq.frames()
    assert isinstance(fr, Frames) and fr.depth.shape == (3, 1, 6, 8) and fr.depth.dtype == torch.float32
    assert torch.allclose(fr.depth[:, 0, 2, 2], torch.tensor([1.0, 2.0, 3.0]))  # 5000 per metre
    assert not fr.valid[0, 0, 0, 0] and fr.depth[0, 0, 0, 0] == 0
    assert torch.allclose(fr.K[0], torch.tensor([[520.9, 0, 325.1], [0, 521.0, 249.7], [0, 0, 1.0]]))
    assert torch.allclose(fr.timestamps, torch.tensor([1.0, 1.008, 1.05], dtype=torch.float64))
    # nearest ground truth: 1.000 -> 1.00, 1.008 -> 1.01, 1.050 -> 1.05
    assert torch.allclose(seq.gt_poses[:, 0, 3], torch.tensor([0.0, 0.01, 0.05], dtype=torch.float64), atol=1e-9)
    R = seq.gt_poses[:, :3, :3]
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(3, 3, 3), atol=1e-9)
    assert torch.allclose(seq.gt_poses[1, :3, :3], torch.as_tensor(Rz(10.0)), atol=1e-9)
    # batches and single frames equal the full batch
    parts = list(seq.batches(2))
    assert [p.B for p in parts] == [2, 1]
    assert torch.equal(Frames.cat(parts).depth, fr.depth)
    assert torch.equal(seq[2].depth, fr.depth[2:3])
    assert seq.frames(0, 3, 2).timestamps.tolist() == [1.0, 1.05]
    assert len(list(seq)) == 3
    with pytest.raises(IndexError):
        seq[3]


def test_tiny_color_interpolation_and_overrides(tiny):
    seq = TumSequence(tiny, with_color=True)  # hand association above: only depth 1.008 <-> rgb 1.006
    assert len(seq) == 1 and seq.timestamps.tolist() == [1.008]
    fr = seq.frames()
    assert fr.color.shape == (1, 3, 6, 8)
    assert torch.allclose(fr.color[0, :, 0, 0], torch.tensor([1.0, 0.0, 0.0]))  # RGB order, [0, 1]
    seq = TumSequence(tiny, gt_mode="interpolate", depth_scale=1000, intrinsics=(100, 110, 3.5, 2.5), max_frames=2,
                      invalid_value=7)
    assert len(seq) == 2
    # 1.008 lies between GT 1.00 and 1.01: x = 0.008, rotation 8 deg (slerp of 0 and 10 deg)
    assert seq.gt_poses[1, 0, 3].item() == pytest.approx(0.008, abs=1e-9)
    assert torch.allclose(seq.gt_poses[1, :3, :3], torch.as_tensor(Rz(8.0)), atol=1e-9)
    fr = seq.frames()
    assert fr.depth[0, 0, 2, 2].item() == pytest.approx(5.0) and fr.depth[0, 0, 1, 1].item() == 0
    assert fr.K[0, 0, 0].item() == 100 and fr.K[0, 1, 2].item() == 2.5


def test_tiny_errors(tiny, tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        TumSequence(tmp_path / "nowhere")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="depth.txt"):
        TumSequence(empty)
    (tiny / "rgb.txt").unlink()
    with pytest.raises(FileNotFoundError, match="rgb.txt"):
        TumSequence(tiny, with_color=True)
    for bad in ("fr7", (1.0, 2.0, 3.0), (0.0, 1.0, 2.0, 3.0), (float("nan"), 1, 1, 1), "xyz"):
        with pytest.raises(ValueError, match="intrinsics"):
            TumSequence(tiny, intrinsics=bad)
    with pytest.raises(ValueError, match="depth_scale"):
        TumSequence(tiny, depth_scale=0)
    with pytest.raises(ValueError, match="max_frames"):
        TumSequence(tiny, max_frames=0)
    with pytest.raises(ValueError, match="gt_mode"):
        TumSequence(tiny, gt_mode="cubic")
    seq = TumSequence(tiny)
    with pytest.raises(ValueError, match="batch_size"):
        next(seq.batches(0))
    (tiny / "depth" / "1.050000.png").unlink()
    with pytest.raises(FileNotFoundError, match="1.050000.png"):
        seq.frames()


def test_associations_file_folder(tiny):
    # an ICL-NUIM-like folder: no depth.txt / rgb.txt, only associate.py output "t_rgb rgb t_depth depth"
    (tiny / "depth.txt").unlink()
    (tiny / "rgb.txt").unlink()
    (tiny / "associations.txt").write_text("1.020000 rgb/1.020000.png 1.008000 depth/1.008000.png\n"
                                           "1.006000 rgb/1.006000.png 1.000000 depth/1.000000.png\n")
    seq = TumSequence(tiny, with_color=True)
    assert seq.timestamps.tolist() == [1.0, 1.008] and seq.color_timestamps.tolist() == [1.006, 1.02]
    fr = seq.frames()
    assert torch.allclose(fr.depth[:, 0, 2, 2], torch.tensor([1.0, 2.0])) and fr.color[1, 1, 0, 0].item() == pytest.approx(10 / 255)
    assert len(TumSequence(tiny)) == 2


def test_empty_sequence_and_no_groundtruth(tmp_path):
    root = tmp_path / "seq"
    root.mkdir()
    (root / "depth.txt").write_text("# nothing here\n")
    seq = TumSequence(root)
    assert len(seq) == 0 and list(seq.batches(4)) == [] and seq.gt_poses is None
    with pytest.raises(ValueError, match="no frames"):
        seq.frames()


def test_resolve_intrinsics():
    assert resolve_intrinsics(None, "/x/tum_fr1_rpy") == INTRINSICS["fr1"]
    assert resolve_intrinsics(None, "/x/rgbd_dataset_freiburg3_long_office") == INTRINSICS["fr3"]
    assert resolve_intrinsics(None, "/x/my_sequence") == INTRINSICS["default"]
    assert resolve_intrinsics("freiburg1") == INTRINSICS["fr1"]
    assert resolve_intrinsics([1, 2, 3, 4]) == (1.0, 2.0, 3.0, 4.0)
    assert resolve_intrinsics(np.array([[5, 0, 1], [0, 6, 2], [0, 0, 1]])) == (5.0, 6.0, 1.0, 2.0)
    from omegaconf import OmegaConf

    assert resolve_intrinsics(OmegaConf.create({"k": [517.3, 516.5, 318.6, 255.3]}).k) == INTRINSICS["fr1"]


def test_trajectory_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation

    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 1, (5, 3))).as_matrix()
    T[:, :3, 3] = rng.normal(0, 2, (5, 3))
    ts = 1305031229.5 + np.arange(5) / 30
    p = write_tum_trajectory(tmp_path / "sub" / "traj.txt", ts, T)
    t2, T2 = read_tum_trajectory(p)
    assert np.allclose(t2.numpy(), ts, atol=1e-6) and np.allclose(T2.numpy(), T, atol=1e-8)
    rows = read_file_list(p)
    assert len(rows) == 5 and len(rows[0][1]) == 7
    write_tum_trajectory(tmp_path / "e.txt", np.zeros(0), np.zeros((0, 4, 4)))
    assert read_tum_trajectory(tmp_path / "e.txt")[1].shape == (0, 4, 4)
    with pytest.raises(ValueError, match="T_wc"):
        write_tum_trajectory(tmp_path / "x.txt", ts, T[:, :3])
    with pytest.raises(ValueError, match="timestamps"):
        write_tum_trajectory(tmp_path / "x.txt", ts[:2], T)
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        read_tum_trajectory(tmp_path / "missing.txt")


def test_interpolate_poses_clamps_outside():
    g_ts = torch.tensor([0.0, 1.0], dtype=torch.float64)
    g_T = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    g_T[1, :3, 3] = torch.tensor([2.0, 0, 0])
    T, dt = interpolate_poses(torch.tensor([-1.0, 0.25, 3.0], dtype=torch.float64), g_ts, g_T)
    assert T[:, 0, 3].tolist() == pytest.approx([0.0, 0.5, 2.0])
    assert dt.tolist() == pytest.approx([1.0, 0.25, 2.0])


# ------------------------------------------------------------------------------ real TUM data
def test_tum_fr1_rpy_association_and_frames():
    root = need("tum_fr1_rpy", "depth.txt").parent
    import cv2

    seq = TumSequence(root, with_color=True)
    d = dict(read_file_list(root / "depth.txt"))
    c = dict(read_file_list(root / "rgb.txt"))
    ref = reference_associate(d, c, 0.02)
    assert seq.timestamps.tolist() == [a for a, _ in ref]
    assert seq.color_timestamps.tolist() == [b for _, b in ref]
    assert seq.intrinsics == INTRINSICS["fr1"]
    fr = seq.frames(0, 3)
    assert fr.depth.shape == (3, 1, 480, 640) and fr.color.shape == (3, 3, 480, 640)
    raw = cv2.imread(str(seq.depth_files[1]), cv2.IMREAD_UNCHANGED)
    assert torch.allclose(fr.depth[1, 0], torch.from_numpy(raw.astype(np.float32) / 5000.0))
    full = TumSequence(root, max_frames=40)
    assert len(full) == 40 and full.gt_poses.shape == (40, 4, 4) and full.gt_poses.dtype == torch.float64
    R = full.gt_poses[:, :3, :3]
    assert torch.allclose(R.transpose(1, 2) @ R, torch.eye(3, dtype=torch.float64).expand(40, 3, 3), atol=1e-6)
    assert torch.allclose(torch.linalg.det(R), torch.ones(40, dtype=torch.float64), atol=1e-6)
    assert float(full.gt_dt.max()) < 0.006  # GT at 100 Hz
    interp = TumSequence(root, max_frames=40, gt_mode="interpolate")
    assert float((interp.gt_poses[:, :3, 3] - full.gt_poses[:, :3, 3]).norm(dim=1).max()) < 0.02


# ------------------------------------------------------------------------------ other readers
def test_fit_intrinsics_exact_synthetic():
    H, W = 12, 16
    z = 1.0 + 0.1 * np.random.default_rng(0).random((H, W))
    v, u = np.mgrid[0:H, 0:W]
    fx, fy, cx, cy = 500.0, 510.0, 7.3, 5.9
    xyz = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], -1)
    xyz[0, :] = np.nan
    k, rms = readers.fit_intrinsics(xyz)
    assert np.allclose(k, (fx, fy, cx, cy), atol=1e-6) and rms < 1e-8
    with pytest.raises(ValueError, match="valid points"):
        readers.fit_intrinsics(np.full((4, 4, 3), np.nan))
    with pytest.raises(ValueError, match="xyz"):
        readers.fit_intrinsics(np.zeros((4, 3)))


def test_pcl_organized():
    p = need("pcl_organized", "table_scene_mug_stereo_textured.pcd")
    from env3d_torch.data.io import read_pcd_organized

    fr = readers.read_pcl_organized(p)
    assert fr.depth.shape == (1, 1, 480, 640) and fr.color.shape == (1, 3, 480, 640)
    xyz, _ = read_pcd_organized(p)
    P = unproject(fr)[0].permute(1, 2, 0).numpy()
    m = np.isfinite(xyz).all(-1)
    assert np.abs(P[m] - xyz[m]).max() < 1e-4  # the fitted K reproduces the cloud
    assert fr.meta["fit_rms_px"][0] < 0.05
    assert fr.K[0, 0, 0].item() == pytest.approx(964.36, abs=0.1)  # stereo cloud, not the Kinect default
    k = readers.read_pcl_organized([p], intrinsics="kinect", with_color=False)
    assert k.color is None and k.K[0, 0, 0].item() == 525.0
    with pytest.raises(FileNotFoundError, match="nope.pcd"):
        readers.read_pcl_organized(p.parent / "nope.pcd")


def test_open3d_rgbd():
    root = need("open3d_rgbd", "trajectory.log").parent
    fr, gt = readers.read_open3d_rgbd(root)
    assert fr.depth.shape == (5, 1, 480, 640) and fr.color.shape == (5, 3, 480, 640)
    assert 0.3 < float(fr.depth[fr.valid].min()) and float(fr.depth.max()) < 5.0  # millimetres -> metres
    assert fr.K[0, 0, 0].item() == 525.0 and fr.K[0, 0, 2].item() == 319.5
    assert gt.shape == (5, 4, 4) and fr.pose_guess.shape == (5, 4, 4)
    R = gt[:, :3, :3]
    assert torch.allclose(R.transpose(1, 2) @ R, torch.eye(3, dtype=torch.float64).expand(5, 3, 3), atol=1e-6)
    # odometry and ground truth agree on the frame-to-frame motion (~2.3 cm per frame)
    rel_g = torch.linalg.inv(gt[:-1]) @ gt[1:]
    rel_o = torch.linalg.inv(fr.pose_guess[:-1].double()) @ fr.pose_guess[1:].double()
    assert float((rel_g[:, :3, 3] - rel_o[:, :3, 3]).norm(dim=1).max()) < 0.005
    one = readers.read_open3d_single(root / "other_formats" / "TUM_depth.png", root / "other_formats" / "TUM_color.png")
    assert one.depth.shape == (1, 1, 480, 640) and 1.0 < float(one.depth[one.valid].median()) < 4.0
    nyu = readers.read_open3d_single(root / "other_formats" / "NYU_depth.pgm", fmt="nyu")
    assert 1.0 < float(nyu.depth[nyu.valid].median()) < 6.0
    with pytest.raises(ValueError, match="fmt"):
        readers.read_open3d_single(root / "other_formats" / "TUM_depth.png", fmt="kinect")


def test_read_log_trajectory(tmp_path):
    p = tmp_path / "t.log"
    p.write_text("0 0 1\n1 0 0 1\n0 1 0 2\n0 0 1 3\n0 0 0 1\n1 1 2\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    meta, T = readers.read_log_trajectory(p)
    assert meta.tolist() == [[0, 0, 1], [1, 1, 2]] and T[0, :3, 3].tolist() == [1, 2, 3]
    p.write_text("0 0 1\n1 0 0 1\n")
    with pytest.raises(ValueError, match="5 lines"):
        readers.read_log_trajectory(p)


def test_abw_depth_and_labels():
    root = need("abw", "abw.test.0.range").parent
    fr, lab = readers.read_abw(root, indices=[0, 3])
    assert fr.depth.shape == (2, 1, 512, 512) and lab.shape == (2, 512, 512) and lab.dtype == torch.int64
    assert fr.meta["indices"] == [0, 3]
    assert fr.K[0, 0, 0].item() == pytest.approx(1610.981722) and fr.K[0, 1, 1].item() == pytest.approx(1.4508 * 1610.981722)
    assert fr.K[1, 0, 0].item() == pytest.approx(1586.072821)
    # GT regions are planes after the conversion (README: 0.3-0.5 mm RMS): check the largest one
    P = unproject(fr).double()
    for b in range(2):
        ids, cnt = torch.unique(lab[b][lab[b] >= 10], return_counts=True)
        m = (lab[b] == ids[cnt.argmax()]) & fr.valid[b, 0]
        X = P[b][:, m].T
        Xc = X - X.mean(0)
        rms = torch.linalg.svdvals(Xc)[-1] / math.sqrt(X.shape[0])
        assert rms < 1.5e-3, rms
    one, lab1 = readers.read_abw(root / "abw.test.3.range")
    assert torch.equal(one.depth[0], fr.depth[1]) and torch.equal(lab1[0], lab[1])
    with pytest.raises(FileNotFoundError, match="99"):
        readers.read_abw(root, indices=[99])


def test_abw_segment_labels():
    L = readers.abw_segment_labels(np.array([[0, 1, 2, 10, 25]]))
    assert L.tolist() == [[-1, -1, -1, 10, 25]] and L.dtype == torch.int64
    with pytest.raises(TypeError, match="labels"):
        readers.abw_segment_labels(np.array([0.5]))


def test_abw_to_depth_formula():
    R = np.array([[0, 100]], np.uint8)
    z = readers.abw_to_depth(R, 1)
    assert z[0, 0] == 0 and z[0, 1] == pytest.approx((100 / 0.791686 + 771.016866) / 1000, rel=1e-6)
    assert readers.abw_calibration(19)["offset"] == 785.410786


def test_cape():
    root = need("cape_example", "calib_params.xml").parent
    cal = readers.read_cape_calibration(root / "calib_params.xml")
    assert cal["K_ir"].shape == (3, 3) and cal["R"].shape == (3, 3) and cal["t"].shape == (3,)
    assert np.allclose(cal["R"] @ cal["R"].T, np.eye(3), atol=1e-4)
    fr = readers.read_cape(root)
    assert fr.depth.shape == (1, 1, 480, 640) and fr.color.shape == (1, 3, 480, 640)
    assert fr.K[0, 0, 0].item() == pytest.approx(575.9268544880447)
    assert 0.3 < float(fr.depth[fr.valid].median()) < 5.0
    assert float(fr.color[0][:, fr.valid[0, 0]].mean()) > 0.05  # most depth pixels found a colour
    with pytest.raises(FileNotFoundError, match="calib_params.xml"):
        readers.read_cape(root.parent)


def test_open_dataset_dispatch(tiny):
    seq = readers.open_dataset("tum", name="tum", path=str(tiny), intrinsics=[1, 2, 3, 4])
    assert isinstance(seq, TumSequence) and seq.intrinsics == (1.0, 2.0, 3.0, 4.0)
    with pytest.raises(ValueError, match="name"):
        readers.open_dataset("kitti")


def test_data_configs_match_signatures():
    import inspect

    from omegaconf import OmegaConf

    cfg = pathlib.Path(__file__).resolve().parents[1] / "configs" / "data"
    for name, f in [("tum", TumSequence), ("pcl", readers.read_pcl_organized), ("open3d_rgbd", readers.read_open3d_rgbd),
                    ("abw", readers.read_abw), ("cape", readers.read_cape)]:
        c = OmegaConf.load(cfg / f"{name}.yaml")
        assert c.name == name
        assert set(c) - {"name"} == set(inspect.signature(f).parameters) - {"self"}, name
        for k, p in inspect.signature(f).parameters.items():
            if k not in ("self", "path", "paths") and p.default is not inspect.Parameter.empty:
                assert c[k] == p.default, (name, k)
