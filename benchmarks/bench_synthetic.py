"""Speed and exactness of the synthetic ray caster, side by side with Open3D's RaycastingScene.

Same scene, same camera: our analytic batched torch ray caster (float64 inside, exact cylinders and
spheres, labels + EDGE/CORNER bands + normals + colour) vs Open3D 0.20 ``RaycastingScene`` (Embree) on
triangle meshes of the primitives (cylinders/spheres tessellated; depth/instance/normals only).
Also times the sensor models and a 30-frame ``render_sequence``.

Exactness: max |depth - analytic| on a tilted plane, and the radius error of the points of a
5 cm cylinder (Open3D with its default cylinder resolution 20 and a fine one, 100).

Median of repeated runs; prints a table and writes ``benchmarks/results/synthetic.json``.
The CPU is shared with other jobs, so absolute times are noisy (often 2-4x pessimistic).
Usage: .venv/bin/python benchmarks/bench_synthetic.py [--repeats 5] [--H 480 --W 640]
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from _timing import median_time  # noqa: E402
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from env3d_torch.data.synthetic import (  # noqa: E402
    Box, Cylinder, Plane, Rect, Scene, make_preset, render, render_sequence, structured_light_noise, tof_sensor,
)


# --------------------------------------------------------------------------- Open3D mesh version
def _o3d_meshes(scene: Scene, cyl_res: int = 20, sph_res: int = 20, plane_size: float = 40.0):
    import open3d as o3d

    meshes = []
    for p in scene.primitives:
        if isinstance(p, (Plane, Rect)):
            if isinstance(p, Plane):
                n = p.normal.numpy()
                c = -p.d * n
                a = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
                u = a - (a @ n) * n; u /= np.linalg.norm(u)
                v = np.cross(n, u)
                su = sv = plane_size
            else:
                c, u, v = p.center.numpy(), p.u_axis.numpy(), p.v_axis.numpy()
                su, sv = p.size_uv.tolist()
            V = np.array([c - u * su / 2 - v * sv / 2, c + u * su / 2 - v * sv / 2, c + u * su / 2 + v * sv / 2,
                          c - u * su / 2 + v * sv / 2])
            m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(V), o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]])))
        elif isinstance(p, Box):
            s = p.size.numpy()
            m = o3d.geometry.TriangleMesh.create_box(*s)
            m.translate(-s / 2)
            m.rotate(p.R.numpy(), center=(0, 0, 0))
            m.translate(p.center.numpy())
        elif isinstance(p, Cylinder):
            m = o3d.geometry.TriangleMesh.create_cylinder(p.radius, p.height, resolution=cyl_res)
            # open3d's cylinder: axis z, centred at the origin
            a = p.axis.numpy()
            z = np.array([0, 0, 1.0])
            v = np.cross(z, a); s = np.linalg.norm(v); c = z @ a
            if s < 1e-12:
                R = np.eye(3) if c > 0 else np.diag([1.0, -1, -1])
            else:
                vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
                R = np.eye(3) + vx + vx @ vx * ((1 - c) / s**2)
            m.rotate(R, center=(0, 0, 0))
            m.translate(p.base_center.numpy() + a * p.height / 2)
        else:
            m = o3d.geometry.TriangleMesh.create_sphere(p.radius, resolution=sph_res)
            m.translate(p.center.numpy())
        meshes.append(m)
    return meshes


def o3d_render(scene: Scene, T_wc: np.ndarray, K: np.ndarray, H: int, W: int, cyl_res: int = 20):
    import open3d as o3d

    rs = o3d.t.geometry.RaycastingScene()
    for m in _o3d_meshes(scene, cyl_res=cyl_res):
        rs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))

    def go():
        rays = rs.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(np.linalg.inv(T_wc)), W, H)
        ans = rs.cast_rays(rays)
        t = ans["t_hit"].numpy()
        r = rays.numpy()
        pw = r[..., :3] + t[..., None] * r[..., 3:]
        pc = (pw - T_wc[:3, 3]) @ T_wc[:3, :3]
        z = np.where(np.isfinite(t), pc[..., 2], 0.0)
        return z, ans["geometry_ids"].numpy(), pc

    return go


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--H", type=int, default=480)
    ap.add_argument("--W", type=int, default=640)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "synthetic.json"))
    A = ap.parse_args()
    H, W, n = A.H, A.W, A.repeats
    rows, res = [], {"H": H, "W": W, "torch_threads": torch.get_num_threads(), "timings_ms": {}, "exactness": {}}

    # ---- speed on the presets
    for name, view in (("kitchen", "near"), ("table", "far"), ("cupboard", "far")):
        sc = make_preset(name, view, seed=0, H=H, W=W)
        K = sc.default_K().numpy()
        T = sc.T_wc.numpy()
        t_ours = median_time(lambda: render(sc), n)
        t_ours_nb = median_time(lambda: render(sc, band_px=0), n)
        T8 = sc.T_wc[None].repeat(8, 1, 1)
        t_ours8 = median_time(lambda: render(sc, T_wc=T8), max(1, n // 2)) / 8
        go = o3d_render(sc, T, K, H, W)
        t_o3d = median_time(go, n)
        key = f"{name}/{view}"
        res["timings_ms"][key] = {"prims": len(sc.primitives), "ours_full": t_ours * 1e3, "ours_no_edges": t_ours_nb * 1e3,
                                  "ours_batch8_per_frame": t_ours8 * 1e3, "open3d_raycast": t_o3d * 1e3}
        rows.append((f"render {key} ({len(sc.primitives)} prims)", t_ours * 1e3, t_ours_nb * 1e3, t_ours8 * 1e3, t_o3d * 1e3))

    # ---- one thread (default) vs torch's thread setting
    sc = make_preset("kitchen", "near", seed=0, H=H, W=W)
    t1 = median_time(lambda: render(sc, num_threads=1), n)
    tn = median_time(lambda: render(sc, num_threads=None), n)
    res["timings_ms"]["kitchen/near threads"] = {"one_thread": t1 * 1e3, f"{torch.get_num_threads()}_threads": tn * 1e3}
    rows.append((f"kitchen/near 1 vs {torch.get_num_threads()} threads", t1 * 1e3, float("nan"), float("nan"), tn * 1e3))

    # ---- sensors
    sc = make_preset("kitchen", "far", seed=0, H=H, W=W)
    r = render(sc)
    g = torch.Generator().manual_seed(0)
    t_sl = median_time(lambda: structured_light_noise(r.depth, g, normals=r.normals, points=r.points, K=r.K.float(), baseline=0.075), n)
    t_tof = median_time(lambda: tof_sensor(r, g), n)
    t_seq = median_time(lambda: render_sequence(sc, "pan_tilt", n=30, generator=torch.Generator().manual_seed(0)), 1, warm=0)
    res["timings_ms"]["structured_light_noise"] = t_sl * 1e3
    res["timings_ms"]["tof_sensor"] = t_tof * 1e3
    res["timings_ms"]["render_sequence_30"] = t_seq * 1e3

    # ---- exactness: tilted plane and a 5 cm cylinder
    n_w = np.array([0.2, -0.3, -1.0]); n_w /= np.linalg.norm(n_w)
    sc = Scene([Plane(n_w, 2.0)], H=H, W=W)
    rr = render(sc)
    K = sc.default_K().numpy()
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    z_true = -2.0 / (rays @ n_w)
    e_ours = float(np.abs(rr.depth[0, 0].numpy() - z_true).max())
    z_o3d, _, _ = o3d_render(sc, np.eye(4), K, H, W)()
    e_o3d = float(np.abs(z_o3d - z_true).max())
    base = np.array([0.0, 0.3, 1.2])
    sc = Scene([Plane((0, 0, -1), 3.0), Cylinder(base, (0, -1, 0), 0.05, 0.5, caps=False)], H=H, W=W)
    rr = render(sc)
    m = (rr.instance[0] == 1).numpy()
    p = rr.points[0].numpy().reshape(3, -1).T[m.reshape(-1)]
    rad_ours = float(np.abs(np.hypot(p[:, 0] - base[0], p[:, 2] - base[2]) - 0.05).max())
    rad_o3d = {}
    for res_c in (20, 100):
        z, gid, pc = o3d_render(sc, np.eye(4), K, H, W, cyl_res=res_c)()
        mm = (gid == 1) & (z > 0)
        q = pc[mm]
        rad_o3d[res_c] = float(np.abs(np.hypot(q[:, 0] - base[0], q[:, 2] - base[2]) - 0.05).max())
    res["exactness"] = {"plane_depth_max_err_m": {"ours": e_ours, "open3d": e_o3d},
                        "cylinder_radius_max_err_m": {"ours": rad_ours, "open3d_res20": rad_o3d[20], "open3d_res100": rad_o3d[100]}}

    print(f"{H}x{W}, torch threads {torch.get_num_threads()} (shared CPU: timings noisy, 2-4x pessimistic)")
    print(f"{'case':38s} {'ours ms':>9s} {'no edges':>9s} {'batch8/fr':>9s} {'Open3D ms':>10s}  (threads row: last = ours, torch threads)")
    for row in rows:
        print(f"{row[0]:38s} {row[1]:9.0f} {row[2]:9.0f} {row[3]:9.0f} {row[4]:10.0f}")
    print(f"structured_light_noise (shadows+grazing): {t_sl*1e3:.1f} ms   tof_sensor: {t_tof*1e3:.1f} ms   "
          f"render_sequence 30 frames: {t_seq:.1f} s")
    print(f"plane depth max error: ours {e_ours:.2e} m, Open3D {e_o3d:.2e} m")
    print(f"cylinder (r=5 cm) radius max error: ours {rad_ours:.2e} m, Open3D res 20 {rad_o3d[20]:.2e} m, res 100 {rad_o3d[100]:.2e} m")
    out = pathlib.Path(A.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
