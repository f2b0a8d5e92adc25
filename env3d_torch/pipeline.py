"""The whole chain of SPEC 3 as one configurable object.

preprocessing -> registration -> point-map update -> segmentation -> [refinement]
-> geometric-map update -> differential transfer.

Per-frame stages run batched over a chunk of consecutive frames; pose chaining and map
integration run in frame order. Every stage is timed (wall clock, ms) so the Table 7.2
analogue can be printed.
"""
from __future__ import annotations

import time
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np
import torch

from .frames import Frames

__all__ = ["Pipeline", "FrameOutput"]

ALL_STAGES = ("filters", "registration", "point_map", "segmentation", "refine", "map", "transfer")


@dataclass
class FrameOutput:
    """What the pipeline produced for one frame."""

    index: int
    timestamp: float
    T_wc: np.ndarray  # (4,4) float64 camera-to-world
    registration: dict = field(default_factory=dict)
    segmentation: Any = None  # SegmentationResult or None
    transfer_bytes: int = 0


def _kw(cfg: Mapping | None, drop: tuple[str, ...] = ()) -> dict:
    if cfg is None:
        return {}
    try:
        from omegaconf import OmegaConf

        if OmegaConf.is_config(cfg):
            cfg = OmegaConf.to_container(cfg, resolve=True)
    except ImportError:  # pragma: no cover
        pass
    return {k: v for k, v in dict(cfg).items() if k not in drop and not str(k).startswith("_")}


class _Done:
    """A finished job with the ``result()`` of a future (the ``overlap=False`` path)."""

    def __init__(self, value: Any) -> None:
        self.value = value

    def result(self) -> Any:
        return self.value


