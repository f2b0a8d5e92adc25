"""Threshold tuning from labelled scenes (``env3d tune``).

A seeded random search over the dotted config keys of ``tune.space`` (e.g.
``segmentation.alpha_th``), scored by the Hoover et al. correct-region rate (or the macro F of
segment classes) on labelled scenes: synthetic presets with exact ground truth (``data=synthetic``)
or the SegComp ABW images (``data=abw``). Trial 0 evaluates ``tune.start`` — a deliberately poor
configuration — so the gain of the search is visible. The best configuration is scored again on
held-out scenes that the search never saw.

Writes ``DIR/trials.csv`` (one row per trial: ``trial, score, <params>``), ``DIR/best.yaml``
(a config fragment; use it with ``env3d run extra_config=DIR/best.yaml ...``), ``DIR/result.json``
(tune and held-out scores of the start and the best config) and TensorBoard events in ``DIR/tb``
(score per trial and label overlays of the best trial so far).
"""
from __future__ import annotations

import csv
import json
import pathlib
import time
from dataclasses import dataclass

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from ..viz import label_image

__all__ = ["LabelledScene", "labelled_scenes", "score_config", "run_tune", "sample_params", "surrogate_features"]


@dataclass
class LabelledScene:
    name: str
    frames: object  # Frames with B = 1
    gt_labels: np.ndarray  # (H, W) int64 region ids; ignore_below marks unlabelled pixels
    ignore_below: int
    #: (H, W) int64 labels the surrogate's region graph is built from (``None``: ``gt_labels``). The
    #: synthetic scenes score against the evaluation's regions, whose crease bands are ignored, so
    #: neighbouring regions do not touch there; the graph takes the whole instances (bands included)
    feature_labels: np.ndarray | None = None


def _synthetic_scene(spec: str, H: int, W: int, seed: int) -> LabelledScene:
    from ..data import synthetic as syn
    from ..frames import Frames

    preset, _, view = spec.partition("/")
    scene = syn.make_preset(preset, view=view or "near", seed=seed)
    K = syn.default_K(H, W)
    r = syn.render(scene, K=K, H=H, W=W)
    g = torch.Generator().manual_seed(seed)
    depth = syn.structured_light_noise(r.depth, generator=g, normals=r.normals, points=r.points)
    fr = Frames.from_depth(depth, r.K)
    # Hoover ground truth: the evaluation's regions (gt_regions: visible patches of one instance
    # without the crease bands, >= 150 px at 640x480, scaled with the pixel count) shifted to ids
    # >= 10; the rest (bands, no hit, small patches) is ignored
    reg, _ = syn.gt_regions(r, 0, valid=fr.valid[0, 0], s_min=max(1, round(150 * H * W / (640 * 480))))
    reg = reg.cpu().numpy().astype(np.int64)
    gt = np.where(reg >= 0, reg + 10, 0)
    inst = r.instance[0].cpu().numpy().astype(np.int64)
    return LabelledScene(f"{preset}/{view}", fr, gt, 10, feature_labels=np.where(inst >= 0, inst + 10, 0))


def _abw_scene(path, i: int) -> LabelledScene:
    from ..data.readers import read_abw

    fr, gt = read_abw(path, [i])
    if gt is None:
        raise FileNotFoundError(f"ABW image {i} in {path} has no .gt-seg ground truth")
    return LabelledScene(f"abw{i}", fr, gt[0].numpy().astype(np.int64), 10)


def labelled_scenes(cfg: DictConfig, which: str) -> list[LabelledScene]:
    """The tuning (``which="tune"``) or held-out (``"holdout"``) scenes of the config."""
    data = str(OmegaConf.select(cfg, "data.name", default="synthetic"))
    t = cfg.tune
    if data == "abw":
        idx = t.abw_tune if which == "tune" else t.abw_holdout
        return [_abw_scene(str(cfg.data.path), int(i)) for i in idx]
    if data != "synthetic":
        raise ValueError(f"env3d tune needs labelled scenes: data=synthetic or data=abw, got data={data}")
    specs = t.tune_scenes if which == "tune" else t.holdout_scenes
    base = int(t.seed) * 1000 + (0 if which == "tune" else 500)
    return [_synthetic_scene(str(s), int(t.height), int(t.width), base + k) for k, s in enumerate(specs)]


def sample_params(space: dict, rng: np.random.Generator) -> dict:
    out = {}
    for k, (lo, hi) in space.items():
        if isinstance(lo, int) and isinstance(hi, int) and not isinstance(lo, bool):
            out[k] = int(rng.integers(lo, hi + 1))
        else:
            out[k] = float(rng.uniform(float(lo), float(hi)))
    return out


