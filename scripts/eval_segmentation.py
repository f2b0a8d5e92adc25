"""Evaluation of GRG segmentation (Tables 6.7, 6.9, 6.11, 6.12 of the source, and ABW).

* synthetic labelled presets (kitchen/table/office/cupboard x near/far, structured-light noise):
  Hoover correct / over / under at T=0.8 (6.7), class micro/macro R, P, F on correctly segmented
  regions (6.9), planes found %, normal error mean/median vs. the Open3D baselines (6.11), times (6.12);
  hull area error of Table 6.11 (:func:`hull_area_errors`) for GRG, ERS, the Open3D segment_plane
  loop and detect_planar_patches;
* ABW images 0-14 (SegComp): Hoover at T=0.8 and the sweep 0.51-0.95 beside published results.

Prints tables and writes benchmarks/results/eval_segmentation.json.

    .venv/bin/python scripts/eval_segmentation.py [--no-synthetic] [--no-abw] [--H 240 --W 320] [--seeds 0,1,2] [--set KEY=VALUE]
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import time

import numpy as np

from _overrides import add_set_argument, parse_sets  # (scripts/, on the path as the running script's folder)
import torch

#: keyword overrides of every segment() call (``--set key=value``)
OVERRIDES: dict = {}

PUBLISHED_ABW_T08 = {"UE": 0.881, "UFPR": 0.855, "UB": 0.842, "PEAC": 0.842, "USF": 0.835, "Holz&Behnke 2012": 0.801,
                     "Oehler 2011": 0.730, "WSU": 0.638}


def _match(gt: np.ndarray, seg: np.ndarray, T: float = 0.8):
    """Pairs (gt id, seg id) of correctly detected regions (mutual overlap >= T; a segment's size is
    counted on the GT-labelled pixels only, as in the Hoover comparison)."""
    out = []
    lab = gt >= 0
    for g in np.unique(gt[lab]):
        m = gt == g
        ids, cnt = np.unique(seg[m & (seg >= 0)], return_counts=True)
        if not len(ids):
            continue
        s = ids[cnt.argmax()]
        if cnt.max() >= T * m.sum() and cnt.max() >= T * ((seg == s) & lab).sum():
            out.append((int(g), int(s)))
    return out


#: the visible patch of a GT region must span this many image rows and columns (``--min-extent``; gt_regions)
MIN_EXTENT = [2]


def gt_regions(r, valid: np.ndarray, s_min: int = 150, connect: str = "visible") -> tuple[np.ndarray, dict]:
    """GT regions of a rendered synthetic frame by the range-segmentation protocol (Hoover et al.;
    SPEC 5: per-pixel classes incl. *edge*): :func:`env3d_torch.data.synthetic.gt_regions` (visible
    non-edge pixels of one instance; ``connect="visible"``: one region per connected visible patch,
    ``"core"``: per connected piece after removing the crease bands; regions of visible patches spanning fewer than
    ``MIN_EXTENT`` rows or columns are not counted). Returns the region image ``(H,W)`` (``-1`` none)
    and ``{region id: instance id}``."""
    from env3d_torch.data.synthetic import gt_regions as _gt

    reg, of = _gt(r, 0, torch.as_tensor(valid), s_min=s_min, connect=connect, min_extent=MIN_EXTENT[0])
    return reg.numpy(), of


def _planes_found(reg: np.ndarray, reg_of: dict, L: np.ndarray, res, gts: dict) -> tuple[int, int, list]:
    """GT plane regions found as planes (overlap >= 0.5 both ways, a plane segment): ``(found,
    GT plane regions, normal errors (rad) of the found ones)``."""
    pairs = dict(_match(reg, L, T=0.5))
    planes = [g for g in reg_of if int(gts[reg_of[g]].cls) == 0]
    errs = []
    for g in planes:
        if g in pairs and int(res.by_id(pairs[g]).cls) == 0:
            n1 = res.by_id(pairs[g]).params["normal"].double()
            errs.append(math.acos(min(1.0, abs(float(n1 @ gts[reg_of[g]].params["normal"].double())))))
    return len(errs), len(planes), errs


def synthetic(H, W, seeds=(0,)):
    import env3d_torch
    from env3d_torch.data.synthetic import make_preset, render, structured_light_noise, gt_segments, PRESETS
    from env3d_torch.eval import hoover_compare
    from env3d_torch.segmentation.baselines import o3d_plane_loop, ers_segment, o3d_planar_patches

    rows = []
    conf = np.zeros((3, 3), np.int64)  # true (plane, cylinder, other) x predicted
    cls_idx = {0: 0, 1: 1}
    for name in PRESETS:
        for view in ("near", "far"):
            for seed in seeds:
                r = render(make_preset(name, view, seed=seed), H=H, W=W)
                depth = structured_light_noise(r.depth, torch.Generator().manual_seed(seed), normals=r.normals, points=r.points)
                fr = r.frames(depth=depth)
                t0 = time.perf_counter()
                res = env3d_torch.segment(fr, **OVERRIDES)[0]
                t_grg = time.perf_counter() - t0
                t0 = time.perf_counter()
                env3d_torch.segment(fr, **{**OVERRIDES, "mode": "planes"})
                t_pl = time.perf_counter() - t0
                inst = r.instance[0].numpy()
                L = res.labels.numpy()
                # instance-level GT (every rendered pixel of an instance; the earlier definition)
                c_inst = hoover_compare(np.where(inst >= 0, inst + 10, 0), L, T=0.8)
                # the protocol's GT regions (gt_regions: connected visible patches of one instance,
                # scored without the crease bands, >= 150 px); "core": pieces after removing the bands
                reg, reg_of = gt_regions(r, fr.valid[0, 0].numpy())
                c = hoover_compare(np.where(reg >= 0, reg + 10, 0), L, T=0.8)
                gts = {g.id: g for g in gt_segments(r, 0)}
                reg_c, reg_c_of = gt_regions(r, fr.valid[0, 0].numpy(), connect="core")
                c_core = hoover_compare(np.where(reg_c >= 0, reg_c + 10, 0), L, T=0.8)
                cfound, cplanes, _ = _planes_found(reg_c, reg_c_of, L, res, gts)
                # classification on correctly segmented regions
                for g, s in _match(reg, L):
                    tc = cls_idx.get(int(gts[reg_of[g]].cls), 2)
                    pc = cls_idx.get(int(res.by_id(s).cls), 2)
                    conf[tc, pc] += 1
                # planes found / normal error on the GT plane regions
                rfound, rplanes, rerrs = _planes_found(reg, reg_of, L, res, gts)
                # planes: found and normal error
                planes = [g for g in gts.values() if int(g.cls) == 0 and g.n_pixels >= 150]
                found, errs = 0, []
                pairs = dict(_match(inst, L, T=0.5))
                for g in planes:
                    if g.id in pairs and int(res.by_id(pairs[g.id]).cls) == 0:
                        found += 1
                        n1 = res.by_id(pairs[g.id]).params["normal"].double()
                        n2 = g.params["normal"].double()
                        errs.append(math.acos(min(1.0, abs(float(n1 @ n2)))))
                P = (env3d_torch.unproject(fr) * fr.valid)[0].permute(1, 2, 0).numpy()
                V = fr.valid[0, 0].numpy()
                base = {}
                gt_area = _gt_areas(r, planes)
                area = {"grg": hull_area_errors(gt_area, {g: _grg_area(res.by_id(s)) for g, s in pairs.items()
                                                          if g in gt_area and int(res.by_id(s).cls) == 0})}
                for bname, f in (("open3d_plane_loop", o3d_plane_loop), ("ers", ers_segment),
                                 ("open3d_planar_patches", o3d_planar_patches)):
                    t0 = time.perf_counter()
                    Lb, pl_b = f(P, V, return_planes=True)
                    tb = time.perf_counter() - t0
                    pb = dict(_match(inst, Lb, T=0.5))
                    base[bname] = {"planes_found": sum(g.id in pb for g in planes) / max(len(planes), 1), "time_s": tb}
                    area[bname] = hull_area_errors(gt_area, {g: pl_b[s]["area"] for g, s in pb.items() if g in gt_area and s < len(pl_b)})
                rows.append({"scene": f"{name} {view}" + (f" s{seed}" if len(seeds) > 1 else ""), "seed": seed, "gt_regions": c["gt_regions"], "correct": c["correct"], "over": c["over"],
                             "under": c["under"], "missed": c["missed"], "noise": c["noise"], "R": c["correct"] / max(c["gt_regions"], 1),
                             "planes_found": rfound / max(rplanes, 1), "planes_found_n": rfound, "gt_planes": rplanes,
                             "normal_err_mean": float(np.mean(rerrs)) if rerrs else None,
                             "normal_err_median": float(np.median(rerrs)) if rerrs else None,
                             "core_gt": {"gt_regions": c_core["gt_regions"], "correct": c_core["correct"],
                                         "R": c_core["correct"] / max(c_core["gt_regions"], 1), "gt_planes": cplanes,
                                         "planes_found_n": cfound, "planes_found": cfound / max(cplanes, 1)},
                             "instance_gt": {"gt_regions": c_inst["gt_regions"], "correct": c_inst["correct"],
                                             "R": c_inst["correct"] / max(c_inst["gt_regions"], 1),
                                             "planes_found": found / max(len(planes), 1),
                                             "normal_err_mean": float(np.mean(errs)) if errs else None},
                             "cyl_radius_err_mm": _cyl_err(res, gts, inst, L),
                             "t_grg_s": t_grg, "t_planes_s": t_pl, "baselines": base, "hull_area": area})
    R = np.diag(conf) / np.maximum(conf.sum(1), 1)
    Pm = np.diag(conf) / np.maximum(conf.sum(0), 1)
    present = conf.sum(1) > 0
    Rmac, Pmac = float(R[present].mean()), float(Pm[present].mean())
    cls = {"confusion (true P,C,O x pred)": conf.tolist(), "R_mic": float(np.trace(conf) / max(conf.sum(), 1)),
           "R_mac": Rmac, "P_mac": Pmac, "F_mac": 2 * Pmac * Rmac / max(Pmac + Rmac, 1e-12)}
    return rows, cls


def _gt_areas(r, planes) -> dict:
    """Exact visible area (m^2) of every GT plane region: the sum of its pixel footprints
    ``z^2 / (fx fy) / |n . r|`` (ray ``r`` with z-component 1) from the clean rendered depth and the
    exact normals (:func:`env3d_torch.segmentation.contours.footprint_area`)."""
    from env3d_torch.segmentation.contours import footprint_area

    z, K, n, inst = r.depth[0, 0].double(), r.K[0].double(), r.normals[0].double(), r.instance[0]
    return {g.id: float(footprint_area(z, K, n, inst == g.id)) for g in planes}


def _grg_area(sg) -> float:
    from env3d_torch.segmentation.contours import hull_area

    return float(hull_area(sg.hull, sg.holes))


def hull_area_errors(gt_area: dict, found: dict) -> dict:
    """Table 6.11's hull area error over the correctly found planes (``found``: GT id -> the method's
    hull area, m^2): relative error ``|A - A_gt| / A_gt`` (mean, median), absolute ``|A - A_gt|``
    (mean, m^2, as the source reports it), signed relative mean (bias) and the number of planes."""
    rel = [abs(a - gt_area[g]) / gt_area[g] for g, a in found.items() if gt_area[g] > 0]
    sgn = [(a - gt_area[g]) / gt_area[g] for g, a in found.items() if gt_area[g] > 0]
    ab = [abs(a - gt_area[g]) for g, a in found.items()]
    return {"n": len(rel), "rel_mean": float(np.mean(rel)) if rel else None, "rel_median": float(np.median(rel)) if rel else None,
            "rel_bias": float(np.mean(sgn)) if sgn else None, "abs_mean_m2": float(np.mean(ab)) if ab else None}


def _cyl_err(res, gts, inst, L):
    out = []
    for g, s in _match(inst, L, T=0.5):
        if int(gts[g].cls) == 1 and int(res.by_id(s).cls) == 1:
            out.append(abs(float(res.by_id(s).params["radius"]) - float(gts[g].params["radius"])) * 1e3)
    return out


def abw_frame(root, i: int):
    """ABW test image ``i``: ``(Frames, GT labels (H,W) int64)`` by the library's reader
    (:func:`env3d_torch.data.readers.read_abw`: the image's calibration, metres, its pinhole ``K``)."""
    from env3d_torch.data.readers import read_abw

    fr, G = read_abw(pathlib.Path(root) / f"abw.test.{i}.range")
    return fr, G[0].numpy()


def abw(root):
    import env3d_torch
    from env3d_torch.eval import hoover_compare

    Ts = [0.51, 0.6, 0.7, 0.8, 0.9, 0.95]
    tot = {T: dict(gt_regions=0, correct=0, over=0, under=0, missed=0, noise=0) for T in Ts}
    times = []
    for i in range(15):
        fr, G = abw_frame(root, i)
        t0 = time.perf_counter()
        L = env3d_torch.segment(fr, **OVERRIDES)[0].labels.numpy()
        times.append(time.perf_counter() - t0)
        for T in Ts:
            c = hoover_compare(G, L, T=T)
            for k in tot[T]:
                tot[T][k] += c[k]
    return {str(T): dict(v, rate=v["correct"] / v["gt_regions"]) for T, v in tot.items()}, float(np.median(times))


def overlays(out_dir: pathlib.Path) -> list:
    """Qualitative PNGs: a TUM fr1/rpy frame and a PCL organized cloud, segments coloured by class
    (planes blue-ish, cylinders green, other red; -1 black) over the depth image."""
    import cv2
    import env3d_torch

    root = env3d_torch.data_root()
    K = torch.tensor([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    jobs = []
    tum = sorted((root / "tum_fr1_rpy" / "depth").glob("*.png"))
    if tum:
        jobs.append(("seg_tum_fr1_rpy.png", env3d_torch.Frames.from_files([tum[min(200, len(tum) - 1)]],
                     torch.tensor([[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]]), depth_scale=5000)))
    pcd = root / "pcl_organized" / "table_scene_mug_stereo_textured.pcd"
    if pcd.exists():
        jobs.append(("seg_pcl_table_mug.png", env3d_torch.Frames.from_files([pcd], K)))
    written = []
    rng = np.random.default_rng(0)
    for name, fr in jobs:
        res = env3d_torch.segment(fr, **OVERRIDES)[0]
        L = res.labels.numpy()
        d = fr.depth[0, 0].numpy()
        g = np.clip(d / max(float(d.max()), 1e-6) * 255, 0, 255).astype(np.uint8)
        img = np.stack([g, g, g], -1).astype(np.float32)
        col = np.zeros((max(int(L.max()) + 1, 1), 3), np.float32)
        for s_ in res.segments:
            base = {"plane": (60, 120, 255), "cylinder": (40, 220, 40)}.get(str(s_.cls), (230, 40, 40))
            col[s_.id] = np.clip(np.array(base) + rng.integers(-50, 50, 3), 0, 255)
        m = L >= 0
        img[m] = 0.35 * img[m] + 0.65 * col[L[m]]
        out_dir.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(out_dir / name), img[..., ::-1].astype(np.uint8))
        written.append({"file": str(out_dir / name), "segments": len(res.segments),
                        "classes": {c: sum(str(s_.cls) == c for s_ in res.segments) for c in ("plane", "cylinder", "other")}})
    return written


def cylinder_robustness(seeds=range(10), noise=1.5):
    """The refinement check's scenes (``/work/shared/checks``: one upright cylinder, x ~ U(-0.4, 0.4),
    z ~ U(1.2, 1.8), r ~ U(3, 8) cm, floor and wall, Kinect noise x1.5): is the cylinder ONE segment
    classed cylinder? Uses the checks' scene generator when it is there (not copied here)."""
    import sys
    import env3d_torch

    here = pathlib.Path(__file__).resolve().parents[1] / ".." / "shared" / "checks"
    if not (here / "common.py").exists():
        return None
    sys.path.insert(0, str(here))
    from common import cylinder_scene  # noqa: E402

    rows = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        cyl = (rng.uniform(-0.4, 0.4), rng.uniform(1.2, 1.8), rng.uniform(0.03, 0.08), 0.45)
        z, K, lab, _ = cylinder_scene(rng, cyls=[cyl], box=False, noise=noise)
        res = env3d_torch.segment(env3d_torch.Frames.from_depth(torch.as_tensor(z)[None], torch.as_tensor(K)[None]), **OVERRIDES)[0]
        L = res.labels.numpy()
        gt = lab == 2
        ids, cnt = np.unique(L[gt & (L >= 0)], return_counts=True)
        row = {"seed": seed, "x": cyl[0], "z": cyl[1], "r": cyl[2], "cls": None, "cover": 0.0, "r_err_mm": None}
        if len(ids):
            sg = res.by_id(int(ids[cnt.argmax()]))
            row["cls"] = str(sg.cls)
            row["cover"] = float(cnt.max() / gt.sum())
            if "cyl" in row["cls"]:
                row["r_err_mm"] = abs(float(sg.params["radius"]) - cyl[2]) * 1e3
        rows.append(row)
    return rows


def _area_summary(rows, meths) -> dict:
    """Plane-count weighted means over the scenes of the per-scene hull area errors."""
    out = {}
    for m_ in meths:
        cs = [r["hull_area"][m_] for r in rows if r["hull_area"][m_]["n"]]
        n = sum(c["n"] for c in cs)
        w = lambda k: float(sum(c[k] * c["n"] for c in cs) / n) if n else None  # noqa: E731
        out[m_] = {"n": n, "rel_mean": w("rel_mean"), "rel_bias": w("rel_bias"), "abs_mean_m2": w("abs_mean_m2"),
                   "rel_median_of_scenes": float(np.median([c["rel_median"] for c in cs])) if cs else None}
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--H", type=int, default=480)
    ap.add_argument("--W", type=int, default=640)
    ap.add_argument("--no-synthetic", action="store_true")
    ap.add_argument("--seeds", default="0", help="comma-separated scene seeds of the synthetic presets (default 0; e.g. 0,1,2)")
    ap.add_argument("--min-extent", type=int, default=2,
                    help="GT regions lie in visible patches spanning this many rows and columns (1: also the one-row patches, which fix no plane)")
    ap.add_argument("--no-abw", action="store_true")
    ap.add_argument("--overlays-only", action="store_true")
    ap.add_argument("--no-cylinders", action="store_true")
    ap.add_argument("--no-overlays", action="store_true")
    ap.add_argument("--out", default=str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "eval_segmentation.json"))
    add_set_argument(ap, "override a segment() keyword, e.g. --set reclaim_refits=0 (repeatable)")
    A = ap.parse_args()
    OVERRIDES.update(parse_sets(A.set))
    import env3d_torch

    MIN_EXTENT[0] = A.min_extent
    out = {"gt_min_extent": A.min_extent}
    img_dir = pathlib.Path(__file__).resolve().parents[1] / "docs" / "img"
    if A.overlays_only:
        print(json.dumps(overlays(img_dir), indent=1))
        return
    if not A.no_synthetic:
        rows, cls = synthetic(A.H, A.W, seeds=tuple(int(x) for x in A.seeds.split(",")))
        out["synthetic"] = rows
        out["classification"] = cls
        print("GT regions: connected visible patches of one instance, scored without the crease bands, >= 150 px, "
              f"in visible patches of >= {A.min_extent} rows and columns (gt_regions);")
        print("  core: pieces after removing the bands (GT_c / R_core / pl_core); R_inst / pl_inst: whole instances")
        print(f"{'scene':16s} {'GT':>4s} {'ok':>4s} {'over':>5s} {'under':>5s} {'miss':>5s} {'noise':>5s} {'R':>6s} {'planes':>7s} {'dn_mean':>8s} {'dn_med':>7s} "
              f"{'GT_c':>4s} {'R_core':>7s} {'pl_core':>7s} {'R_inst':>7s} {'pl_inst':>7s} {'o3d':>6s} {'ERS':>6s} {'t_grg':>6s} {'t_pl':>6s}")
        for r in rows:
            f = lambda x: "   -   " if x is None else f"{x:7.3f}"  # noqa: E731
            print(f"{r['scene']:16s} {r['gt_regions']:4d} {r['correct']:4d} {r['over']:5d} {r['under']:5d} {r['missed']:5d} {r['noise']:5d} {r['R']:6.1%} "
                  f"{r['planes_found']:7.1%} {f(r['normal_err_mean'])} {f(r['normal_err_median'])} "
                  f"{r['core_gt']['gt_regions']:4d} {r['core_gt']['R']:7.1%} {r['core_gt']['planes_found']:7.1%} "
                  f"{r['instance_gt']['R']:7.1%} {r['instance_gt']['planes_found']:7.1%} "
                  f"{r['baselines']['open3d_plane_loop']['planes_found']:6.1%} {r['baselines']['ers']['planes_found']:6.1%} "
                  f"{r['t_grg_s']:6.2f} {r['t_planes_s']:6.2f}")
        tot_g = sum(r["gt_regions"] for r in rows)
        tot_c = sum(r["correct"] for r in rows)
        tot_p = sum(r["gt_planes"] for r in rows)
        tot_f = sum(r["planes_found_n"] for r in rows)
        dn = [r["normal_err_mean"] for r in rows if r["normal_err_mean"] is not None]
        cg = sum(r["core_gt"]["gt_regions"] for r in rows)
        cc_ = sum(r["core_gt"]["correct"] for r in rows)
        cp = sum(r["core_gt"]["gt_planes"] for r in rows)
        cf = sum(r["core_gt"]["planes_found_n"] for r in rows)
        out["synthetic_total"] = {"gt_regions": tot_g, "correct": tot_c, "R": tot_c / max(tot_g, 1), "gt_planes": tot_p,
                                  "planes_found_n": tot_f, "planes_found": tot_f / max(tot_p, 1),
                                  "normal_err_mean_of_scenes": float(np.mean(dn)) if dn else None,
                                  "core_gt": {"gt_regions": cg, "correct": cc_, "R": cc_ / max(cg, 1), "gt_planes": cp,
                                              "planes_found_n": cf, "planes_found": cf / max(cp, 1)}}
        print("all scenes:", json.dumps(out["synthetic_total"]))
        print("classification:", json.dumps(cls))
        print("hull area error (Table 6.11; correctly found planes, relative mean / median, abs mean m^2):")
        meths = ("grg", "ers", "open3d_plane_loop", "open3d_planar_patches")
        print(f"{'scene':16s} " + " ".join(f"{m_[:22]:>26s}" for m_ in meths))
        for r in rows:
            def cell(a):
                if not a or a["n"] == 0:
                    return f"{'-':>26s}"
                return f"{a['rel_mean']:7.1%} {a['rel_median']:6.1%} {a['abs_mean_m2']:6.3f} n{a['n']:<2d}"
            print(f"{r['scene']:16s} " + " ".join(f"{cell(r['hull_area'][m_]):>26s}" for m_ in meths))
        out["hull_area_summary"] = _area_summary(rows, meths)
        print("all scenes:", json.dumps(out["hull_area_summary"]))
    if not A.no_abw:
        root = env3d_torch.data_root() / "abw"
        if (root / "abw.test.0.range").exists():
            sweep, t = abw(root)
            out["abw"] = {"sweep": sweep, "median_time_s": t, "published_T0.8": PUBLISHED_ABW_T08}
            print(f"ABW 0-14: {'T':>5s} {'correct':>8s} {'rate':>6s} {'over':>5s} {'under':>6s} {'missed':>7s} {'noise':>6s}")
            for T, v in sweep.items():
                print(f"          {T:>5s} {v['correct']:4d}/{v['gt_regions']:3d} {v['rate']:6.1%} {v['over']:5d} {v['under']:6d} {v['missed']:7d} {v['noise']:6d}")
            print("published at T=0.8:", PUBLISHED_ABW_T08)
        else:
            print("ABW data missing, skipped")
    if not A.no_cylinders:
        cr = cylinder_robustness()
        if cr is not None:
            out["cylinder_scenes"] = cr
            ok = sum(r["cls"] == "cylinder" for r in cr)
            print(f"cylinder scenes (refine check, noise x1.5): {ok}/{len(cr)} one cylinder segment")
            for r in cr:
                e_ = "-" if r["r_err_mm"] is None else f"{r['r_err_mm']:.1f}"
                print(f"  seed {r['seed']}: r {r['r']*100:.1f} cm at z {r['z']:.2f} m -> {r['cls']}, cover {r['cover']:.0%}, radius err {e_} mm")
    if not A.no_overlays:
        out["overlays"] = overlays(img_dir)
    pathlib.Path(A.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(A.out).write_text(json.dumps(out, indent=1, default=float))


if __name__ == "__main__":
    main()