class Pipeline:
    """Run frames through every enabled stage and keep the hybrid map.

    Args:
        filters, registration, segmentation, refine, map: keyword dicts of the stages (the hydra
            groups of the same name; keys are the stage functions' keyword arguments).
        stages: enabled stages, a subset of ``ALL_STAGES`` (order is fixed by SPEC 3).
        segment_every: segment / update the geometric map every N-th frame (A6 asks for a
            whole-model update every 0.5 s: 15 at 30 Hz).
        carve_every: carve the point map with every N-th frame (A4; 0 = never). Carving projects
            every voxel, so its cost grows with the map; integration runs every frame (A3).
        transfer_hz: rate at which map changes are encoded for the operator (A7).
        num_threads: torch intra-op threads while :meth:`process` runs (restored afterwards);
            1 is fastest on a shared CPU (2 threads were up to 10x slower for the map stage under
            contention); 0 leaves torch's setting.
        upstream: optional ``torch.nn.Module`` applied to the depth ``(B,1,H,W)`` before
            everything (e.g. a learned depth correction); gradients flow through it when enabled.
        overlap: run segmentation (and refinement) of a batch on a worker thread while the main
            thread registers the batch and updates the point map (they only share the filtered
            frames; the geometric-map update waits for both). Same results as ``False``; on two
            or more cores the batch takes about ``max(registration + point map, segmentation)``
            instead of their sum. The per-stage times are then each thread's own wall time, so
            their sum exceeds the elapsed time.

        initial_pose: ``(4, 4)`` camera-to-world pose of the first frame (default identity).

    Use :meth:`process` with consecutive batches; read :attr:`poses`, :attr:`point_map`,
    :attr:`geometric_map`, :meth:`timing_table` (ms per frame per stage; ``point_map.carve`` is
    a part of ``point_map``), :attr:`last_frames` (the preprocessed last batch; it keeps the
    graph through ``upstream`` outside ``torch.no_grad()``).
    """

    def __init__(
        self,
        filters: Mapping | None = None,
        registration: Mapping | None = None,
        segmentation: Mapping | None = None,
        refine: Mapping | None = None,
        map: Mapping | None = None,
        normals: Mapping | None = None,
        stages: tuple[str, ...] | list[str] = ("filters", "registration", "point_map", "segmentation", "map", "transfer"),
        segment_every: int = 1,
        carve_every: int = 1,
        transfer_hz: float = 2.0,
        upstream: torch.nn.Module | None = None,
        initial_pose: np.ndarray | None = None,
        num_threads: int = 1,
        overlap: bool = True,
    ) -> None:
        bad = [s for s in stages if s not in ALL_STAGES]
        if bad:
            raise ValueError(f"stages: unknown stage(s) {bad}; choose from {ALL_STAGES}")
        if int(num_threads) < 0:
            raise ValueError(f"num_threads must be >= 0 (0 = leave torch's setting), got {num_threads}")
        self.num_threads = int(num_threads)
        if not isinstance(overlap, bool):
            raise TypeError(f"overlap must be a bool, got {type(overlap).__name__}")
        self.overlap = overlap
        self._worker = None
        if int(segment_every) < 1:
            raise ValueError(f"segment_every must be >= 1, got {segment_every}")
        self.stages = tuple(s for s in ALL_STAGES if s in stages)
        self.filters_cfg = _kw(filters)
        self.registration_cfg = _kw(registration)
        self.segmentation_cfg = _kw(segmentation)
        if self.segmentation_cfg.get("compile") is None:
            # the pipeline segments every segment_every-th frame: the seconds of a first compile
            # per process cost more than the ~7 ms per segmentation they save in a typical run
            self.segmentation_cfg["compile"] = False
        self.refine_cfg = _kw(refine)
        self.map_cfg = _kw(map)
        self.segment_every = int(segment_every)
        if int(carve_every) < 0:
            raise ValueError(f"carve_every must be >= 0 (0 = never carve), got {carve_every}")
        self.carve_every = int(carve_every)
        self.transfer_period = 1.0 / float(transfer_hz) if transfer_hz else 0.0
        self.upstream = upstream
        self.times: dict[str, float] = defaultdict(float)
        self.n_frames = 0
        self.poses: list[np.ndarray] = []
        self.timestamps: list[float] = []
        self._prev: Frames | None = None
        self.last_frames: Frames | None = None
        self._T = np.asarray(initial_pose, np.float64) if initial_pose is not None else np.eye(4)
        self.point_map = None
        self.geometric_map = None
        self.transfer_log: list[dict] = []
        self._last_sent_version = 0
        self._last_sent_time: float | None = None
        if "point_map" in self.stages:
            from .maps import PointMap

            self.point_map = PointMap(**_kw(self.map_cfg.get("point_map")))
        if "map" in self.stages:
            from .maps import GeometricMap

            self.geometric_map = GeometricMap(**_kw(self.map_cfg.get("geometric_map")))

    # ----------------------------------------------------------------- timing
    @contextmanager
    def _timed(self, name: str):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.times[name] += (time.perf_counter() - t) * 1e3

    def timing_table(self) -> dict[str, float]:
        """Mean milliseconds per frame for every stage and the total (sub-timings such as
        ``point_map.carve`` are part of their stage and not added again). With ``overlap`` the
        segmentation runs beside registration and the point map, so ``total`` (the sum of the
        stages) is more than the elapsed time; the runner reports the elapsed time separately."""
        n = max(self.n_frames, 1)
        out = {k: v / n for k, v in self.times.items()}
        out["total"] = sum(v for k, v in self.times.items() if "." not in k) / n
        return out

    # -------------------------------------------------------------- the work
    def process(self, frames: Frames) -> list[FrameOutput]:
        """Process ``B`` consecutive frames (in time order) and update the maps."""
        if not isinstance(frames, Frames):
            raise TypeError(f"frames must be Frames, got {type(frames).__name__}")
        if not self.num_threads:
            return self._process(frames)
        old = torch.get_num_threads()
        torch.set_num_threads(self.num_threads)
        try:
            return self._process(frames)
        finally:
            torch.set_num_threads(old)

    def _process(self, frames: Frames) -> list[FrameOutput]:
        B = frames.B
        if self.upstream is not None:
            with self._timed("upstream"):
                frames = frames.with_depth(self.upstream(frames.depth).clamp_min(0))
        if "filters" in self.stages:
            from .filters import filter_depth

            with self._timed("filters"):
                cfg = dict(self.filters_cfg)
                cascade = cfg.pop("cascade", "structured_light")
                frames, _ = filter_depth(frames, cascade=cascade, **cfg)

        # segmentation needs only the filtered frames: start it first (on the worker with overlap)
        seg_idx = [k for k in range(B) if (self.n_frames + k) % self.segment_every == 0] if "segmentation" in self.stages else []
        seg_job = None
        if seg_idx:
            sub = frames[torch.tensor(seg_idx)] if len(seg_idx) < B else frames
            if self.overlap:
                seg_job = self._executor().submit(
                    self._segment_job, sub, torch.is_grad_enabled(), torch.is_inference_mode_enabled()
                )
            else:
                seg_job = _Done(self._segment_job(sub, torch.is_grad_enabled(), torch.is_inference_mode_enabled()))

        # registration of each frame against its predecessor, all pairs of the chunk at once
        rel = [np.eye(4) for _ in range(B)]
        reg_info: list[dict] = [{} for _ in range(B)]
        if "registration" in self.stages:
            from .registration import register

            with self._timed("registration"):
                if self._prev is not None:
                    a = Frames.cat([self._prev, frames[0 : B - 1]]) if B > 1 else self._prev
                    b = frames
                    first = 0
                else:
                    a, b, first = (frames[0 : B - 1], frames[1:B], 1) if B > 1 else (None, None, 1)
                if a is not None:
                    with torch.no_grad():
                        res = register(a.detach(), b.detach(), **self.registration_cfg)
                    T = res.T_ab.detach().cpu().double().numpy()
                    for k in range(T.shape[0]):
                        rel[first + k] = T[k]
                        reg_info[first + k] = {
                            f: (bool(getattr(res, f)[k]) if getattr(res, f).dtype == torch.bool else float(getattr(res, f)[k]))
                            for f in ("converged", "degenerate", "n_corr", "iterations")
                            if hasattr(res, f) and getattr(res, f) is not None
                        }
        outs: list[FrameOutput] = []
        for k in range(B):
            if self.n_frames + k > 0:
                self._T = self._T @ rel[k]
            ts = float(frames.timestamps[k]) if frames.timestamps is not None else float(self.n_frames + k) / 30.0
            outs.append(FrameOutput(index=self.n_frames + k, timestamp=ts, T_wc=self._T.copy(), registration=reg_info[k]))
            self.poses.append(self._T.copy())
            self.timestamps.append(ts)

        if self.point_map is not None:
            with self._timed("point_map"):
                with torch.no_grad():
                    self._update_point_map(frames.detach(), outs)

        if seg_job is not None:
            segs = seg_job.result()  # waits for the worker; re-raises its exception
            for j, k in enumerate(seg_idx):
                outs[k].segmentation = segs[j]
            if self.geometric_map is not None:
                with self._timed("map"):
                    for k in seg_idx:
                        self.geometric_map.insert(
                            outs[k].segmentation.segments,
                            torch.as_tensor(outs[k].T_wc, dtype=torch.float64),
                            timestamp=outs[k].timestamp,
                        )
        if "transfer" in self.stages and self.geometric_map is not None:
            from .maps import encode_changes

            with self._timed("transfer"):
                for o in outs:
                    due = self._last_sent_time is None or o.timestamp - self._last_sent_time >= self.transfer_period - 1e-9
                    if due:
                        blob = encode_changes(self.geometric_map, self._last_sent_version)
                        self._last_sent_version = self.geometric_map.version
                        self._last_sent_time = o.timestamp
                        o.transfer_bytes = len(blob)
                        self.transfer_log.append({"t": o.timestamp, "bytes": len(blob)})
        self.last_frames = frames  # preprocessed batch (keeps the upstream graph in grad mode)
        self._prev = frames[B - 1].detach()
        self.n_frames += B
        return outs

    def _segment_job(self, sub: Frames, grad: bool, inference: bool) -> list:
        """Segment (and refine) ``sub`` under the caller's autograd mode (thread-local)."""
        from .segmentation import segment

        with torch.inference_mode(inference), torch.set_grad_enabled(grad):
            with self._timed("segmentation"):
                segs = segment(sub, **self.segmentation_cfg)
            if "refine" in self.stages:
                from .primitives.refine import refine_primitives

                with self._timed("refine"):
                    segs = refine_primitives(sub, segs, **self.refine_cfg)
        return segs

    def _executor(self):
        if self._worker is None:
            from concurrent.futures import ThreadPoolExecutor

            self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="env3d-segment")
        return self._worker

    def close(self) -> None:
        """Stop the segmentation worker thread (a new one starts on the next :meth:`process`)."""
        if self._worker is not None:
            self._worker.shutdown(wait=True)
            self._worker = None

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_worker"] = None
        return state

    def _update_point_map(self, frames: Frames, outs: list[FrameOutput]) -> None:
        """Carve with every ``carve_every``-th frame (absolute index) and integrate the runs of
        frames between carving frames in one call each: the map operations and their order are
        the same for any batch size (only float64 summation order differs)."""
        pm = self.point_map
        B = frames.B
        T = torch.as_tensor(np.stack([o.T_wc for o in outs]), dtype=torch.float64)
        start = 0
        for k in range(B):
            g = self.n_frames + k
            if self.carve_every and g % self.carve_every == 0:
                if k > start:
                    pm.integrate(frames[start:k], T[start:k])
                    start = k
                if pm.num_voxels:
                    with self._timed("point_map.carve"):
                        pm.carve(frames.depth[k], frames.K[k], T[k])  # dynamic update (A4)
        if B > start:
            pm.integrate(frames[start:B], T[start:B])

    # --------------------------------------------------------------- summary
    def transfer_rate(self) -> float:
        """Mean bytes per second of the differential geometric-map stream."""
        if len(self.transfer_log) < 2:
            return float(sum(x["bytes"] for x in self.transfer_log))
        dt = self.transfer_log[-1]["t"] - self.transfer_log[0]["t"]
        return float(sum(x["bytes"] for x in self.transfer_log[1:]) / max(dt, 1e-9))
