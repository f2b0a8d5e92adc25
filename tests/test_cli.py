"""The `env3d` CLI and the Pipeline on tiny synthetic data."""
import json

import numpy as np
import pytest
import torch

from env3d_torch.cli import load_config, main


def test_show_config_and_overrides(capsys):
    assert main(["show-config", "segmentation.s_min=77", "out=/tmp/x"]) == 0
    txt = capsys.readouterr().out
    assert "s_min: 77" in txt and "out: /tmp/x" in txt


def test_unknown_command_and_bad_override(capsys):
    assert main(["frobnicate"]) == 2
    assert main(["run", "nosuchgroup=foo"]) == 2


def test_extra_config_merge(tmp_path):
    p = tmp_path / "best.yaml"
    p.write_text("segmentation:\n  s_min: 123\n")
    cfg = load_config([f"extra_config={p}"])
    assert cfg.segmentation.s_min == 123
    cfg = load_config([f"extra_config={p}", "segmentation.s_min=5"])
    assert cfg.segmentation.s_min == 5
    with pytest.raises(FileNotFoundError):
        load_config([f"extra_config={tmp_path / 'missing.yaml'}"])


def test_demo_tiny(tmp_path):
    out = tmp_path / "demo"
    rc = main(["demo", "data.n_frames=6", "data.height=96", "data.width=128", "pipeline.batch_size=3",
               "pipeline.save_images=1", f"out={out}"])
    assert rc == 0
    for name in ("config.yaml", "trajectory.txt", "point_map.ply", "geometric_map.json", "geometric_map.bin", "summary.json"):
        assert (out / name).is_file(), name
    s = json.loads((out / "summary.json").read_text())
    assert s["n_frames"] == 6 and s["ms_per_frame"] > 0
    for stage in ("filters", "registration", "point_map", "segmentation", "map"):
        assert stage in s["stages_ms_per_frame"], stage
    traj = np.loadtxt(out / "trajectory.txt")
    assert traj.shape == (6, 8)
    # trajectory close to the synthetic ground truth (pan/tilt sweep, exact start pose)
    assert s["ate_m"]["max"] < 0.05
    assert list(out.glob("labels_*.png")) and list(out.glob("normals_*.png"))


def test_pipeline_rejects_bad_stage():
    from env3d_torch import Pipeline

    with pytest.raises(ValueError, match="stages"):
        Pipeline(stages=["filters", "teleport"])
    with pytest.raises(TypeError, match="frames"):
        Pipeline(stages=["filters"]).process(torch.zeros(1, 1, 4, 4))
