"""numba's on-disk cache keyed by all kernel files together, not by each kernel's own file.

numba (``cache=True``) keys a compiled function by the content hash of the file that defines it.
A compiled function includes the helpers it calls from other files: after a change of
``rings._add_point`` alone, the cached kernels of ``layers.py`` and ``fits_jit.py`` that call it
would load with the old helper compiled in (their own files are unchanged) and give other results
than the source says, with no warning. Here every function defined in one of the registered kernel
files gets a source stamp that is the hash of *all* of them: a change of any kernel file compiles
every kernel once more. Where the cache lives (``NUMBA_CACHE_DIR``, the ``__pycache__`` next to
the file, the user-wide folder) stays numba's choice.

:func:`install` adds, for each of numba's own source-file cache locators, a subclass that claims
only the functions of the registered files and returns their joint stamp; other libraries'
functions keep numba's locators. It extends numba's list ``CacheImpl._locator_classes``; where that
is missing (another numba layout), nothing changes and the per-file keys stay.
"""
from __future__ import annotations

import hashlib
import os

__all__ = ["install", "files_stamp"]

_STAMP: dict[str, bytes] = {}  # registered file (absolute path) -> the joint stamp of its group


def files_stamp(paths) -> bytes:
    """SHA-256 over the base names and contents of the files ``paths`` (sorted by name)."""
    h = hashlib.sha256()
    for p in sorted(paths, key=os.path.basename):
        h.update(os.path.basename(p).encode())
        with open(p, "rb") as f:
            h.update(hashlib.sha256(f.read()).digest())
    return h.digest()


def _package_locator(base):
    """A subclass of numba's locator ``base`` for the functions of the registered files."""

    class _Locator(base):
        _env3d = True

        def get_source_stamp(self):
            return _STAMP[os.path.abspath(self._py_file)]

        @classmethod
        def from_function(cls, py_func, py_file):
            if os.path.abspath(py_file) not in _STAMP:
                return None
            return super().from_function(py_func, py_file)

    _Locator.__name__ = _Locator.__qualname__ = f"Env3dGroup{base.__name__}"
    return _Locator


def install(folder: str, names) -> bool:
    """Key the numba cache of every function defined in the files ``names`` of ``folder`` by
    :func:`files_stamp` of all of them (call before those functions are decorated with
    ``cache=True``). Returns whether numba's locator list was found (False: per-file keys stay)."""
    try:
        from numba.core import caching
    except Exception:  # pragma: no cover - no numba
        return False
    impl = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl", None)  # numba >= 0.60 / older
    mixin = getattr(caching, "_SourceFileBackedLocatorMixin", None)
    classes = getattr(impl, "_locator_classes", None)
    if mixin is None or not isinstance(classes, list):  # pragma: no cover - another numba layout
        return False
    paths = [os.path.join(os.path.abspath(folder), n) for n in names]
    stamp = files_stamp(paths)
    for p in paths:
        _STAMP[p] = stamp
    if not any(getattr(c, "_env3d", False) for c in classes):
        ours = [_package_locator(b) for b in classes if isinstance(b, type) and issubclass(b, mixin)]
        classes[:0] = ours  # tried first, in numba's order; they claim only the registered files
    return True
