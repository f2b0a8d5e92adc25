"""Save the label images of ``segment()`` on a fixed set of frames, or compare them with a saved
set: the check that a change is label-identical (ABW 0-14, the segmentation_scene check frame, TUM
fr1_rpy 0/100/200/390, the PCL organised clouds, synthetic kitchen/cupboard near/far;
``compile=False``). The segment records are
saved and compared too: the largest difference of the centroids and parameters (plane normal, d;
cylinder axis, origin, radius, height; and how many records differ by more than 1e-5) and of the hull vertices (metres), how many hulls differ
in their vertex count, the relative differences of the hulls' enclosed areas (outer polygon less
holes; independent of the vertex order), and the cylinders (pixels, radius) found on one side only.

Run it in two checkouts (the first one imports ``env3d_torch`` from the current directory):

    .venv/bin/python scripts/compare_segment_labels.py --save /tmp/before.npz     # old checkout
    .venv/bin/python scripts/compare_segment_labels.py --against /tmp/before.npz  # new checkout

``--set KEY=VALUE`` (repeatable) passes a ``segment()`` keyword, e.g. ``--set mode=planes``.
"""
from __future__ import annotations

import argparse
import pathlib
import sys

import numpy as np

from _overrides import add_set_argument, parse_sets  # (scripts/, on the path as the running script's folder)
import torch

sys.path.insert(0, str(pathlib.Path.cwd()))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))


def frames():
    import env3d_torch
    from env3d_torch import Frames
    from env3d_torch.data.synthetic import make_preset, render, structured_light_noise
    from PIL import Image

    root = env3d_torch.data_root()
    out = {}
    if (root / "abw" / "abw.test.0.range").exists():
        from diag_segmentation_abw import abw_frame

        for i in range(15):
            out[f"abw{i}"] = abw_frame(root / "abw", i)[0]
    checks = pathlib.Path(__file__).resolve().parents[1] / ".." / "shared" / "checks"
    if (checks / "common.py").exists():
        sys.path.insert(0, str(checks))
        from common import cylinder_scene

        z, K, _, _ = cylinder_scene(np.random.default_rng(1), cyls=[(-0.25, 1.3, 0.05, 0.5), (0.35, 1.7, 0.035, 0.5)])
        out["scene_check"] = Frames.from_depth(z[None], K[None])
    deps = sorted((root / "tum_fr1_rpy" / "depth").glob("*.png"))
    Kt = np.array([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]], np.float32)
    for i in (0, 100, 200, 390):
        if i < len(deps):
            out[f"tum{i}"] = Frames.from_depth((np.array(Image.open(deps[i])).astype(np.float32) / 5000)[None], Kt[None])
    Kp = torch.tensor([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])  # the PCL organised clouds (as eval_segmentation's overlay)
    for pcd in sorted((root / "pcl_organized").glob("*.pcd")):
        out[f"pcl_{pcd.stem}"] = Frames.from_files([pcd], Kp)
    for name in ("kitchen", "cupboard"):
        for view in ("near", "far"):
            r = render(make_preset(name, view, seed=0), H=480, W=640)
            d = structured_light_noise(r.depth, torch.Generator().manual_seed(0), normals=r.normals, points=r.points)
            out[f"{name}_{view}"] = r.frames(depth=d)
    return out


