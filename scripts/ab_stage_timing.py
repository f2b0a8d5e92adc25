"""In-process A/B timing of single segmentation stages: this checkout's code against another
checkout's (a ``git worktree`` of an older commit), on the inputs the stage receives in
``segment()`` on TUM fr1_rpy frames 0/15/30/45/200, the two versions interleaved call by call
(the machine's drift, which swamps whole-frame comparisons on the shared CPU, hits both alike).

Stages: ``describe`` (``describe.describe_frame`` with that checkout's ``contours.py``),
``connectivity`` (``connectivity.split_disconnected``), ``curved`` (``classify.leftovers``, the
curved-surface stage with its re-split), ``cyl_strips`` (``classify.merge_cylinder_strips`` and
``classify.curved_plane_segments``, timed together), ``layers`` (``layers.split_layers``, the layer
split with that checkout's ``layers.py`` and its kernels). The other checkout's modules are loaded into
this package under new names, so both versions share everything else (the compiled kernels of
``fits_jit.py`` / ``rings.py`` included: a change there is timed on both sides). The stages that
change their arguments (the model table, the labels) get a fresh copy of the captured inputs for
every call, made outside the timed region. Keywords that the base's function does not accept are
left out of its calls (``split_disconnected``'s ``bridge``: the base is then the split without
it). Prints the median and the minimum per frame of both and writes JSON.

    ENV3D_DATA=../shared/data .venv/bin/python scripts/ab_stage_timing.py --base /tmp/wt [--reps 12] [--stages curved,describe] [--out PATH]
"""
from __future__ import annotations

import argparse
import copy
import importlib.util
import json
import pathlib
import shutil
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


_TMP = tempfile.mkdtemp(prefix="ab_stage_")


def _load(base: pathlib.Path, mod: str, alias: str):
    """``env3d_torch/segmentation/<mod>.py`` of the checkout ``base`` as ``env3d_torch.segmentation.<alias>``,
    from a copy in a temporary folder (numba caches the kernels next to the file under the module's
    new name: in the checkout itself that cache would break its normal imports)."""
    name = f"env3d_torch.segmentation.{alias}"
    src = pathlib.Path(_TMP) / f"{alias}.py"
    shutil.copyfile(base / "env3d_torch" / "segmentation" / f"{mod}.py", src)
    spec = importlib.util.spec_from_file_location(name, src)
    m = importlib.util.module_from_spec(spec)
    sys.modules[name] = m
    spec.loader.exec_module(m)
    return m


def _known(f, k: dict) -> dict:
    """The keyword arguments of ``k`` that ``f`` accepts: the base's version of a stage gets the
    captured call without keywords added since (e.g. ``split_disconnected``'s ``bridge``)."""
    import inspect

    ps = inspect.signature(f).parameters
    if any(p.kind == p.VAR_KEYWORD for p in ps.values()):
        return k
    return {n: v for n, v in k.items() if n in ps}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--base", required=True, help="root of the other checkout")
    ap.add_argument("--reps", type=int, default=12)
    ap.add_argument("--out", default=None)
    ap.add_argument("--stages", default="describe,connectivity,curved,cyl_strips")
    A = ap.parse_args()
    import env3d_torch
    from env3d_torch.segmentation import classify as cl_new, connectivity as cn_new, describe as de_new, layers as ly_new
    from profile_segmentation_tum import tum_frames

    base = pathlib.Path(A.base).resolve()
    ct_old = _load(base, "contours", "contours_ab_base")
    de_old = _load(base, "describe", "describe_ab_base")
    for name in ("mask_polygons", "label_polygons"):  # the base's describe with the base's contours
        if hasattr(ct_old, name):
            setattr(de_old, name, getattr(ct_old, name))
    cn_old = _load(base, "connectivity", "connectivity_ab_base")
    cl_old = _load(base, "classify", "classify_ab_base")
    ly_old = _load(base, "layers", "layers_ab_base")
    frames = tum_frames()
    if not frames:
        print(f"no TUM frames under {env3d_torch.data_root() / 'tum_fr1_rpy'}")
        return
    # stage -> (module of this checkout, its function names, the base's module, inputs changed by the call)
    spec = {"describe": (de_new, ["describe_frame"], de_old, False), "connectivity": (cn_new, ["split_disconnected"], cn_old, False),
            "curved": (cl_new, ["leftovers"], cl_old, True),
            "cyl_strips": (cl_new, ["merge_cylinder_strips", "curved_plane_segments"], cl_old, True),
            "layers": (ly_new, ["split_layers"], ly_old, True)}
    stages = [x for x in A.stages.split(",") if x]
    caps = {st: [] for st in stages}
    saved = []
    for st in stages:
        mod, names, _, mut = spec[st]
        for nm in names:
            f0 = getattr(mod, nm)

            def cap(*a, _f=f0, _st=st, _nm=nm, _mut=mut, **k):
                if _f.__name__ == "leftovers" and k.get("depth", 0) > 0:  # the recursion is part of the top call
                    return _f(*a, **k)
                caps[_st].append((_nm, copy.deepcopy((a, k)) if _mut else (a, k)))
                return _f(*a, **k)

            saved.append((mod, nm, f0))
            setattr(mod, nm, cap)
    try:
        for f in frames:
            env3d_torch.segment(f)
    finally:
        for mod, nm, f0 in saved:
            setattr(mod, nm, f0)
    out = {}
    print(f"{'stage':14s} {'base med':>9s} {'now med':>9s} {'base min':>9s} {'now min':>9s}  ms per frame (TUM 0/15/30/45/200)")
    for stage in stages:
        mod, _, mod_old, mut = spec[stage]
        calls = caps[stage]
        fns = {"base": lambda nm, a, k: getattr(mod_old, nm)(*a, **_known(getattr(mod_old, nm), k)),
               "now": lambda nm, a, k: getattr(mod, nm)(*a, **k)}
        fresh = (lambda ak: copy.deepcopy(ak)) if mut else (lambda ak: ak)
        for tag in fns:  # compile / warm up
            for nm, ak in calls:
                a, k = fresh(ak)
                fns[tag](nm, a, k)
        t = {"base": np.zeros((A.reps, len(calls))), "now": np.zeros((A.reps, len(calls)))}
        for r in range(A.reps):
            for j, (nm, ak) in enumerate(calls):
                for tag in (("base", "now") if (r + j) % 2 == 0 else ("now", "base")):
                    a, k = fresh(ak)
                    t0 = time.perf_counter()
                    fns[tag](nm, a, k)
                    t[tag][r, j] = (time.perf_counter() - t0) * 1e3
        # per frame: the calls of one frame are summed (cyl_strips: two functions per frame)
        nf = len(frames)
        row = {tag: {"median_ms_per_frame": float(np.median(v, 0).sum() / nf), "min_ms_per_frame": float(v.min(0).sum() / nf)} for tag, v in t.items()}
        out[stage] = row
        print(f"{stage:14s} {row['base']['median_ms_per_frame']:9.2f} {row['now']['median_ms_per_frame']:9.2f} "
              f"{row['base']['min_ms_per_frame']:9.2f} {row['now']['min_ms_per_frame']:9.2f}")
    if A.out:
        import subprocess

        rev = lambda d: subprocess.run(["git", "-C", str(d), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()  # noqa: E731
        pathlib.Path(A.out).write_text(json.dumps({"base": rev(base) or str(base), "now": rev(ROOT), "reps": A.reps, "stages": out}, indent=1))
        print("wrote", A.out)


if __name__ == "__main__":
    main()
