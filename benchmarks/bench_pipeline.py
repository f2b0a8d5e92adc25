"""Point-map update speed inside the pipeline (issue #6, known problem #1), side by side with
Open3D in the same run.

A 640x480 TUM fr1/rpy frame (synthetic kitchen frame when the data is absent) is integrated
into a map pre-filled with the preceding frames (ground-truth poses):

* ``old PointMap``: the class as it was before this work (read from git history, commit
  ``e84ed3e``), stride 1 and 2, and its carving;
* ``reference``: the previous implementation's core algorithm on pre-transformed points (float64 points, ``torch.unique`` with
  ``return_inverse``, ``index_add_`` sums, ``index_put_`` merge; 3 state arrays instead of 8,
  i.e. slightly favoured) at stride 1;
* ``PointMap`` now: float32 one pass, ``np.unique`` + ``np.bincount`` grouping, one
  ``searchsorted`` + ``index_copy_`` merge; stride 1, stride 2 (default) and a batch of 8 frames
  in one call (per frame);
* carving: every voxel vs ``carve_subsample=4`` (default);
* grouping alone: ``torch.unique(return_inverse)`` vs ``np.unique``;
* peers: Open3D ``voxel_down_sample`` of the frame and Open3D KNN-30 normal estimation (the
  pipeline check's yardstick).

Median of ``--repeats`` runs (wall and process CPU time), torch with 1 thread. The CPU is shared
with other jobs: absolute times are pessimistic, compare the rows of one run.

    .venv/bin/python benchmarks/bench_pipeline.py [--repeats 7]   # -> benchmarks/results/pipeline.json
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from env3d_torch.maps import PointMap  # noqa: E402
from env3d_torch.maps.point_map import pack_keys  # noqa: E402


def timeit(fn, setup=None, repeats=7):
    ws, cs = [], []
    for _ in range(repeats):
        arg = setup() if setup else None
        t, c = time.perf_counter(), time.process_time()
        fn(arg)
        ws.append(time.perf_counter() - t)
        cs.append(time.process_time() - c)
    return {"wall_ms": float(np.median(ws) * 1e3), "cpu_ms": float(np.median(cs) * 1e3), "best_ms": float(np.min(ws) * 1e3)}


def reference_integrate(state: dict, P: torch.Tensor, voxel: float) -> None:
    """The previous algorithm (float64 keys, torch.unique with inverse, index_put merge)."""
    P = P.to(torch.float64)
    keys = pack_keys(torch.floor(P / voxel).to(torch.int64))
    uk, inv, cnt = torch.unique(keys, sorted=True, return_inverse=True, return_counts=True)
    s = torch.zeros(uk.shape[0], 3, dtype=torch.float64).index_add_(0, inv, P)
    old = state["keys"]
    n_old = old.shape[0]
    pos = torch.searchsorted(old, uk).clamp(max=max(n_old - 1, 0))
    found = old[pos] == uk if n_old else torch.zeros_like(uk, dtype=torch.bool)
    f = torch.nonzero(found).flatten()
    state["count"].index_add_(0, pos[f], cnt[f])
    state["sum"].index_add_(0, pos[f], s[f])
    n = torch.nonzero(~found).flatten()
    nk, m = uk[n], n.numel()
    slot_new = torch.searchsorted(old, nk) + torch.arange(m)
    slot_old = torch.arange(n_old) + torch.searchsorted(nk, old)
    for name, add in (("keys", nk), ("count", cnt[n]), ("sum", s[n])):
        o = state[name]
        out = torch.empty((n_old + m,) + tuple(o.shape[1:]), dtype=o.dtype)
        out[slot_old] = o
        out[slot_new] = add
        state[name] = out


OLD_COMMIT = "e84ed3e"  # env3d_torch/maps/point_map.py before the issue-#6 speed work


def old_point_map_class():
    """``PointMap`` as it was at ``OLD_COMMIT`` (read from git history), or ``None``."""
    import subprocess
    import types

    try:
        src = subprocess.run(["git", "show", f"{OLD_COMMIT}:env3d_torch/maps/point_map.py"], capture_output=True,
                             text=True, cwd=ROOT, check=True).stdout
    except Exception:
        return None
    mod = types.ModuleType("env3d_torch.maps._point_map_old")
    mod.__package__ = "env3d_torch.maps"
    exec(compile(src, "point_map_old.py", "exec"), mod.__dict__)
    return mod.PointMap


def frames_and_poses():
    from env3d_torch import data_root

    tum = pathlib.Path(data_root()) / "tum_fr1_rpy"
    if (tum / "depth.txt").is_file():
        from env3d_torch.data.tum import TumSequence

        seq = TumSequence(path=str(tum), intrinsics=(517.3, 516.5, 318.6, 255.3), max_frames=24)
        return "TUM fr1/rpy", seq.frames(0, 24), torch.as_tensor(np.stack(seq.gt_poses[:24]), dtype=torch.float64)
    from env3d_torch.data import synthetic as syn

    scene = syn.make_preset("kitchen", view="near", seed=0)
    fr, gt = syn.render_sequence(scene, kind="pan_tilt", n=24, generator=torch.Generator().manual_seed(0))
    return "synthetic kitchen", fr, gt["T_wc"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=7)
    A = ap.parse_args()
    torch.set_num_threads(1)
    name, fr, T = frames_and_poses()
    R = A.repeats
    k = 16  # the frame integrated; frames 0..15 pre-fill the map
    res: dict = {"data": name, "repeats": R, "torch_threads": 1, "load_avg_start": os.getloadavg()}
    rows = {}

    base1 = PointMap(stride=1)
    base2 = PointMap(stride=2)
    for j in range(0, k, 8):
        base1.integrate(fr[j : j + 8], T[j : j + 8])
        base2.integrate(fr[j : j + 8], T[j : j + 8])
    res["map_voxels_stride1"], res["map_voxels_stride2"] = base1.num_voxels, base2.num_voxels
    from env3d_torch.camera import unproject

    X = unproject(fr[k : k + 1])[0].reshape(3, -1)
    X = X[:, fr.valid[k].reshape(-1)]
    Pw = (T[k, :3, :3].float() @ X + T[k, :3, 3:].float()).T.contiguous()  # (N, 3) world points of frame k
    res["frame_points"] = int(Pw.shape[0])
    ref_state = {"keys": base1._keys, "count": base1._count, "sum": base1._sum}

    Old = old_point_map_class()
    if Old is not None:
        old1 = Old(stride=1)
        old2 = Old(stride=2)
        for j in range(k):
            old1.integrate(fr[j], T[j])
            old2.integrate(fr[j], T[j])
        rows[f"old PointMap ({OLD_COMMIT}), stride 1"] = timeit(lambda pm: pm.integrate(fr[k], T[k]), lambda: copy.deepcopy(old1), R)
        rows[f"old PointMap ({OLD_COMMIT}), stride 2"] = timeit(lambda pm: pm.integrate(fr[k], T[k]), lambda: copy.deepcopy(old2), R)
        rows[f"old PointMap ({OLD_COMMIT}) carve, stride-2 map"] = timeit(
            lambda pm: pm.carve(fr.depth[k], fr.K[k], T[k]), lambda: copy.deepcopy(old2), R)
    rows["reference (old algorithm), stride 1"] = timeit(
        lambda st: reference_integrate(st, Pw, 0.01), lambda: {kk: v.clone() for kk, v in ref_state.items()}, R)
    rows["PointMap, stride 1"] = timeit(lambda pm: pm.integrate(fr[k], T[k]), lambda: copy.deepcopy(base1), R)
    rows["PointMap, stride 2 (default)"] = timeit(lambda pm: pm.integrate(fr[k], T[k]), lambda: copy.deepcopy(base2), R)
    r8 = timeit(lambda pm: pm.integrate(fr[k : k + 8], T[k : k + 8]), lambda: copy.deepcopy(base2), R)
    rows["PointMap, stride 2, batch of 8 (per frame)"] = {kk: v / 8 for kk, v in r8.items()}

    def carve_setup(sub):
        def f():
            pm = copy.deepcopy(base2)
            pm.carve_subsample = sub
            return pm
        return f

    rows["carve, every voxel"] = timeit(lambda pm: pm.carve(fr.depth[k], fr.K[k], T[k]), carve_setup(1), R)
    rows["carve, carve_subsample=4 (default)"] = timeit(lambda pm: pm.carve(fr.depth[k], fr.K[k], T[k]), carve_setup(4), R)

    keys = pack_keys(torch.floor(Pw.double() / 0.01).to(torch.int64))
    rows[f"grouping: torch.unique(return_inverse), {keys.numel()} keys"] = timeit(
        lambda _: torch.unique(keys, sorted=True, return_inverse=True, return_counts=True), None, R)
    rows[f"grouping: np.unique, {keys.numel()} keys"] = timeit(
        lambda _: np.unique(keys.numpy(), return_inverse=True, return_counts=True), None, R)
    try:
        import open3d as o3d

        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(Pw.double().numpy()))
        rows["Open3D voxel_down_sample of the frame (1 cm)"] = timeit(lambda _: pc.voxel_down_sample(0.01), None, R)
        pcc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(X.T.double().numpy()))
        rows["Open3D KNN-30 normals of the frame (check yardstick)"] = timeit(
            lambda _: pcc.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(30)), None, max(3, R // 2))
    except ImportError:
        pass
    res["rows"] = rows
    res["load_avg_end"] = os.getloadavg()
    ref = rows.get(f"old PointMap ({OLD_COMMIT}), stride 1", rows["reference (old algorithm), stride 1"])["cpu_ms"]
    print(f"{name}: frame {res['frame_points']} points, map {res['map_voxels_stride1']} voxels (stride 1) / "
          f"{res['map_voxels_stride2']} (stride 2); median of {R}, 1 torch thread")
    print(f"| {'variant':<60} | wall ms | CPU ms | best ms | CPU speed-up vs reference |")
    print(f"|{'-' * 62}|---|---|---|---|")
    for kk, v in rows.items():
        print(f"| {kk:<60} | {v['wall_ms']:8.1f} | {v['cpu_ms']:8.1f} | {v['best_ms']:8.1f} | {ref / max(v['cpu_ms'], 1e-6):6.1f}x |")
    out = ROOT / "benchmarks" / "results" / "pipeline.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
