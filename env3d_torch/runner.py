"""Run a configured sequence through the :class:`~env3d_torch.pipeline.Pipeline` and write the
output folder (used by ``env3d demo`` / ``env3d run``).

Output folder:
    config.yaml            the composed config that was run
    trajectory.txt         TUM format, camera to world
    point_map.ply          the point map (voxel centroids, colour when present)
    geometric_map.json     the geometric map (entries with parameters, hulls, colour, weight)
    geometric_map.bin      its compact binary encoding (see docs/transfer_format.md)
    geometric_map.ply      a triangle mesh of the geometric map for viewers
    map.png                a rendered picture of the geometric map
    labels_XXXX.png, normals_XXXX.png   segmentation / normal images of a few frames
    summary.json           ms_per_frame, per-stage ms per frame, map sizes (bytes), entry counts
    tb/                    TensorBoard events
"""
from __future__ import annotations

import json
import pathlib
import time
from typing import Iterator

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from .frames import Frames
from .pipeline import Pipeline
from .viz import label_image, normal_image

__all__ = ["run_sequence", "iter_batches", "build_pipeline"]


def _c(cfg, key, default=None):
    v = OmegaConf.select(cfg, key, default=default) if isinstance(cfg, DictConfig) else cfg.get(key, default)
    return default if v is None else v


def iter_batches(cfg: DictConfig) -> tuple[Iterator[Frames], dict]:
    """Frames of the configured dataset in batches of ``pipeline.batch_size``, plus info
    (ground-truth poses where known)."""
    name = str(_c(cfg, "data.name", "synthetic"))
    bs = int(_c(cfg, "pipeline.batch_size", 8))
    dev = str(_c(cfg, "device", "cpu"))
    if name == "synthetic":
        from .data import synthetic as syn

        g = torch.Generator().manual_seed(int(_c(cfg, "seed", 0)))
        scene = syn.make_preset(str(_c(cfg, "data.preset", "kitchen")), view=str(_c(cfg, "data.view", "near")),
                                seed=int(_c(cfg, "seed", 0)))
        H, W = _c(cfg, "data.height", None), _c(cfg, "data.width", None)
        if H and W:
            scene.H, scene.W = int(H), int(W)
            scene.K = syn.default_K(int(H), int(W))
        frames, gt = syn.render_sequence(
            scene,
            kind=str(_c(cfg, "data.trajectory", "pan_tilt")),
            n=int(_c(cfg, "data.n_frames", 30)),
            sensor=_c(cfg, "data.sensor", "structured_light"),
            generator=g,
            batch=bs,
        )
        frames = frames.to(dev)
        info = {"name": "synthetic", "gt_T_wc": np.asarray(gt["T_wc"], np.float64), "timestamps": np.asarray(gt["timestamps"])}

        def gen():
            for s in range(0, frames.B, bs):
                yield frames[s : s + bs]

        return gen(), info
    if name == "tum":
        from .data.tum import TumSequence

        path = _c(cfg, "data.path", None)
        if not path:
            raise ValueError("data.path must name a TUM-layout folder (data=tum data.path=PATH)")
        intr = _c(cfg, "data.intrinsics", None)
        if intr is not None and not isinstance(intr, str):
            intr = tuple(float(x) for x in intr)
        kw = {k: v for k, v in OmegaConf.to_container(cfg.data, resolve=True).items() if k != "name"}
        kw["intrinsics"] = intr
        seq = TumSequence(**kw)
        info = {"name": "tum", "gt_T_wc": getattr(seq, "gt_poses", None), "timestamps": np.asarray(seq.timestamps)}

        def gen():
            for s in range(0, len(seq), bs):
                yield seq.frames(s, min(s + bs, len(seq))).to(dev)

        return gen(), info
    from .data.readers import open_dataset

    kw = {k: v for k, v in OmegaConf.to_container(cfg.data, resolve=True).items() if k != "name"}
    got = open_dataset(name, **kw)
    frames = got[0] if isinstance(got, tuple) else got
    gt_poses = None
    if isinstance(got, tuple) and isinstance(got[1], dict):
        gt_poses = got[1].get("T_wc")
    frames = frames.to(dev)
    info = {"name": name, "gt_T_wc": None if gt_poses is None else np.asarray(gt_poses, np.float64)}

    def gen_other():
        for s in range(0, frames.B, bs):
            yield frames[s : s + bs]

    return gen_other(), info


