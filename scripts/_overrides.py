"""The ``--set KEY=VALUE`` option of the segmentation scripts: ``segment()`` keyword overrides."""
from __future__ import annotations

import argparse

__all__ = ["add_set_argument", "parse_sets"]


def add_set_argument(ap: argparse.ArgumentParser, help: str = "a segment() keyword, e.g. --set mode=planes (repeatable)") -> None:
    """Adds the repeatable ``--set KEY=VALUE`` option to ``ap``."""
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=help)


def parse_sets(items) -> dict:
    """``["k=v", ...]`` -> ``{k: v}``, each value read as YAML (``3`` an int, ``0.5`` a float,
    ``false`` a bool, ``planes`` a string)."""
    import yaml

    out = {}
    for kv in items:
        k, sep, v = kv.partition("=")
        if not sep or not k:
            raise SystemExit(f"--set expects KEY=VALUE, got {kv!r}")
        out[k] = yaml.safe_load(v)
    return out
