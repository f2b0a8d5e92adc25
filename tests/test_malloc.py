"""The process-wide heap setting of env3d_torch._malloc (applied lazily by segment())."""
from __future__ import annotations

import subprocess
import sys

import pytest

CODE = """
import env3d_torch._malloc as m
print(m._DONE)
print(m.tune_malloc())
print(m.tune_malloc())
"""


def _run(env_extra):
    import os

    env = dict(os.environ)
    env.update(env_extra)
    out = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, env=env, check=True)
    return out.stdout.split()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")
def test_tune_malloc_is_lazy_idempotent_and_can_be_switched_off():
    done0, first, second = _run({"ENV3D_MALLOC_TUNE": "1"})
    assert done0 == "False"  # importing changes nothing
    assert first == second  # idempotent (True with glibc)
    assert _run({"ENV3D_MALLOC_TUNE": "0"})[1:] == ["False", "False"]