def main():
    ap = argparse.ArgumentParser()
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--save")
    g.add_argument("--against")
    add_set_argument(ap)
    A = ap.parse_args()
    from env3d_torch import SurfaceClass, segment
    from env3d_torch.segmentation import DEFAULTS

    kw = {"compile": False} if "compile" in DEFAULTS else {}  # older checkouts have no compile option
    kw.update(parse_sets(A.set))
    labels, recs = {}, {}
    for k, f in frames().items():
        r = segment(f, **kw)[0]
        labels[k] = r.labels.numpy()
        for s in r.segments:
            vals = [s.centroid.detach().reshape(-1)] + [torch.as_tensor(s.params[q]).detach().reshape(-1) for q in sorted(s.params)]
            recs[f"rec/{k}/{s.id}"] = torch.cat([v.double() for v in vals]).numpy()
            if s.cls == SurfaceClass.CYLINDER:  # pixels and radius of every cylinder (listed when they differ)
                recs[f"cyl/{k}/{s.id}"] = np.array([s.n_pixels, float(s.params["radius"])])
            for j, h in enumerate([s.hull] + list(s.holes or [])):
                if h is not None:
                    recs[f"hull/{k}/{s.id}/{j}"] = h.detach().double().numpy()
    if A.save:
        np.savez_compressed(A.save, **labels, **recs)
        print(f"saved {len(labels)} label images and {sum(q.startswith('rec/') for q in recs)} segment records to {A.save}")
        return
    ref = np.load(A.against)
    diff = {k: int((ref[k] != v).sum()) for k, v in labels.items() if k in ref}
    bad = {k: n for k, n in diff.items() if n}
    print(f"{len(diff)} frames compared; pixels differing: {bad or 'none'}")
    have = [q for q in recs if q in ref.files]
    if not have:
        return
    d_each = [float(np.abs(ref[q] - recs[q]).max()) for q in have if q.startswith("rec/") and ref[q].shape == recs[q].shape]
    d_rec = max(d_each, default=0.0)
    d_hull = max((float(np.abs(ref[q] - recs[q]).max()) for q in have if q.startswith("hull/") and ref[q].shape == recs[q].shape), default=0.0)
    n_shape = sum(ref[q].shape != recs[q].shape for q in have)
    missing = len({q for q in ref.files if "/" in q} ^ set(recs))
    print(f"records: largest parameter difference {d_rec:.3g} ({sum(d > 1e-5 for d in d_each)} of {len(d_each)} above 1e-5), "
          f"hull vertex difference {d_hull:.3g} m; "
          f"{n_shape} with another vertex count, {missing} present on one side only")
    # the hulls' enclosed areas (outer polygon less its holes, m^2), which do not depend on the
    # vertex order: the relative difference per record present on both sides
    from env3d_torch.segmentation.contours import polygon_area

    def net_areas(src: dict) -> dict:
        out: dict = {}
        for q in src:
            if q.startswith("hull/"):
                _, k, sid, j = q.split("/")
                a = float(polygon_area(torch.from_numpy(np.asarray(src[q], np.float64))))
                out[(k, sid)] = out.get((k, sid), 0.0) + (a if j == "0" else -a)
        return out

    a_ref, a_now = net_areas({q: ref[q] for q in ref.files}), net_areas(recs)
    rel = np.array([abs(a_now[q] - a_ref[q]) / max(abs(a_ref[q]), 1e-12) for q in a_ref if q in a_now])
    if rel.size:
        print(f"hull areas (outer less holes) of {rel.size} segments: relative difference median {np.median(rel):.2e}, "
              f"95th percentile {np.percentile(rel, 95):.2e}, largest {rel.max():.2e}")
    def at_origin(src: dict) -> tuple[int, int]:  # hull vertices without depth (the camera centre), and their segments
        segs = {tuple(q.split("/")[1:3]) for q in src if q.startswith("hull/") and bool((np.asarray(src[q])[:, 2] <= 0).any())}
        return sum(int((np.asarray(src[q])[:, 2] <= 0).sum()) for q in src if q.startswith("hull/")), len(segs)

    (v0, s0), (v1, s1) = at_origin({q: ref[q] for q in ref.files}), at_origin(recs)
    print(f"hull vertices at the camera centre (no depth): before {v0} in {s0} segments, now {v1} in {s1}")
    cyl = lambda src: {tuple(np.round(src[q], 4)) + (q.split("/")[1],) for q in src if q.startswith("cyl/")}  # noqa: E731
    was, now = cyl({q: ref[q] for q in ref.files}), cyl(recs)
    if any(q.startswith("cyl/") for q in ref.files):  # (older saves have no cylinder list)
        for tag, part in (("only before", was - now), ("only now", now - was)):
            for n, r, k in sorted(part, key=lambda t: (t[2], -t[0])):
                print(f"cylinder {tag}: {k}, {int(n)} px, r = {r:.3f} m")


if __name__ == "__main__":
    main()
