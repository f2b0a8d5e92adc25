"""The numba cache of the segmentation kernels is keyed by all kernel files together
(env3d_torch/segmentation/_numba_cache.py)."""
from __future__ import annotations

import os
import pathlib
import re
import subprocess
import sys
import textwrap

import pytest

from env3d_torch.segmentation import _numba_cache as nc
from env3d_torch.segmentation import rings as rk

SEG = pathlib.Path(rk.__file__).resolve().parent


def test_files_stamp_changes_with_any_file(tmp_path):
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("x = 1\n")
    b.write_text("y = 1\n")
    s0 = nc.files_stamp([str(a), str(b)])
    assert nc.files_stamp([str(b), str(a)]) == s0  # the order of the list does not matter
    b.write_text("y = 2\n")
    s1 = nc.files_stamp([str(a), str(b)])
    assert s1 != s0
    b.write_text("y = 1\n")
    assert nc.files_stamp([str(a), str(b)]) == s0  # the contents decide, not the time stamps


def test_every_file_with_kernels_is_registered():
    """A module of the folder that compiles functions (``jit_all``) must be in KERNEL_FILES, else
    its kernels keep numba's per-file key and a helper change elsewhere leaves them stale."""
    uses = {p.name for p in SEG.glob("*.py") if re.search(r"\bjit_all\(", p.read_text()) or "_njit(" in p.read_text()}
    assert uses <= set(rk.KERNEL_FILES), sorted(uses - set(rk.KERNEL_FILES))
    assert all((SEG / n).exists() for n in rk.KERNEL_FILES)


def test_kernels_use_the_joint_key():
    if not rk.available():
        pytest.skip("numba not importable")
    from env3d_torch.segmentation import connectivity, describe, fits_jit, layers

    stamp = nc.files_stamp([str(SEG / n) for n in rk.KERNEL_FILES])
    for f in (rk._rings_kernel, rk._add_point, fits_jit._largest_set_kernel, layers._decide_kernel, describe._segment_moments_kernel,
              connectivity._uf_pieces_kernel):
        loc = f._cache._impl.locator
        assert getattr(type(loc), "_env3d", False), type(loc).__name__
        assert loc.get_source_stamp() == stamp


_HELPER = """
import numba

@numba.njit(cache=True)
def helper(x):
    return x + {inc}
"""
_KERNEL = """
import numba
from helper_mod import helper

@numba.njit(cache=True)
def kernel(x):
    return helper(x)
"""
_MAIN = """
import sys
sys.path.insert(0, {folder!r})
from env3d_torch.segmentation import _numba_cache
assert _numba_cache.install({folder!r}, ("helper_mod.py", "kernel_mod.py"))
from kernel_mod import kernel
print(kernel(1))
"""


def test_a_helper_change_in_another_file_recompiles_its_caller(tmp_path):
    """With numba's per-file key, a cached kernel would keep the old helper compiled in; with the
    joint key, the next process compiles it again and sees the new helper."""
    pytest.importorskip("numba")
    (tmp_path / "kernel_mod.py").write_text(_KERNEL)
    main = tmp_path / "main.py"
    main.write_text(textwrap.dedent(_MAIN.format(folder=str(tmp_path))))
    env = dict(os.environ, PYTHONPATH=str(pathlib.Path(rk.__file__).resolve().parents[2]))
    env.pop("NUMBA_CACHE_DIR", None)
    out = []
    for inc in (1, 2):
        (tmp_path / "helper_mod.py").write_text(_HELPER.format(inc=inc))
        r = subprocess.run([sys.executable, str(main)], capture_output=True, text=True, env=env, timeout=300)
        assert r.returncode == 0, r.stderr
        out.append(int(r.stdout.strip().splitlines()[-1]))
    assert out == [2, 3]
    assert any(p.suffix == ".nbi" for p in (tmp_path / "__pycache__").iterdir())  # the cache was written and used
