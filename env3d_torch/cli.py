"""Command-line interface ``env3d`` (a hydra app).

Usage::

    env3d demo [overrides...]                 # synthetic kitchen sweep through every stage
    env3d run data=tum data.path=PATH [data.depth_scale=5000 data.intrinsics=[fx,fy,cx,cy]
              data.max_frames=N] out=DIR       # a TUM-layout sequence
    env3d tune data=synthetic tune.trials=N out=DIR   # threshold search on labelled scenes
    env3d show-config [overrides...]          # print the composed config

Overrides are hydra overrides of ``configs/config.yaml`` (one group per stage).
``extra_config=PATH`` merges a YAML (e.g. ``DIR/best.yaml`` written by ``env3d tune``) on top.
"""
from __future__ import annotations

import pathlib
import sys

from omegaconf import DictConfig, OmegaConf

COMMANDS = ("demo", "run", "tune", "show-config")


def config_dir() -> pathlib.Path:
    """The ``configs/`` folder (repository checkout or installed package data)."""
    here = pathlib.Path(__file__).resolve().parent
    for cand in (here.parent / "configs", here / "configs"):
        if (cand / "config.yaml").is_file():
            return cand
    raise FileNotFoundError("configs/config.yaml not found next to the env3d_torch package")


def load_config(overrides: list[str] | None = None) -> DictConfig:
    """Compose the hydra config with ``overrides`` and merge ``extra_config`` if given."""
    from hydra import compose, initialize_config_dir

    overrides = list(overrides or [])
    with initialize_config_dir(config_dir=str(config_dir()), version_base=None):
        cfg = compose(config_name="config", overrides=overrides)
    extra = cfg.get("extra_config")
    if extra:
        p = pathlib.Path(str(extra))
        if not p.is_file():
            raise FileNotFoundError(f"extra_config: no such file {p}")
        OmegaConf.set_struct(cfg, False)
        cfg = OmegaConf.merge(cfg, OmegaConf.load(p))
        # dotted command-line overrides (``segmentation.alpha_th=0.5``) still win over the file
        dotted = [o for o in overrides if "=" in o and "." in o.split("=", 1)[0] and o[0] not in "+~"]
        if dotted:
            cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(dotted))
    return cfg


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(__doc__)
        return 0
    cmd, overrides = argv[0], argv[1:]
    if cmd not in COMMANDS:
        print(f"env3d: unknown command {cmd!r}; one of {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    if cmd == "demo" and not any(o.startswith("data=") for o in overrides):
        overrides = ["data=synthetic"] + overrides
    if cmd == "demo" and not any(o.startswith("out=") for o in overrides):
        overrides = overrides + ["out=outputs/demo"]
    try:
        cfg = load_config(overrides)
    except Exception as e:  # hydra override errors are user errors
        print(f"env3d: bad configuration: {e}", file=sys.stderr)
        return 2
    if cmd == "show-config":
        print(OmegaConf.to_yaml(cfg))
        return 0
    if cmd == "tune":
        from .tuning.tune import run_tune

        run_tune(cfg)
        return 0
    from .runner import run_sequence

    summary = run_sequence(cfg)
    print(f"env3d {cmd}: {summary.get('n_frames', 0)} frames, {summary.get('ms_per_frame', 0):.1f} ms/frame -> {cfg.out}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
