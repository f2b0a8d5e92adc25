"""Evaluation of the hybrid map (dissertation 6.7.3 and 7.2 analogues).

1. Plane map accuracy over a sequence vs single segments (Figs. 6.36/6.37): a wall seen by a
   moving camera; per frame the visible part is sampled through the camera rays, Gaussian depth
   noise (sigma = 0 or 0.015 m, as in the source) is added along the rays, the segment's plane is
   the PCA fit of those points (``env3d_torch.primitives.fit_plane``) and its hull the visible
   polygon lifted onto the fitted plane.
2. Cylinder map accuracy (Figs. 6.40–6.42): a cylinder (r = 0.15 m) seen from a camera orbiting
   it with up/down motion; points sampled and noised the same way, normals = exact normals with
   angular noise (0.1 rad in the noisy case), cylinder = ``fit_cylinder(points, normals=...)``;
   hull = visible patch boundary on the surface.
3. Insertion time vs map size (Fig. 6.43), from ``benchmarks/bench_maps.py``.
4. Data reduction and bandwidth (Table 7.1, Section 7.2): the synthetic kitchen sweep
   (``make_preset("kitchen", "near")``, ``render_sequence`` pan/tilt at 2 Hz, structured-light
   noise); segments are built from the exact instance masks with parameters fitted to the noisy
   points; raw clouds vs point map vs geometric map bytes and the differential update sizes.
   Optionally the real TUM fr1/rpy sequence when the data is present: point map with
   ground-truth poses, and the geometric map through the project's segmentation
   (``env3d_torch.segment``) when that stage is available.

    .venv/bin/python scripts/eval_maps.py [--frames 60] [--kitchen-frames 24] [--kitchen-size 240 320] [--tum-frames 30]

Prints tables and writes ``benchmarks/results/eval_maps.json``.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import math
import pathlib
import sys
import time

import numpy as np
import pyclipper
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from env3d_torch import Segment, SurfaceClass  # noqa: E402
from env3d_torch.maps import GeometricMap, PointMap, encode_changes, encode_point_delta, plane_basis  # noqa: E402
from env3d_torch.primitives.cylinder import fit_cylinder  # noqa: E402
from env3d_torch.primitives.plane import fit_plane  # noqa: E402

F64 = torch.float64
FX = 525.0
W_IMG, H_IMG = 640, 480


def look_at(eye, target, up=(0.0, -1.0, 0.0)) -> torch.Tensor:
    eye, target, up = (torch.tensor(v, dtype=F64) for v in (eye, target, up))
    z = target - eye
    z = z / z.norm()
    x = torch.linalg.cross(z, -up)  # camera x right, y down
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    T = torch.eye(4, dtype=F64)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def pixel_rays(n: int, g: torch.Generator) -> torch.Tensor:
    u = torch.rand(n, generator=g, dtype=F64) * (W_IMG - 1)
    v = torch.rand(n, generator=g, dtype=F64) * (H_IMG - 1)
    return torch.stack([(u - (W_IMG - 1) / 2) / FX, (v - (H_IMG - 1) / 2) / FX, torch.ones_like(u)], 1)


def stats(x) -> dict:
    a = np.asarray(x, dtype=np.float64)
    return {"mean": float(a.mean()), "std": float(a.std()), "max": float(a.max())} if a.size else {}


# ============================================================================ 1. plane
def _perturb(T: torch.Tensor, rot_sigma: float, trans_sigma: float, g: torch.Generator) -> torch.Tensor:
    """The pose the robot believes: ``T`` with a random small rotation and translation error."""
    if rot_sigma <= 0 and trans_sigma <= 0:
        return T
    w = rot_sigma * torch.randn(3, generator=g, dtype=F64)
    th = float(w.norm())
    Kx = torch.tensor([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]], dtype=F64)
    Rn = torch.eye(3, dtype=F64) + (math.sin(th) / th if th > 0 else 1.0) * Kx + ((1 - math.cos(th)) / th**2 if th > 0 else 0.5) * Kx @ Kx
    Tn = T.clone()
    Tn[:3, :3] = Rn @ T[:3, :3]
    Tn[:3, 3] = T[:3, 3] + trans_sigma * torch.randn(3, generator=g, dtype=F64)
    return Tn


def plane_sequence(sigma: float, n_frames: int = 60, n_points: int = 3000, seed: int = 0,
                   pose_rot: float = 0.0, pose_trans: float = 0.0) -> dict:
    g = torch.Generator().manual_seed(seed)
    n_w = torch.tensor([0.0, 0.0, -1.0], dtype=F64)
    d_w = 2.5  # wall z = 2.5
    half = (2.0, 1.2)
    gm = GeometricMap()
    single_n, single_d, map_n, map_d, t_ins = [], [], [], [], []
    for k in range(n_frames):
        s = k / max(n_frames - 1, 1)
        eye = (-1.0 + 2.0 * s, -0.2 * math.sin(4 * math.pi * s), 0.0)
        target = (eye[0] + 0.6 * math.sin(2 * math.pi * s), 0.3 * math.sin(3 * math.pi * s), 2.5)
        T = look_at(eye, target)
        R, t = T[:3, :3], T[:3, 3]
        rays = pixel_rays(n_points, g)
        rw = rays @ R.T
        lam = (d_w - float(-n_w @ t)) / (-(rw @ n_w))  # -z + 2.5 = 0 along the ray
        P = t + lam[:, None] * rw
        inside = (P[:, 0].abs() <= half[0]) & (P[:, 1].abs() <= half[1]) & (lam > 0)
        if inside.sum() < 100:
            continue
        z = lam[inside] + sigma * torch.randn(int(inside.sum()), generator=g, dtype=F64)
        pc = rays[inside] * z[:, None]
        n_c, d_c, _ = fit_plane(pc)
        # visible polygon: image corners on the wall, clipped to the wall rectangle
        corners = torch.tensor([[-(W_IMG - 1) / 2, -(H_IMG - 1) / 2], [(W_IMG - 1) / 2, -(H_IMG - 1) / 2],
                                [(W_IMG - 1) / 2, (H_IMG - 1) / 2], [-(W_IMG - 1) / 2, (H_IMG - 1) / 2]], dtype=F64) / FX
        cr = torch.cat([corners, torch.ones(4, 1, dtype=F64)], 1) @ R.T
        cw = t + ((d_w - float(-n_w @ t)) / (-(cr @ n_w)))[:, None] * cr
        S = 1e5
        c = pyclipper.Pyclipper()
        c.AddPath((cw[:, :2].numpy() * S).round().astype(np.int64).tolist(), pyclipper.PT_SUBJECT, True)
        c.AddPath((np.array([[-half[0], -half[1]], [half[0], -half[1]], [half[0], half[1]], [-half[0], half[1]]]) * S).round().astype(np.int64).tolist(), pyclipper.PT_CLIP, True)
        vis = c.Execute(pyclipper.CT_INTERSECTION)
        if not vis:
            continue
        poly = np.asarray(vis[0], np.float64) / S
        hw = torch.from_numpy(np.concatenate([poly, np.full((poly.shape[0], 1), d_w)], 1))
        hc = (hw - t) @ R  # camera frame
        hc = hc - ((hc @ n_c) + d_c)[:, None] * n_c  # onto the fitted plane
        seg = Segment(id=0, cls=SurfaceClass.PLANE, n_pixels=int(inside.sum()), centroid=pc.mean(0),
                      params={"normal": n_c, "d": d_c}, hull=hc)
        Tb = _perturb(T, pose_rot, pose_trans, g)  # the pose the map is given
        t0 = time.perf_counter()
        eid = gm.insert([seg], Tb, float(k))[0]
        t_ins.append(time.perf_counter() - t0)
        nw = Tb[:3, :3] @ n_c
        dw = float(d_c) - float(nw @ Tb[:3, 3])
        single_n.append(math.acos(min(1.0, float(nw @ n_w))))
        single_d.append(abs(dw - d_w))
        e = gm.get(eid)
        map_n.append(math.acos(min(1.0, float(e.params["normal"] @ n_w))))
        map_d.append(abs(float(e.params["d"]) - d_w))
    return {"sigma": sigma, "pose_rot_rad": pose_rot, "pose_trans_m": pose_trans, "frames": len(single_n), "entries": len(gm),
            "single_normal_rad": stats(single_n), "single_d_m": stats(single_d),
            "map_normal_rad": stats(map_n), "map_d_m": stats(map_d),
            "final_map_normal_rad": map_n[-1] if map_n else None, "final_map_d_m": map_d[-1] if map_d else None,
            "insert_ms": stats(np.array(t_ins) * 1e3)}


# ============================================================================ 2. cylinder
def _ray_cylinder(o, d, c, a, r):
    """Nearest hit parameters of rays ``o + s d`` with the infinite cylinder (axis ``a`` through ``c``)."""
    oc = o - c
    dp = d - (d @ a)[:, None] * a
    op = oc - (oc @ a)[:, None] * a
    A = (dp * dp).sum(1)
    B = 2 * (dp * op).sum(1)
    C = (op * op).sum(1) - r * r
    disc = B * B - 4 * A * C
    ok = disc > 0
    s = (-B - disc.clamp_min(0).sqrt()) / (2 * A)
    return s, ok & (s > 0)


def _refine_cyl(pc: torch.Tensor, fit: dict) -> dict:
    """Geometric (orthogonal-distance) refinement of a closed-form cylinder fit
    (``env3d_torch.primitives.refine.refine_cylinders``; the algebraic circle fit is biased
    by noise along the rays)."""
    from env3d_torch.primitives.refine import refine_cylinders

    with torch.no_grad():
        a, o, r, _ = refine_cylinders(pc[None], torch.ones(1, pc.shape[0], dtype=torch.bool), fit["axis"][None],
                                      fit["origin"][None], fit["radius"][None], sigma_model="constant", loss="huber")
    t = (pc - o[0]) @ a[0]
    return {"axis": a[0], "origin": o[0], "radius": r[0], "height": torch.stack([t.min(), t.max()])}


def cylinder_sequence(sigma: float, sigma_n: float, n_frames: int = 60, n_points: int = 3000, seed: int = 0,
                      refine: bool = True) -> dict:
    g = torch.Generator().manual_seed(seed)
    r = 0.15
    c_base = torch.tensor([0.0, 0.0, 2.0], dtype=F64)  # floor point of the axis
    a_gt = torch.tensor([0.0, -1.0, 0.0], dtype=F64)  # up
    hgt = 1.0
    gm = GeometricMap()
    res = {k: [] for k in ("s_o", "s_r", "s_a", "m_o", "m_r", "m_a")}

    def axis_dist(o, a):  # distance of the GT axis line from point o, and axis angle
        rel = o - c_base
        perp = rel - (rel @ a_gt) * a_gt
        return float(perp.norm()), math.acos(min(1.0, abs(float(a @ a_gt))))

    for k in range(n_frames):
        ang = 2 * math.pi * k / n_frames
        yc = -0.5 - 0.25 * math.sin(3 * ang)
        eye = (1.1 * math.sin(ang), yc - 0.2, 2.0 - 1.1 * math.cos(ang))
        T = look_at(eye, (0.0, -0.5, 2.0))
        R, t = T[:3, :3], T[:3, 3]
        rays = pixel_rays(n_points, g)
        rw = rays @ R.T
        s, ok = _ray_cylinder(t.expand_as(rw), rw, c_base, a_gt, r)
        P = t + s[:, None] * rw
        h = (P - c_base) @ a_gt
        ok &= (h >= 0) & (h <= hgt)
        if ok.sum() < 100:
            continue
        # depth z = s (rays have z = 1 in the camera frame)
        z = s[ok] + sigma * torch.randn(int(ok.sum()), generator=g, dtype=F64)
        pc = rays[ok] * z[:, None]
        Pw = P[ok]
        nrm = Pw - c_base - ((Pw - c_base) @ a_gt)[:, None] * a_gt
        nrm = nrm / nrm.norm(dim=1, keepdim=True)
        nc = nrm @ R + sigma_n * torch.randn(nrm.shape, generator=g, dtype=F64)
        nc = nc / nc.norm(dim=1, keepdim=True)
        fit = fit_cylinder(pc, normals=nc)
        if refine and sigma > 0:
            fit = _refine_cyl(pc, fit)
        # hull: visible angular patch between the silhouettes, heights of the hits
        rel = t - c_base
        rel = rel - (rel @ a_gt) * a_gt
        rho = float(rel.norm())
        phi_c = math.atan2(float(rel[2]), float(rel[0]))
        dphi = 0.97 * math.acos(r / rho)
        h0, h1 = float(h[ok].min()), float(h[ok].max())
        bb = torch.linspace(phi_c - dphi, phi_c + dphi, 16, dtype=F64)
        def ring(b, hh):
            return torch.stack([c_base[0] + r * torch.cos(b), torch.full_like(b, float(c_base[1]) - hh), c_base[2] + r * torch.sin(b)], 1)
        hull_w = torch.cat([ring(bb, h0), ring(bb.flip(0), h1)])
        seg = Segment(id=0, cls=SurfaceClass.CYLINDER, n_pixels=int(ok.sum()), centroid=pc.mean(0),
                      params=fit, hull=(hull_w - t) @ R)
        eid = gm.insert([seg], T, float(k))[0]
        ow = R @ fit["origin"] + t
        aw = R @ fit["axis"]
        so, sa = axis_dist(ow, aw)
        res["s_o"].append(so)
        res["s_a"].append(sa)
        res["s_r"].append(abs(float(fit["radius"]) - r))
        if eid is None:
            continue
        e = gm.get(eid)
        mo, ma = axis_dist(e.params["origin"], e.params["axis"])
        res["m_o"].append(mo)
        res["m_a"].append(ma)
        res["m_r"].append(abs(float(e.params["radius"]) - r))
    big = max(gm.entries, key=lambda e: e.area) if len(gm) else None
    return {"sigma": sigma, "sigma_normals_rad": sigma_n, "refined": refine, "frames": len(res["s_o"]), "entries": len(gm),
            "covered_area_m2": big.area if big else 0.0, "full_area_m2": 2 * math.pi * r * hgt,
            "single_origin_m": stats(res["s_o"]), "single_radius_m": stats(res["s_r"]), "single_axis_rad": stats(res["s_a"]),
            "map_origin_m": stats(res["m_o"]), "map_radius_m": stats(res["m_r"]), "map_axis_rad": stats(res["m_a"]),
            "final_map_origin_m": res["m_o"][-1] if res["m_o"] else None, "final_map_radius_m": res["m_r"][-1] if res["m_r"] else None,
            "final_map_axis_rad": res["m_a"][-1] if res["m_a"] else None}


# ============================================================================ 4. kitchen sweep
def segments_from_instances(frame_depth, exact_depth, inst_img, instances, K, color=None, min_px=150, normals=None) -> list:
    """Per-instance segments: fitted parameters (noisy points), hull from the instance mask contour."""
    import cv2

    H, W = inst_img.shape
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    vv, uu = torch.meshgrid(torch.arange(H, dtype=F64), torch.arange(W, dtype=F64), indexing="ij")
    rays = torch.stack([(uu - cx) / fx, (vv - cy) / fy, torch.ones_like(uu)], -1)  # (H, W, 3)
    segs = []
    for iid, info in instances.items():
        cls = SurfaceClass(int(info["cls"]))
        if cls not in (SurfaceClass.PLANE, SurfaceClass.CYLINDER):
            continue
        m = (inst_img == iid) & (frame_depth > 0)
        if int(m.sum()) < min_px:
            continue
        pts = rays[m] * frame_depth[m].double()[:, None]
        mask8 = (inst_img == iid).numpy().astype(np.uint8)
        cont, hier = cv2.findContours(mask8, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
        if not cont:
            continue
        hier = hier[0]
        outer_i = max((i for i in range(len(cont)) if hier[i][3] < 0), key=lambda i: cv2.contourArea(cont[i]))
        def lift(cn, plane=None):
            cn = cv2.approxPolyDP(cn, 1.5, True).reshape(-1, 2)
            if cn.shape[0] < 3:
                return None
            rr = rays[cn[:, 1], cn[:, 0]]
            if plane is not None:
                n, d = plane
                lam = -d / (rr @ n)
                return rr * lam[:, None]
            return rr * exact_depth[cn[:, 1], cn[:, 0]].double()[:, None]
        col = None
        if color is not None:
            col = color[:, m].double().mean(1)
        if cls == SurfaceClass.PLANE:
            n, d, _ = fit_plane(pts)
            hull = lift(cont[outer_i], (n, d))
            holes = [lift(cont[j], (n, d)) for j in range(len(cont)) if hier[j][3] == outer_i and cv2.contourArea(cont[j]) > 20]
            params = {"normal": n, "d": d}
        else:
            nrm = normals[:, m].double().T if normals is not None else None
            params = fit_cylinder(pts, normals=nrm)
            if not (float(params["radius"]) > 0 and float(params["radius"]) < 1.0):
                continue
            hull = lift(cont[outer_i])
            holes = []
        if hull is None or not torch.isfinite(hull).all():
            continue
        segs.append(Segment(id=int(iid), cls=cls, n_pixels=int(m.sum()), centroid=pts.mean(0), params=params,
                            hull=hull, holes=[h for h in holes if h is not None], color=col))
    return segs


def kitchen_sweep(n_frames: int = 24, H: int = 240, W: int = 320, seed: int = 0) -> dict:
    from env3d_torch.data.synthetic import make_preset, render_sequence

    g = torch.Generator().manual_seed(seed)
    scene = make_preset("kitchen", "near")
    t0 = time.perf_counter()
    frames, gt = render_sequence(scene, "pan_tilt", n=n_frames, sensor="structured_light", generator=g, rate_hz=2.0, H=H, W=W)
    t_render = time.perf_counter() - t0
    gm = GeometricMap()
    pm = PointMap(voxel=0.01)
    gk_diff, pk_diff, n_seg, t_gk, c_gk = [], [], [], [], []
    v_gk = v_pk = 0
    raw_points = 0
    for k in range(n_frames):
        d = frames.depth[k, 0]
        raw_points += int((d > 0).sum())
        T = gt["T_wc"][k]
        pm.integrate(frames[k:k + 1] if hasattr(frames, "__getitem__") else frames, T)
        segs = segments_from_instances(d, gt["depth"][k, 0], gt["instance"][k], gt["instances"][k], frames.K[k],
                                       color=frames.color[k], normals=gt["normals"][k])
        n_seg.append(len(segs))
        t1 = time.perf_counter()
        c1 = time.process_time()
        gm.insert(segs, T, float(gt["timestamps"][k]))
        c_gk.append((time.process_time() - c1) / max(len(segs), 1))
        t_gk.append((time.perf_counter() - t1) / max(len(segs), 1))
        gk_diff.append(len(encode_changes(gm, v_gk)))
        pk_diff.append(len(encode_point_delta(pm, v_pk)))
        v_gk, v_pk = gm.version, pm.version
    full_gk = encode_changes(gm, 0)
    full_pk = encode_point_delta(pm, 0)
    js = gm.to_json()
    out_dir = ROOT / "benchmarks/results"
    try:
        gm.render_png(out_dir / "eval_maps_kitchen_gk.png")
    except Exception as ex:  # picture is a by-product
        print("render_png failed:", ex)
    return {
        "frames": n_frames, "image": [H, W], "render_s": t_render, "segments_per_frame": stats(n_seg),
        "raw_points": raw_points, "raw_bytes": raw_points * 12,
        "pk_voxels": pm.num_voxels, "pk_bytes_xyz_float32": pm.num_voxels * 12, "pk_encoded_bytes": len(full_pk),
        "gk_entries": len(gm), "gk_planes": sum(e.cls == SurfaceClass.PLANE for e in gm.entries),
        "gk_cylinders": sum(e.cls == SurfaceClass.CYLINDER for e in gm.entries),
        "gk_hull_points": gm.num_hull_points(), "gk_json_bytes": len(js), "gk_binary_bytes": len(full_gk),
        "gk_diff_bytes_per_update": stats(gk_diff), "gk_diff_kB_per_s_at_2Hz": float(np.mean(gk_diff[1:] or gk_diff)) * 2 / 1e3,
        "pk_diff_bytes_per_update": stats(pk_diff), "pk_diff_kB_per_s_at_2Hz": float(np.mean(pk_diff[1:] or pk_diff)) * 2 / 1e3,
        "gk_insert_ms_per_segment": stats(np.array(t_gk) * 1e3),
        "gk_insert_cpu_ms_per_segment": stats(np.array(c_gk) * 1e3),
    }


def tum_pk(n_frames: int = 30, step: int = 15) -> dict | None:
    """Point map of the real TUM fr1/rpy sequence with ground-truth poses, updates at 2 Hz."""
    from env3d_torch import data_root

    root = data_root() / "tum_fr1_rpy"
    if not (root / "depth.txt").exists():
        return None
    from env3d_torch.data.tum import TumSequence

    seq = TumSequence(root)
    pm = PointMap(voxel=0.01)
    diffs, raw, t_int, t_carve = [], 0, [], []
    v = 0
    stop = min(len(seq), n_frames * step)
    for i in range(0, stop, step):
        fr = seq[i]
        T = seq.gt_poses[i]
        raw += int(fr.valid.sum())
        t0 = time.perf_counter()
        pm.carve(fr.depth, fr.K, T)
        t1 = time.perf_counter()
        pm.integrate(fr, T)
        t2 = time.perf_counter()
        t_carve.append(t1 - t0)
        t_int.append(t2 - t1)
        diffs.append(len(encode_point_delta(pm, v)))
        v = pm.version
    return {"frames": len(diffs), "raw_points": raw, "raw_bytes": raw * 12, "pk_voxels": pm.num_voxels,
            "pk_bytes_xyz_float32": pm.num_voxels * 12, "pk_diff_bytes_per_update": stats(diffs),
            "pk_diff_kB_per_s_at_2Hz": float(np.mean(diffs[1:] or diffs)) * 2 / 1e3,
            "integrate_ms": stats(np.array(t_int) * 1e3), "carve_ms": stats(np.array(t_carve) * 1e3)}


def tum_gk(n_frames: int = 30, step: int = 15) -> dict | None:
    """Geometric map of TUM fr1/rpy through the project's segmentation (``env3d_torch.segment``)
    with ground-truth poses, one update per 2 Hz frame."""
    from env3d_torch import data_root

    root = data_root() / "tum_fr1_rpy"
    if not (root / "depth.txt").exists():
        return None
    try:
        from env3d_torch import segment
    except Exception:  # stage not available
        return None
    from env3d_torch.data.tum import TumSequence

    seq = TumSequence(root)
    gm = GeometricMap()
    diffs, nseg, c_gk, v = [], [], [], 0
    for i in range(0, min(len(seq), n_frames * step), step):
        fr = seq[i]
        res = segment(fr)[0]
        c0 = time.process_time()
        gm.insert(res, seq.gt_poses[i], float(seq.timestamps[i]))
        c_gk.append((time.process_time() - c0) / max(len(res.segments), 1))
        nseg.append(len(res.segments))
        diffs.append(len(encode_changes(gm, v)))
        v = gm.version
    big = sorted(gm.entries, key=lambda e: -e.area)
    try:
        gm.render_png(ROOT / "benchmarks/results/eval_maps_tum_gk.png", up=(0.0, 0.0, 1.0), view=(0.3, -0.6, 0.8))
    except Exception as ex:
        print("render_png failed:", ex)
    return {"frames": len(diffs), "segments_per_frame": stats(nseg), "gk_entries": len(gm),
            "gk_entries_over_0.05m2": sum(e.area > 0.05 for e in big), "largest_areas_m2": [round(e.area, 3) for e in big[:8]],
            "gk_hull_points": gm.num_hull_points(), "gk_binary_bytes": len(encode_changes(gm, 0)), "gk_json_bytes": len(gm.to_json()),
            "gk_diff_bytes_per_update": stats(diffs), "gk_diff_kB_per_s_at_2Hz": float(np.mean(diffs[1:] or diffs)) * 2 / 1e3,
            "gk_insert_cpu_ms_per_segment": stats(np.array(c_gk) * 1e3)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--kitchen-frames", type=int, default=24)
    ap.add_argument("--kitchen-size", type=int, nargs=2, default=[240, 320])
    ap.add_argument("--tum-frames", type=int, default=30)
    ap.add_argument("--sizes", type=int, nargs="+", default=[10, 50, 100, 200, 500])
    ap.add_argument("--skip-kitchen", action="store_true")
    ap.add_argument("--skip-tum-gk", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/eval_maps.json"))
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    out: dict = {"note": "shared 2-core CPU: timings noisy (2-4x pessimistic)"}

    out["plane"] = [plane_sequence(0.0, a.frames), plane_sequence(0.015, a.frames),
                    plane_sequence(0.015, a.frames, pose_rot=0.01, pose_trans=0.01)]
    print("Plane map vs single segments (rad / m): mean (max)")
    print(f"{'sigma':>6} {'pose err':>10} {'single n':>18} {'map n':>18} {'single d':>18} {'map d':>18} entries")
    for r in out["plane"]:
        f = lambda s: f"{s['mean']:.5f} ({s['max']:.5f})"
        pe = f"{r['pose_rot_rad']}/{r['pose_trans_m']}"
        print(f"{r['sigma']:>6} {pe:>10} {f(r['single_normal_rad']):>18} {f(r['map_normal_rad']):>18} {f(r['single_d_m']):>18} {f(r['map_d_m']):>18} {r['entries']}")

    out["cylinder"] = [cylinder_sequence(0.0, 0.0, a.frames), cylinder_sequence(0.015, 0.1, a.frames)]
    print("\nCylinder map vs single segments: mean (max); origin/radius m, axis rad")
    for r in out["cylinder"]:
        f = lambda s: f"{s['mean']:.4f} ({s['max']:.4f})"
        print(f" sigma {r['sigma']}: origin {f(r['single_origin_m'])} -> {f(r['map_origin_m'])}; radius {f(r['single_radius_m'])} -> "
              f"{f(r['map_radius_m'])}; axis {f(r['single_axis_rad'])} -> {f(r['map_axis_rad'])}; entries {r['entries']}, "
              f"area {r['covered_area_m2']:.3f}/{r['full_area_m2']:.3f} m^2")

    spec = importlib.util.spec_from_file_location("bench_maps", ROOT / "benchmarks/bench_maps.py")
    bm = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bm)
    out["insert_time_vs_size"] = bm.gk_insert_times(a.sizes, repeats=9)
    print("\nGK insertion time vs map size (ms per segment, median [best]): entries merge(cand/clip) new(cand)")
    for r in out["insert_time_vs_size"]:
        print(f"  {r['entries']:>5} {r['merge_ms']:.3f} [{r['merge_min_ms']:.3f}] ({r['merge_candidates_ms']:.3f}/{r['merge_clip_ms']:.3f})  "
              f"{r['new_ms']:.3f} [{r['new_min_ms']:.3f}] ({r['new_candidates_ms']:.3f})")

    if not a.skip_kitchen:
        H, W = a.kitchen_size
        out["kitchen"] = k = kitchen_sweep(a.kitchen_frames, H, W)
        print(f"\nSynthetic kitchen, {k['frames']} frames {W}x{H} at 2 Hz (Table 7.1 analogue)")
        print(f"  raw clouds {k['raw_points']:>10d} points {k['raw_bytes'] / 1e6:9.2f} MB  100 %")
        print(f"  point map  {k['pk_voxels']:>10d} voxels {k['pk_bytes_xyz_float32'] / 1e6:9.2f} MB  {100 * k['pk_bytes_xyz_float32'] / k['raw_bytes']:.2f} % (encoded delta {k['pk_encoded_bytes'] / 1e6:.2f} MB)")
        print(f"  geom. map  {k['gk_entries']:>4d} entries ({k['gk_planes']} planes, {k['gk_cylinders']} cylinders), {k['gk_hull_points']} hull points: "
              f"binary {k['gk_binary_bytes'] / 1e3:.2f} kB, JSON {k['gk_json_bytes'] / 1e3:.2f} kB ({100 * k['gk_binary_bytes'] / k['raw_bytes']:.4f} %)")
        print(f"  differential at 2 Hz: GK {k['gk_diff_kB_per_s_at_2Hz']:.2f} kB/s, PK {k['pk_diff_kB_per_s_at_2Hz']:.1f} kB/s; "
              f"GK insert {k['gk_insert_ms_per_segment']['mean']:.2f} ms/segment wall, {k['gk_insert_cpu_ms_per_segment']['mean']:.2f} ms CPU")
    t = tum_pk(a.tum_frames)
    if t is not None:
        out["tum_fr1_rpy_pk"] = t
        print(f"\nTUM fr1/rpy, {t['frames']} frames at 2 Hz, GT poses: raw {t['raw_points']} points ({t['raw_bytes'] / 1e6:.1f} MB) -> "
              f"PK {t['pk_voxels']} voxels ({t['pk_bytes_xyz_float32'] / 1e6:.2f} MB); PK delta {t['pk_diff_kB_per_s_at_2Hz']:.0f} kB/s; "
              f"integrate {t['integrate_ms']['mean']:.0f} ms, carve {t['carve_ms']['mean']:.0f} ms per frame")
    if not a.skip_tum_gk:
        t = tum_gk(a.tum_frames)
        if t is not None:
            out["tum_fr1_rpy_gk"] = t
            print(f"TUM fr1/rpy GK via env3d_torch.segment: {t['frames']} frames, {t['segments_per_frame']['mean']:.0f} segments/frame -> "
                  f"{t['gk_entries']} entries ({t['gk_entries_over_0.05m2']} over 0.05 m^2), {t['gk_hull_points']} hull points, "
                  f"{t['gk_binary_bytes'] / 1e3:.1f} kB binary / {t['gk_json_bytes'] / 1e3:.1f} kB JSON; diff {t['gk_diff_kB_per_s_at_2Hz']:.1f} kB/s; "
                  f"{t['gk_insert_cpu_ms_per_segment']['mean']:.2f} ms CPU per segment")
    p = pathlib.Path(a.out)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(out, indent=2))
    print(f"\nwrote {p}")
    return out


if __name__ == "__main__":
    main()