def _prefetched(batches: Iterator[Frames], prefetch: bool, pipe: Pipeline) -> Iterator[Frames]:
    """Yield the batches; with ``prefetch`` the next one is loaded in a background thread while
    the caller processes the current one (image decoding releases the GIL). The time spent
    waiting for a batch is added to ``pipe.times["load"]``."""
    import concurrent.futures as cf

    it = iter(batches)
    nxt = lambda: next(it, None)  # noqa: E731
    if not prefetch:
        while True:
            t = time.perf_counter()
            b = nxt()
            pipe.times["load"] += (time.perf_counter() - t) * 1e3
            if b is None:
                return
            yield b
    with cf.ThreadPoolExecutor(1) as ex:
        fut = ex.submit(nxt)
        while True:
            t = time.perf_counter()
            b = fut.result()
            pipe.times["load"] += (time.perf_counter() - t) * 1e3
            if b is None:
                return
            fut = ex.submit(nxt)
            yield b


def build_pipeline(cfg: DictConfig, initial_pose=None) -> Pipeline:
    p = cfg.pipeline
    return Pipeline(
        filters=cfg.get("filters"),
        registration=cfg.get("registration"),
        segmentation=cfg.get("segmentation"),
        refine=cfg.get("refine"),
        map=cfg.get("map"),
        stages=list(p.stages),
        segment_every=int(p.get("segment_every", 1)),
        carve_every=int(p.get("carve_every", 1)),
        transfer_hz=float(p.get("transfer_hz", 2.0)),
        num_threads=int(p.get("num_threads", 1)),
        overlap=bool(p.get("overlap", True)),
        initial_pose=initial_pose,
    )


def _normals_cfg(cfg) -> tuple[str, dict]:
    nc = OmegaConf.to_container(cfg.normals, resolve=True) if cfg.get("normals") is not None else {}
    method = str(nc.get("method", "nnb"))
    kw = dict(nc.get(method) or {})
    if nc.get("num_threads") is not None:
        kw["num_threads"] = nc["num_threads"]
    return method, kw


def _save_images(out: pathlib.Path, o, frames: Frames, k: int, cfg=None, writer=None) -> None:
    """Label and normal PNGs of one frame (normals from the ``normals`` stage config when the
    segmentation did not return them); the label overlay also goes to TensorBoard."""
    import cv2

    seg = o.segmentation
    if seg is None:
        return
    if seg.normals is None and cfg is not None:
        from .normals import normals as normals_fn

        method, kw = _normals_cfg(cfg)
        seg.normals = normals_fn(frames[k], method=method, **kw)[0][0]
    img = label_image(seg.labels)
    cv2.imwrite(str(out / f"labels_{o.index:04d}.png"), img[..., ::-1])
    if writer is not None:
        writer.add_image("labels", img, o.index, dataformats="HWC")
    if seg.normals is not None:
        nimg = normal_image(seg.normals)
        cv2.imwrite(str(out / f"normals_{o.index:04d}.png"), nimg[..., ::-1])


