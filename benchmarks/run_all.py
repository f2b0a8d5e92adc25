"""Run every benchmark script in this folder (each prints a table and writes benchmarks/results/*.json)."""
import pathlib
import subprocess
import sys

here = pathlib.Path(__file__).parent
fails = 0
for script in sorted(here.glob("bench_*.py")):
    print(f"== {script.name}", flush=True)
    fails += subprocess.call([sys.executable, str(script)]) != 0
sys.exit(fails)
