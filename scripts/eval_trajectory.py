"""Score an estimated TUM trajectory file against ground truth (TUM-style association, ATE, RPE per
pair and per second, the source's e_rel / e_abs).

Usage: .venv/bin/python scripts/eval_trajectory.py GT.txt EST.txt [--max-difference 0.02] [--offset 0]
       [--scale] [--json OUT.json]
e.g.   .venv/bin/python scripts/eval_trajectory.py ../shared/data/tum_fr1_rpy/groundtruth.txt outputs/run/trajectory.txt
"""
from __future__ import annotations

import argparse
import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from env3d_torch.eval import evaluate_tum_files  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("gt")
    ap.add_argument("est")
    ap.add_argument("--max-difference", type=float, default=0.02, help="association tolerance, s")
    ap.add_argument("--offset", type=float, default=0.0, help="time offset added to the GT stamps, s")
    ap.add_argument("--scale", action="store_true", help="similarity (scale) alignment for the ATE")
    ap.add_argument("--json", default=None, help="write the figures to this JSON file")
    A = ap.parse_args()
    r = evaluate_tum_files(A.gt, A.est, A.max_difference, A.offset, with_scale=A.scale)
    for k, v in r.items():
        unit = "" if k.endswith("pairs") else ("deg" if "deg" in k else "m")
        print(f"{k:30s} {v:12.6g} {unit}")
    if A.json:
        pathlib.Path(A.json).write_text(json.dumps(r, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
