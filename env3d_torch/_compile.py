"""Guarded ``torch.compile`` (inductor) fast paths.

A fast path is an optional, no-grad re-implementation of an eager kernel. :func:`call_compiled`
runs it through ``torch.compile`` and returns ``None`` whenever the compiled path is not
available, so the caller falls back to its eager code:

* compilation is disabled with the environment variable ``ENV3D_COMPILE=0`` (read at every call);
* any exception while compiling or running (no C++ compiler, an unsupported op, a backend bug)
  disables that kernel for the rest of the process with one ``RuntimeWarning``;
* every kernel is compiled once per ``key`` (the caller puts the shapes, dtype, device and the
  Python constants it specialises on into the key); ``torch.compile``'s own guards re-check the
  inputs on each call.

The compiled graphs are cached in memory for the process, and inductor's on-disk cache
(``/tmp/torchinductor_$USER``) makes a later process start in a second or two instead of the
10-60 s of a cold compile. The autograd paths never come here: graphs and gradcheck stay eager.
"""
from __future__ import annotations

import os
import warnings
from typing import Any, Callable, Hashable

__all__ = ["compile_enabled", "call_compiled", "min_pixels"]

_CACHE: dict[Hashable, Any] = {}
_FAILED: set[str] = set()
_SEEN: dict[Hashable, int] = {}

#: frames smaller than this many pixels use the eager code (compiling costs seconds; small frames
#: are cheap anyway and the tests use many small shapes). Override: ``ENV3D_COMPILE_MIN_PIXELS``.
MIN_PIXELS = 100_000


def compile_enabled() -> bool:
    """``False`` when ``ENV3D_COMPILE`` is ``0``/``false``/``no``/``off``, or torch has no compile."""
    v = os.environ.get("ENV3D_COMPILE", "1").strip().lower()
    if v in ("0", "false", "no", "off"):
        return False
    import torch

    return hasattr(torch, "compile")


def min_pixels() -> int:
    """Smallest frame (pixels) that uses a compiled fast path (env ``ENV3D_COMPILE_MIN_PIXELS``)."""
    try:
        return int(os.environ.get("ENV3D_COMPILE_MIN_PIXELS", MIN_PIXELS))
    except ValueError:
        return MIN_PIXELS


def call_compiled(name: str, key: Hashable, fn: Callable, *args, dynamic: bool = False,
                  options: dict | None = None, after: int = 1, **kwargs):
    """Run ``torch.compile(fn)(*args, **kwargs)``, or return ``None`` if that is not possible.

    Args:
        name: kernel name (a failure disables every key of this name).
        key: cache key (shapes, dtypes, devices, constants).
        fn: the function to compile (pure tensor code, no autograd needed).
        dynamic: passed to ``torch.compile``.
        options: inductor options passed to ``torch.compile``.
        after: tiering: return ``None`` (the caller runs its eager code) for the first
            ``after - 1`` calls with this ``(name, key)`` in the process, compile on the
            ``after``-th. A kernel that saves milliseconds per call is not worth the seconds of a
            first compile for one or two frames; a run of frames gets it from its ``after``-th frame.
    """
    if name in _FAILED or not compile_enabled():
        return None
    import torch

    full = (name, key)
    if after > 1 and full not in _CACHE:
        n = _SEEN.get(full, 0) + 1
        _SEEN[full] = n
        if n < after:
            return None
    try:
        f = _CACHE.get(full)
        if f is None:
            f = torch.compile(fn, dynamic=dynamic, fullgraph=True, options=options)
            _CACHE[full] = f
        with torch.no_grad():
            return f(*args, **kwargs)
    except Exception as e:  # any compile/runtime failure: eager from now on
        _FAILED.add(name)
        _CACHE.pop(full, None)
        warnings.warn(f"env3d_torch: compiled kernel {name!r} unavailable ({type(e).__name__}: {e}); "
                      "using the eager implementation", RuntimeWarning, stacklevel=2)
        return None
