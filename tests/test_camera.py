import numpy as np
import pytest
import torch

from env3d_torch import Frames, project, unproject, pixel_rays, pose_to_tum, tum_to_pose, rotmat_to_quat, quat_to_rotmat, invert_pose


def plane_depth(H, W, K, n, d):
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    return -d / (rays @ n)


def Kmat(fx, fy, cx, cy):
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]])


def test_unproject_plane_exact_batch():
    Ks = np.stack([Kmat(525, 525, 319.5, 239.5), Kmat(517.3, 516.5, 318.6, 255.3)])
    n = np.array([0.2, -0.3, -1.0]); n /= np.linalg.norm(n)
    deps = np.stack([plane_depth(48, 64, K, n, 2.0) for K in Ks])
    P = unproject(Frames.from_depth(deps, Ks))
    assert P.shape == (2, 3, 48, 64) and P.dtype == torch.float64
    res = torch.einsum("c,bchw->bhw", torch.from_numpy(n), P) + 2.0
    assert res.abs().max() < 1e-9
    # batch equals one by one
    P0 = unproject(Frames.from_depth(deps[:1], Ks[:1]))
    assert torch.allclose(P[:1], P0)


def test_project_roundtrip_and_pixel_centres():
    K = torch.tensor(Kmat(500, 510, 30.0, 20.0))[None]
    d = torch.rand(1, 1, 40, 60, dtype=torch.float64) + 0.5
    P = unproject(d, K)
    uv, z = project(P, K)
    v, u = torch.meshgrid(torch.arange(40.0), torch.arange(60.0), indexing="ij")
    assert torch.allclose(uv[0, 0], u.double(), atol=1e-9) and torch.allclose(uv[0, 1], v.double(), atol=1e-9)
    assert torch.allclose(z, d)


def test_invalid_points_are_zero():
    d = torch.zeros(1, 1, 4, 4)
    d[0, 0, 1, 1] = 1.0
    P = unproject(d, torch.tensor(Kmat(5, 5, 2, 2), dtype=torch.float32)[None])
    assert (P[0, :, 0, 0] == 0).all() and P[0, 2, 1, 1] == 1.0


def test_unproject_gradcheck():
    K = torch.tensor(Kmat(5.0, 6.0, 2.0, 1.5), requires_grad=True)[None]
    d = (torch.rand(1, 1, 3, 4, dtype=torch.float64) + 1).requires_grad_()
    assert torch.autograd.gradcheck(lambda d, K: unproject(d, K), (d, K.detach().clone().requires_grad_()))


def test_rays_cached_and_grad_not_cached():
    K = torch.tensor(Kmat(5, 5, 2, 2), dtype=torch.float32)[None]
    assert pixel_rays(K, 4, 4) is pixel_rays(K.clone(), 4, 4)
    Kg = K.clone().requires_grad_()
    assert pixel_rays(Kg, 4, 4).requires_grad


def test_pose_tum_roundtrip():
    from scipy.spatial.transform import Rotation

    R = Rotation.random(10, random_state=0)
    T = torch.eye(4, dtype=torch.float64).repeat(10, 1, 1)
    T[:, :3, :3] = torch.from_numpy(R.as_matrix())
    T[:, :3, 3] = torch.randn(10, 3, dtype=torch.float64)
    row = pose_to_tum(T)
    q_ref = R.as_quat()
    q_ref = np.where(q_ref[:, 3:] < 0, -q_ref, q_ref)
    assert np.allclose(row[:, 3:].numpy(), q_ref, atol=1e-12)
    assert torch.allclose(tum_to_pose(row), T, atol=1e-12)
    assert torch.allclose(invert_pose(T) @ T, torch.eye(4, dtype=torch.float64).expand(10, 4, 4), atol=1e-12)
    assert torch.allclose(quat_to_rotmat(rotmat_to_quat(T[:, :3, :3])), T[:, :3, :3], atol=1e-12)


def test_bad_input():
    with pytest.raises(TypeError, match="K"):
        unproject(torch.ones(1, 1, 2, 2))
    with pytest.raises(ValueError, match="K"):
        unproject(torch.ones(1, 1, 2, 2), torch.ones(2, 3, 3))
    with pytest.raises(TypeError, match="depth"):
        unproject(torch.ones(1, 1, 2, 2, dtype=torch.int64), torch.eye(3)[None])
    with pytest.raises(ValueError, match="points"):
        project(torch.ones(1, 2, 4), torch.eye(3)[None])
    with pytest.raises(ValueError, match="row"):
        tum_to_pose(torch.ones(3, 6))
