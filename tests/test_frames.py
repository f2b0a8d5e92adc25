import numpy as np
import pytest
import torch

from env3d_torch import Frames

K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]], np.float32)


def test_from_uint16_scales_and_marks_invalid():
    raw = np.array([[0, 5000], [10000, 2500]], np.uint16)
    f = Frames.from_depth(raw, K, depth_scale=5000)
    assert f.depth.shape == (1, 1, 2, 2) and f.depth.dtype == torch.float32
    assert torch.allclose(f.depth[0, 0], torch.tensor([[0.0, 1.0], [2.0, 0.5]]))
    assert f.valid[0, 0].tolist() == [[False, True], [True, True]]
    assert f.K.shape == (1, 3, 3)


def test_batch_shapes_and_K_broadcast():
    d = np.ones((3, 4, 5), np.float32)
    f = Frames.from_depth(d, K)
    assert f.depth.shape == (3, 1, 4, 5) and f.K.shape == (3, 3, 3) and len(f) == 3
    f2 = Frames.from_depth(torch.ones(3, 1, 4, 5), np.stack([K] * 3))
    assert torch.equal(f.depth, f2.depth)
    assert f[1].B == 1 and f[0:2].B == 2
    assert Frames.cat([f, f2]).B == 6


def test_nan_inf_negative_become_invalid():
    d = np.array([[np.nan, np.inf], [-1.0, 2.0]], np.float32)
    f = Frames.from_depth(d, K)
    assert f.depth[0, 0].tolist() == [[0.0, 0.0], [0.0, 2.0]]
    assert f.valid.sum() == 1


def test_float64_and_grad_kept():
    d = torch.full((1, 4, 4), 2.0, dtype=torch.float64, requires_grad=True)
    f = Frames.from_depth(d, K)
    assert f.dtype == torch.float64 and f.K.dtype == torch.float64
    f.depth.sum().backward()
    assert d.grad is not None and torch.all(d.grad == 1)


def test_color_uint8_and_amplitude():
    d = np.ones((2, 4, 5), np.float32)
    c = np.full((2, 4, 5, 3), 255, np.uint8)
    f = Frames.from_depth(d, K, color=c, amplitude=np.ones((2, 4, 5)), timestamps=[0.0, 0.1])
    assert f.color.shape == (2, 3, 4, 5) and float(f.color.max()) == 1.0
    assert f.amplitude.shape == (2, 1, 4, 5) and f.timestamps.dtype == torch.float64


@pytest.mark.parametrize(
    "kwargs,exc,word",
    [
        (dict(depth=np.ones((2, 2, 2, 2, 2), np.float32), K=K), ValueError, "depth"),
        (dict(depth=np.ones((4, 4), np.uint16), K=K), TypeError, "depth_scale"),
        (dict(depth=np.ones((4, 4), np.float32), K=np.ones((2, 2))), ValueError, "K"),
        (dict(depth=np.ones((4, 4), np.float32), K=np.full((3, 3), np.nan)), ValueError, "K"),
        (dict(depth=np.ones((2, 4, 4), np.float32), K=np.stack([K] * 3)), ValueError, "batch"),
        (dict(depth="x", K=K), TypeError, "depth"),
        (dict(depth=np.ones((4, 4), np.float32), K=K, depth_scale=-1), ValueError, "depth_scale"),
        (dict(depth=np.ones((2, 4, 4), np.float32), K=K, color=np.ones((3, 4, 4, 3))), ValueError, "color"),
        (dict(depth=np.ones((4, 4), bool), K=K), TypeError, "depth"),
    ],
)
def test_bad_input(kwargs, exc, word):
    with pytest.raises(exc, match=word):
        Frames.from_depth(**kwargs)


def test_from_files_png_npy(tmp_path):
    import cv2

    raw = (np.arange(20, dtype=np.uint16).reshape(4, 5) * 1000)
    cv2.imwrite(str(tmp_path / "d.png"), raw)
    np.save(tmp_path / "d.npy", raw.astype(np.float32) / 5000)
    f = Frames.from_files([tmp_path / "d.png", tmp_path / "d.png"], K, depth_scale=5000)
    g = Frames.from_files(tmp_path / "d.npy", K)
    assert f.B == 2 and torch.allclose(f.depth[0], g.depth[0])
    with pytest.raises(FileNotFoundError):
        Frames.from_files(tmp_path / "missing.png", K, depth_scale=5000)


def test_from_files_pcd(tmp_path):
    import open3d as o3d

    H, W = 3, 4
    z = np.full((H, W), 1.5, np.float32)
    z[0, 0] = np.nan
    v, u = np.mgrid[0:H, 0:W]
    xyz = np.stack([(u - 1.5) / 525 * z, (v - 1) / 525 * z, z], -1).reshape(-1, 3)
    pc = o3d.t.geometry.PointCloud(o3d.core.Tensor(xyz))
    path = tmp_path / "c.pcd"
    o3d.t.io.write_point_cloud(str(path), pc, write_ascii=True)
    txt = path.read_text().replace(f"WIDTH {H*W}", f"WIDTH {W}").replace("HEIGHT 1", f"HEIGHT {H}")
    path.write_text(txt)
    f = Frames.from_files(path, K)
    assert f.depth.shape == (1, 1, H, W) and not f.valid[0, 0, 0, 0] and float(f.depth[0, 0, 1, 1]) == pytest.approx(1.5)
