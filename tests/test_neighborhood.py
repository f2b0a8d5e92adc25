import pytest
import torch

from env3d_torch.neighborhood import ordered_neighbors, search_mask


def _grid_points(H=9, W=11, z=1.0, dtype=torch.float32):
    v, u = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij")
    P = torch.stack([u * 0.01, v * 0.01, torch.full_like(u, z)])[None]
    return P


def test_full_window_and_sizes():
    m = search_mask(3, 1, 1)
    assert m.shape == (48, 2)
    assert len({tuple(o) for o in m.tolist()}) == 48
    assert (0, 0) not in {tuple(o) for o in m.tolist()}
    assert m.abs().max() == 3
    # lattice: s_f = s_p = 2, radius 6 -> 7x7 lattice minus centre
    m2 = search_mask(6, 2, 2)
    assert m2.shape == (48, 2) and (m2 % 2 == 0).all()
    # frames at 3 and 6, every point: 24 + 48
    assert search_mask(6, 3, 1).shape == (72, 2)
    # only the frame corners and axis points with s_p = r
    assert search_mask(4, 4, 4).shape == (8, 2)


@pytest.mark.parametrize("r,sf,sp", [(3, 1, 1), (6, 2, 2), (5, 2, 3), (6, 3, 1)])
def test_mask_symmetric(r, sf, sp):
    s = {tuple(o) for o in search_mask(r, sf, sp).tolist()}
    for du, dv in s:
        assert (-du, -dv) in s and (-dv, du) in s and (du, -dv) in s
        assert max(abs(du), abs(dv)) % sf == 0


def test_values_are_shifted_points_and_gate():
    P = _grid_points()
    P[..., :, 6:] += torch.tensor([0, 0, 0.5]).view(1, 3, 1, 1)  # depth step between columns 5 and 6
    valid = torch.ones(1, 1, 9, 11, dtype=torch.bool)
    valid[0, 0, 4, 2] = False
    offs, vals, nv = ordered_neighbors(P, valid, radius=2, s_f=1, s_p=1, z_th=0.1)
    K = offs.shape[0]
    assert vals.shape == (1, K, 3, 9, 11) and nv.shape == (1, K, 1, 9, 11)
    for k, (du, dv) in enumerate(offs.tolist()):
        for v, u in [(4, 4), (0, 0), (8, 10), (4, 5)]:
            vv, uu = v + dv, u + du
            inside = 0 <= vv < 9 and 0 <= uu < 11
            if inside:
                assert torch.equal(vals[0, k, :, v, u], P[0, :, vv, uu])
                same_side = (uu >= 6) == (u >= 6)
                expect = bool(valid[0, 0, vv, uu]) and same_side and bool(valid[0, 0, v, u])
            else:
                assert (vals[0, k, :, v, u] == 0).all()
                expect = False
            assert bool(nv[0, k, 0, v, u]) == expect, (du, dv, v, u)


def test_bad_inputs():
    P = _grid_points()
    with pytest.raises(TypeError, match="points"):
        ordered_neighbors(P.numpy())
    with pytest.raises(ValueError, match="points"):
        ordered_neighbors(P[:, :2])
    with pytest.raises(ValueError, match="radius"):
        ordered_neighbors(P, radius=0)
    with pytest.raises(ValueError, match="s_f"):
        search_mask(2, 3, 1)
    with pytest.raises(TypeError, match="s_p"):
        search_mask(2, 1, 1.5)
    with pytest.raises(ValueError, match="z_th"):
        ordered_neighbors(P, z_th=-1)
    with pytest.raises(TypeError, match="valid"):
        ordered_neighbors(P, valid=torch.ones(1, 1, 9, 11))
    with pytest.raises(ValueError, match="valid"):
        ordered_neighbors(P, valid=torch.ones(1, 1, 9, 10, dtype=torch.bool))


def test_all_invalid_and_grad():
    P = torch.zeros(2, 3, 6, 7)
    offs, vals, nv = ordered_neighbors(P)
    assert not nv.any()
    P = _grid_points(5, 6, dtype=torch.float64).requires_grad_(True)
    _, vals, _ = ordered_neighbors(P, radius=1)
    vals.sum().backward()
    assert P.grad is not None and torch.isfinite(P.grad).all()