def _apply(cfg: DictConfig, params: dict) -> DictConfig:
    c = OmegaConf.create(OmegaConf.to_container(cfg, resolve=True))
    OmegaConf.set_struct(c, False)
    for k, v in params.items():
        OmegaConf.update(c, k, v, merge=False)
    return c


def score_config(cfg: DictConfig, scenes: list[LabelledScene], metric: str = "hoover_correct",
                 tolerance: float = 0.8) -> tuple[float, list[np.ndarray]]:
    """Mean score of ``segment(**cfg.segmentation)`` over ``scenes`` and the label images."""
    from ..eval import hoover_compare
    from ..segmentation import segment

    kw = OmegaConf.to_container(cfg.segmentation, resolve=True) if cfg.get("segmentation") is not None else {}
    kw = {k: v for k, v in kw.items() if not str(k).startswith("_")}
    correct = total = 0
    labels = []
    for sc in scenes:
        res = segment(sc.frames, **kw)[0]
        lab = res.labels.detach().cpu().numpy() if torch.is_tensor(res.labels) else np.asarray(res.labels)
        labels.append(lab)
        h = hoover_compare(sc.gt_labels, lab, T=tolerance, ignore_below=sc.ignore_below)
        correct += h["correct"]
        total += h["gt_regions"]
    if metric != "hoover_correct":
        raise ValueError(f"tune.metric: unknown metric {metric!r} (hoover_correct)")
    return (correct / total if total else 0.0), labels


def _writer(out: pathlib.Path):
    try:
        from torch.utils.tensorboard import SummaryWriter

        return SummaryWriter(str(out / "tb"))
    except Exception:  # noqa: BLE001 (TensorBoard is optional)
        return None


def _random_trials(cfg: DictConfig, tune_sc, start: dict, space: dict, writer) -> tuple[list, dict]:
    t = cfg.tune
    rng = np.random.default_rng(int(t.seed))
    rows, best = [], None
    for trial in range(int(t.trials)):
        params = dict(start) if trial == 0 else sample_params(space, rng)
        score, labels = score_config(_apply(cfg, params), tune_sc, str(t.metric), float(t.tolerance))
        rows.append({"trial": trial, "score": score, **params})
        print(f"trial {trial:3d}  score {score:.3f}  " + "  ".join(f"{k.split('.')[-1]}={v:.4g}" for k, v in params.items()))
        if writer is not None:
            writer.add_scalar("tune/score", score, trial)
            for k, v in params.items():
                writer.add_scalar(f"params/{k}", v, trial)
        if best is None or score > best["score"]:
            best = {"trial": trial, "score": score, "params": params}
            if writer is not None and labels:
                writer.add_image("best/labels", label_image(labels[0], seed=3), trial, dataformats="HWC")
    return rows, best


def surrogate_features(cfg: DictConfig, scenes: list[LabelledScene]) -> list:
    """:func:`~env3d_torch.tuning.surrogate.scene_features` of ``scenes`` with the segmenter settings
    of ``cfg.segmentation`` (``cell``, ``sigma_a``, ``sigma_0``, ``jump_k``)."""
    from .surrogate import scene_features

    seg = cfg.get("segmentation") or {}
    kw = {k: float(seg[k]) for k in ("sigma_a", "sigma_0", "jump_k") if k in seg}
    if "cell" in seg:
        kw["cell"] = int(seg["cell"])
    return [scene_features(sc.frames, sc.gt_labels if sc.feature_labels is None else sc.feature_labels, sc.ignore_below, **kw)
            for sc in scenes]


