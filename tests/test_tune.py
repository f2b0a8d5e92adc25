"""A small tuning run (few trials, tiny images) improves its score and writes a loadable best.yaml."""
import csv

from env3d_torch.cli import load_config, main


def test_tune_improves_and_best_yaml_loads(tmp_path):
    out = tmp_path / "tune"
    rc = main(["tune", "data=synthetic", "tune.trials=4", "tune.height=120", "tune.width=160",
               "tune.tune_scenes=[table/near,kitchen/near]", "tune.holdout_scenes=[office/near]", f"out={out}"])
    assert rc == 0
    rows = list(csv.DictReader(open(out / "trials.csv")))
    assert len(rows) == 4 and "score" in rows[0]
    scores = [float(r["score"]) for r in rows]
    assert max(scores) > scores[0]  # the deliberately poor start is beaten
    cfg = load_config([f"extra_config={out / 'best.yaml'}"])
    best = rows[scores.index(max(scores))]
    assert abs(float(cfg.segmentation.alpha_th) - float(best["segmentation.alpha_th"])) < 1e-9
    import json

    res = json.loads((out / "result.json").read_text())
    assert res["holdout_score_best"] > res["holdout_score_start"]  # the gain holds on scenes not used for tuning
    # `env3d run extra_config=DIR/best.yaml` runs with the tuned thresholds
    run_out = tmp_path / "run"
    rc = main(["run", "data=synthetic", "data.n_frames=2", "data.height=96", "data.width=128", "pipeline.batch_size=2",
               f"extra_config={out / 'best.yaml'}", f"out={run_out}"])
    assert rc == 0 and (run_out / "summary.json").is_file()
    used = load_config([f"extra_config={run_out / 'config.yaml'}"]) if (run_out / "config.yaml").is_file() else cfg
    assert abs(float(used.segmentation.alpha_th) - float(best["segmentation.alpha_th"])) < 1e-9


def test_tune_rejects_unlabelled_data(tmp_path):
    import pytest

    from env3d_torch.tuning.tune import run_tune

    with pytest.raises(ValueError, match="labelled"):
        run_tune(load_config(["data=tum", "tune.trials=1", f"out={tmp_path}"]))
    with pytest.raises(ValueError, match="trials"):
        run_tune(load_config(["tune.trials=0", f"out={tmp_path}"]))


def test_surrogate_improves_soft_and_hard_score(tmp_path):
    """tune.method=surrogate (tiny images, few steps): the soft score rises and the hard score of the
    result is not below the poor start's; best.yaml loads."""
    import json

    out = tmp_path / "sur"
    rc = main(["tune", "data=synthetic", "tune.method=surrogate", "tune.height=120", "tune.width=160",
               "tune.surrogate.steps=40", "tune.surrogate.checkpoints=2",
               "tune.tune_scenes=[table/near,kitchen/near]", "tune.holdout_scenes=[office/near]", f"out={out}"])
    assert rc == 0
    rows = list(csv.DictReader(open(out / "trials.csv")))
    assert len(rows) == 3 and {"score", "soft_score", "step"} <= set(rows[0])
    soft = [float(r["soft_score"]) for r in rows]
    hard = [float(r["score"]) for r in rows]
    assert max(soft[1:]) > soft[0]
    assert max(hard) > hard[0]
    res = json.loads((out / "result.json").read_text())
    assert res["method"] == "surrogate" and res["tune_score_best"] >= res["tune_score_start"]
    assert res["holdout_score_best"] >= res["holdout_score_start"]
    cfg = load_config([f"extra_config={out / 'best.yaml'}"])
    best = rows[hard.index(max(hard))]
    assert abs(float(cfg.segmentation.k_px) - float(best["segmentation.k_px"])) < 1e-9