def run_sequence(cfg: DictConfig) -> dict:
    """Run the configured data through the pipeline and write the output folder; returns the summary."""
    out = pathlib.Path(str(cfg.out))
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    torch.manual_seed(int(_c(cfg, "seed", 0)))
    batches, info = iter_batches(cfg)
    gt = info.get("gt_T_wc")
    pipe = build_pipeline(cfg, initial_pose=None if gt is None else gt[0])
    writer = None
    if bool(_c(cfg, "pipeline.tensorboard", True)):
        try:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(out / "tb"))
        except Exception:  # tensorboard missing: logging is optional
            writer = None
    n_img = int(_c(cfg, "pipeline.save_images", 4))
    saved = 0
    raw_points = 0
    t0 = time.perf_counter()
    c0 = time.process_time()
    with torch.no_grad():
        for frames in _prefetched(batches, bool(_c(cfg, "pipeline.prefetch", True)), pipe):
            raw_points += int(frames.valid.sum())
            outs = pipe.process(frames)
            for k, o in enumerate(outs):
                if saved < n_img and o.segmentation is not None and o.index % max(1, pipe.segment_every) == 0:
                    _save_images(out, o, frames, k, cfg, writer)
                    saved += 1
                if writer is not None and o.segmentation is not None:
                    writer.add_scalar("segments/count", len(o.segmentation.segments), o.index)
                if writer is not None and o.transfer_bytes:
                    writer.add_scalar("transfer/bytes", o.transfer_bytes, o.index)
    wall = (time.perf_counter() - t0) * 1e3
    cpu = (time.process_time() - c0) * 1e3
    n = max(pipe.n_frames, 1)
    from .data.tum import write_tum_trajectory

    write_tum_trajectory(out / "trajectory.txt", np.asarray(pipe.timestamps), np.stack(pipe.poses))
    summary: dict = {
        "data": info["name"],
        "n_frames": pipe.n_frames,
        "ms_per_frame": wall / n,
        "cpu_ms_per_frame": cpu / n,  # process CPU time (all threads, incl. the loader)
        "raw_points": raw_points,  # valid depth pixels read (raw clouds: 12 bytes each as float32)
        "stages_ms_per_frame": pipe.timing_table(),
    }
    sizes: dict = {}
    if pipe.point_map is not None:
        pipe.point_map.export_ply(out / "point_map.ply")
        sizes["point_map_ply"] = (out / "point_map.ply").stat().st_size
        summary["point_map_voxels"] = int(pipe.point_map.num_voxels)
    if pipe.geometric_map is not None:
        gm = pipe.geometric_map
        (out / "geometric_map.json").write_text(gm.to_json())
        from .maps import encode_changes

        blob = encode_changes(gm, 0)
        (out / "geometric_map.bin").write_bytes(blob)
        sizes["geometric_map_json"] = (out / "geometric_map.json").stat().st_size
        sizes["geometric_map_bin"] = len(blob)
        try:
            gm.export_mesh(out / "geometric_map.ply")
            gm.render_png(out / "map.png")
        except Exception as e:  # viewer exports are best effort, the JSON is the product
            summary["export_warning"] = f"{type(e).__name__}: {e}"
        counts: dict = {}
        for e in gm.entries:
            counts[str(e.cls)] = counts.get(str(e.cls), 0) + 1
        summary["entries_by_class"] = counts
        summary["geometric_map_entries"] = len(gm)
        summary["transfer_bytes_per_s"] = pipe.transfer_rate()
        summary["geometric_map_pruned"] = int(getattr(gm, "pruned", 0))
    summary["sizes_bytes"] = sizes
    if gt is not None and len(gt) >= pipe.n_frames:
        from .eval import absolute_trajectory_error

        try:
            a = absolute_trajectory_error(np.asarray(gt[: pipe.n_frames]), np.stack(pipe.poses))
            summary["ate_m"] = {k: float(getattr(a, k)) for k in ("rmse", "mean", "median", "max")}
        except Exception as e:
            summary["ate_error"] = str(e)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    if writer is not None:
        for k, v in summary["stages_ms_per_frame"].items():
            writer.add_scalar(f"timing_ms/{k}", v, 0)
        writer.add_scalar("timing_ms/ms_per_frame", summary["ms_per_frame"], 0)
        for k, v in sizes.items():
            writer.add_scalar(f"size_bytes/{k}", v, 0)
        writer.close()
    tbl = summary["stages_ms_per_frame"]
    print("stage            ms/frame")
    for k, v in tbl.items():
        print(f"{k:<16} {v:8.2f}")
    return summary
