"""segment(..., workers=N): frames of a batch in forked worker processes (env3d_torch/_workers.py)."""
from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from env3d_torch import Frames, segment
from env3d_torch import _workers


def test_dumps_loads_round_trip_keeps_tensors_dtypes_and_shapes():
    big = torch.arange(1000, dtype=torch.float64)
    obj = {"zero_d": torch.tensor(0.5), "view": big[10:13], "strided": big.view(10, 100)[:, 3], "bool": torch.tensor([True, False]),
           "long": torch.tensor([[1, -1]], dtype=torch.long), "half": torch.tensor([1.5], dtype=torch.float16),
           "bf16": torch.tensor([2.5], dtype=torch.bfloat16), "nested": [torch.zeros(0, 3), (1, "x")], "plain": np.arange(3),
           "labels": torch.arange(-1, 9999, dtype=torch.long).view(100, 100), "wide": torch.tensor([0, 2 ** 40] * 3000, dtype=torch.long)}
    b = _workers.dumps(obj)
    assert len(_workers.dumps(obj["view"])) < 300  # a view carries only its own elements, not the 1000 of its storage
    got = _workers.loads(b)
    assert len(_workers.dumps({"labels": obj["labels"]})) < 2 * 10000 + 1000  # int16 in transit
    for k in ("zero_d", "view", "strided", "bool", "long", "half", "bf16", "labels", "wide"):
        assert got[k].dtype == obj[k].dtype and got[k].shape == obj[k].shape and torch.equal(got[k], obj[k]), k
    assert got["nested"][0].shape == (0, 3) and got["nested"][1] == (1, "x") and np.array_equal(got["plain"], np.arange(3))


def test_resolve_workers():
    assert _workers.resolve_workers(1, 8) == 1
    assert _workers.resolve_workers(4, 3) == 3  # at most one process per frame
    assert _workers.resolve_workers(2, 0) == 1
    assert 1 <= _workers.resolve_workers(0, 64) <= 64  # one per core


def test_parallel_only_from_the_main_thread():
    import threading

    got = []
    t = threading.Thread(target=lambda: got.append(_workers.parallel_available()))
    t.start()
    t.join()
    assert got == [False]


def _frames(B=2):
    from env3d_torch.data.synthetic import make_preset, render

    return [render(make_preset("kitchen", "near", seed=s, H=120, W=160), H=120, W=160).frames() for s in range(B)]


def test_workers_bad_values_raise():
    fr = _frames(1)[0]
    with pytest.raises(ValueError, match="workers"):
        segment(fr, workers=-1)
    with pytest.raises(TypeError, match="workers"):
        segment(fr, workers=1.5)
    with pytest.raises(TypeError, match="workers"):
        segment(fr, workers=True)


def test_workers_with_gradients_run_in_the_caller():
    """Inputs that require grad never leave the calling process: the records keep the graph."""
    fr = _frames(1)[0]
    d = torch.cat([fr.depth, fr.depth]).double().requires_grad_(True)
    fr2 = Frames.from_depth(d, torch.cat([fr.K, fr.K]).double())
    out = segment(fr2, workers=2)
    pl = [s for r in out for s in r.segments if "d" in s.params]
    assert len(pl) >= 2 and all(s.params["d"].requires_grad for s in pl)
    g, = torch.autograd.grad(sum(s.params["d"] for s in pl), d)
    assert torch.isfinite(g).all() and g.abs().sum() > 0


@pytest.mark.skipif(not _workers.parallel_available(), reason="no fork start method here")
def test_workers_give_the_results_of_one_frame_after_another():
    """A batch of 3 synthetic frames with workers=2 and workers=0 (one per core) against the same
    batch in the calling process: every label image and record equal, bit for bit. Run in a
    fresh interpreter with a time limit (a hanging fork would otherwise stall the suite)."""
    code = textwrap.dedent("""
        import torch
        from env3d_torch import segment
        from env3d_torch.data.synthetic import make_preset, render
        from env3d_torch.frames import Frames
        fs = [render(make_preset(n, v, seed=0, H=120, W=160), H=120, W=160).frames() for n, v in (("kitchen", "near"), ("table", "far"), ("office", "near"))]
        fr = Frames.from_depth(torch.cat([f.depth for f in fs]), torch.cat([f.K for f in fs]), color=torch.cat([f.color for f in fs]) if fs[0].color is not None else None)
        ref = segment(fr)
        for w in (2, 0):
            got = segment(fr, workers=w)
            assert len(got) == 3
            for a, b in zip(ref, got):
                assert a.labels.dtype == b.labels.dtype and torch.equal(a.labels, b.labels)
                assert len(a.segments) == len(b.segments) and len(a.segments) >= 3
                for x, y in zip(a.segments, b.segments):
                    assert (x.id, x.cls, x.n_pixels) == (y.id, y.cls, y.n_pixels)
                    assert torch.equal(x.centroid, y.centroid)
                    assert x.params.keys() == y.params.keys() and all(torch.equal(x.params[k], y.params[k]) and x.params[k].shape == y.params[k].shape for k in x.params)
                    assert (x.hull is None) == (y.hull is None) and (x.hull is None or torch.equal(x.hull, y.hull))
                    assert len(x.holes) == len(y.holes) and all(torch.equal(p, q) for p, q in zip(x.holes, y.holes))
                    assert (x.color is None) == (y.color is None) and (x.color is None or torch.equal(x.color, y.color))
        from env3d_torch import _workers
        assert _workers._POOLS, "no worker process ran"
        print("OK")
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and "OK" in r.stdout, r.stderr[-3000:]