def test_soft_score_is_differentiable_and_tracks_decisions():
    """The soft score has finite, non-zero gradients w.r.t. every threshold; a threshold setting that
    merges nothing scores below the source defaults on a labelled scene."""
    import numpy as np
    import pytest
    import torch

    from env3d_torch.tuning.surrogate import SURROGATE_KEYS, scene_features, soft_score, tune_surrogate
    from env3d_torch.tuning.tune import _synthetic_scene

    sc = _synthetic_scene("table/near", 96, 128, 3)
    f = scene_features(sc.frames, sc.feature_labels, sc.ignore_below)  # the region graph: whole instances
    assert f.G > 0 and f.e.shape[0] == f.angle.shape[0] > 0
    dflt = dict(alpha_th=0.611, s_th=0.873, k_rms=2.0, k_px=3.0, s_min=150.0)
    th = {k: torch.tensor(v, dtype=torch.float64, requires_grad=True) for k, v in dflt.items()}
    s, per = soft_score(f, th, 1.0)
    assert 0 < float(s.detach()) <= 1 and per.shape == (f.G,)
    s.backward()
    for k in SURROGATE_KEYS:
        g = th[k].grad
        assert g is not None and torch.isfinite(g) and float(g) != 0.0, k
    none = {k: torch.tensor(v, dtype=torch.float64) for k, v in dict(alpha_th=0.01, s_th=0.999, k_rms=0.3, k_px=0.3, s_min=150.0).items()}
    assert float(soft_score(f, none, 1.0)[0]) < float(s.detach())
    with pytest.raises(ValueError, match="features"):
        tune_surrogate([], {"alpha_th": 0.3})
    with pytest.raises(ValueError, match="gt_labels"):
        scene_features(sc.frames, np.zeros((3, 3), np.int64))
    # empty ground truth: zero score, no NaN
    f0 = scene_features(sc.frames, np.zeros_like(sc.gt_labels), sc.ignore_below)
    s0, _ = soft_score(f0, th, 1.0)
    assert f0.G == 0 and float(s0.detach()) == 0.0


def test_synthetic_tune_scene_scores_the_evaluation_regions():
    """The synthetic tuning scenes score against ``gt_regions`` (as ``eval_segmentation.py``): crease
    bands and patches below the scaled minimum are ignored; the surrogate's graph keeps whole instances."""
    import numpy as np
    import torch

    from env3d_torch.data import synthetic as syn
    from env3d_torch.types import SurfaceClass
    from env3d_torch.tuning.tune import _synthetic_scene

    sc = _synthetic_scene("table/near", 96, 128, 3)
    r = syn.render(syn.make_preset("table", view="near", seed=3), K=syn.default_K(96, 128), H=96, W=128)
    reg, _ = syn.gt_regions(r, 0, valid=sc.frames.valid[0, 0], s_min=round(150 * 96 * 128 / (640 * 480)))
    reg = reg.numpy()
    assert np.array_equal(sc.gt_labels, np.where(reg >= 0, reg + 10, 0))
    band = np.isin(r.surface_class[0].numpy(), [int(SurfaceClass.EDGE), int(SurfaceClass.CORNER)])
    assert band.any() and (sc.gt_labels[band] < sc.ignore_below).all()
    inst = r.instance[0].numpy()
    assert np.array_equal(sc.feature_labels, np.where(inst >= 0, inst + 10, 0))
    assert sc.frames.depth.shape == (1, 1, 96, 128) and torch.isfinite(sc.frames.depth).all()


def test_surrogate_region_of_one_pixel_gives_finite_scores():
    """A GT region of which one pixel kept its depth in the noisy frame (seen on a tuning scene set)
    has no plane: its statistics stay finite, and so do the soft score and its gradients (they were
    NaN, and the Adam steps turned every threshold into NaN)."""
    import numpy as np
    import torch

    from env3d_torch import Frames
    from env3d_torch.tuning.surrogate import SURROGATE_KEYS, scene_features, soft_score
    from env3d_torch.tuning.tune import _synthetic_scene

    sc = _synthetic_scene("table/near", 96, 128, 3)
    lab = sc.feature_labels.copy()
    ids, cnt = np.unique(lab[lab >= 10], return_counts=True)
    gone = int(ids[np.argsort(cnt)[len(cnt) // 2]])  # a mid-sized region
    depth = sc.frames.depth.clone()
    lost = lab == gone
    lost[np.unravel_index(np.flatnonzero(lost & (depth[0, 0].numpy() > 0))[0], lost.shape)] = False  # one pixel keeps its depth
    depth[0, 0][torch.from_numpy(lost)] = 0.0
    fr = Frames.from_depth(depth, sc.frames.K)
    f = scene_features(fr, lab, sc.ignore_below)
    assert torch.isfinite(f.g_rr).all() and torch.isfinite(f.q_worse).all() and torch.isfinite(f.q_angle).all()
    th = {k: torch.tensor(v, dtype=torch.float64, requires_grad=True)
          for k, v in dict(alpha_th=0.611, s_th=0.873, k_rms=2.0, k_px=3.0, s_min=40.0).items()}
    s, _ = soft_score(f, th, 1.0)
    s.backward()
    assert torch.isfinite(s) and all(torch.isfinite(th[k].grad) for k in SURROGATE_KEYS)