def _surrogate_trials(cfg: DictConfig, tune_sc, start: dict, space: dict, writer) -> tuple[list, dict]:
    """``tune.method=surrogate``: gradient ascent on the soft Hoover score, then the hard segmenter
    scores the start and ``tune.surrogate.checkpoints`` points of the trajectory (the trials)."""
    from .surrogate import tune_surrogate

    t = cfg.tune
    so = OmegaConf.to_container(t.surrogate, resolve=True) if t.get("surrogate") is not None else {}
    feats = surrogate_features(cfg, tune_sc)
    km = cfg.segmentation.get("k_merge") if cfg.get("segmentation") is not None else None
    labels_of: dict = {}

    def hard(params):
        score, labels = score_config(_apply(cfg, params), tune_sc, str(t.metric), float(t.tolerance))
        labels_of[id(params)] = labels
        return score

    s0, lab0 = score_config(_apply(cfg, start), tune_sc, str(t.metric), float(t.tolerance))
    res = tune_surrogate(feats, start, space, hard_score=hard, k_merge=None if km is None else float(km),
                         steps=int(so.get("steps", 120)), lr=float(so.get("lr", 0.15)),
                         temperature=float(so.get("temperature", 3.0)),
                         final_temperature=float(so.get("final_temperature", 0.5)),
                         checkpoints=int(so.get("checkpoints", 4)))
    if writer is not None:
        for h in res["history"]:
            writer.add_scalar("surrogate/soft_score", h["soft_score"], h["step"])
    rows = [{"trial": 0, "score": s0, "soft_score": res["soft_start"], "step": 0, **start}]
    best = {"trial": 0, "score": s0, "params": dict(start)}
    print(f"trial   0  score {s0:.3f}  soft {res['soft_start']:.3g}  (start)")
    for k, cp in enumerate(res["checkpoints"], 1):
        rows.append({"trial": k, "score": cp["score"], "soft_score": cp["soft_score"], "step": cp["step"], **cp["params"]})
        print(f"trial {k:3d}  score {cp['score']:.3f}  soft {cp['soft_score']:.3f}  step {cp['step']}  "
              + "  ".join(f"{kk.split('.')[-1]}={v:.4g}" for kk, v in cp["params"].items()))
        if writer is not None:
            writer.add_scalar("tune/score", cp["score"], k)
        if cp["score"] > best["score"]:
            best = {"trial": k, "score": cp["score"], "params": cp["params"]}
            labels = labels_of.get(id(cp["params"]))
            if writer is not None and labels:
                writer.add_image("best/labels", label_image(labels[0], seed=3), k, dataformats="HWC")
    return rows, best


def run_tune(cfg: DictConfig) -> dict:
    """Run the search described by ``cfg.tune``; writes the output folder ``cfg.out``.

    ``tune.method``: ``random`` (seeded random search, ``tune.trials`` trials) or ``surrogate``
    (gradient ascent on the differentiable soft score of :mod:`env3d_torch.tuning.surrogate`,
    settings in ``tune.surrogate``; its checkpoints are the trials)."""
    t = cfg.tune
    n = int(t.trials)
    if n < 1:
        raise ValueError(f"tune.trials must be >= 1, got {n}")
    method = str(t.get("method", "random"))
    if method not in ("random", "surrogate"):
        raise ValueError(f"tune.method must be 'random' or 'surrogate', got {method!r}")
    out = pathlib.Path(str(cfg.out))
    out.mkdir(parents=True, exist_ok=True)
    space = OmegaConf.to_container(t.space, resolve=True)
    start = OmegaConf.to_container(t.start, resolve=True)
    tune_sc = labelled_scenes(cfg, "tune")
    writer = _writer(out)
    t0 = time.perf_counter()
    if method == "random":
        rows, best = _random_trials(cfg, tune_sc, start, space, writer)
    else:
        rows, best = _surrogate_trials(cfg, tune_sc, start, space, writer)
    seconds = time.perf_counter() - t0
    with open(out / "trials.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0].keys()))
        w.writeheader()
        w.writerows(rows)
    frag: dict = {}
    for k, v in best["params"].items():
        node = frag
        parts = k.split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = v
    (out / "best.yaml").write_text(
        "# written by `env3d tune`; use: env3d run extra_config=" + str(out / "best.yaml") + " ...\n"
        + OmegaConf.to_yaml(OmegaConf.create(frag))
    )
    hold = labelled_scenes(cfg, "holdout")
    hold_start, _ = score_config(_apply(cfg, start), hold, str(t.metric), float(t.tolerance))
    hold_best, _ = score_config(_apply(cfg, best["params"]), hold, str(t.metric), float(t.tolerance))
    result = {
        "metric": str(t.metric),
        "method": method,
        "trials": len(rows),
        "tune_score_start": rows[0]["score"],
        "tune_score_best": best["score"],
        "holdout_score_start": hold_start,
        "holdout_score_best": hold_best,
        "best_trial": best["trial"],
        "best_params": best["params"],
        "seconds": seconds,
    }
    (out / "result.json").write_text(json.dumps(result, indent=2))
    if writer is not None:
        writer.add_scalar("holdout/start", hold_start, 0)
        writer.add_scalar("holdout/best", hold_best, 0)
        writer.close()
    print(f"tune: start {rows[0]['score']:.3f} -> best {best['score']:.3f} (trial {best['trial']}); "
          f"held-out {hold_start:.3f} -> {hold_best:.3f}; wrote {out / 'best.yaml'}")
    return result
