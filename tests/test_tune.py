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
    assert (out / "result.json").is_file()


def test_tune_rejects_unlabelled_data(tmp_path):
    import pytest

    from env3d_torch.tuning.tune import run_tune

    with pytest.raises(ValueError, match="labelled"):
        run_tune(load_config(["data=tum", "tune.trials=1", f"out={tmp_path}"]))
    with pytest.raises(ValueError, match="trials"):
        run_tune(load_config(["tune.trials=0", f"out={tmp_path}"]))
