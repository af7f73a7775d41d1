"""Run small dense linear algebra on one BLAS thread."""

from __future__ import annotations

import ctypes
import importlib.util
from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache
from pathlib import Path
from typing import Any

#: Thread-count setters and getters of the OpenBLAS builds numpy and scipy wheels ship.
_SYMBOLS: tuple[tuple[str, str], ...] = (
    ("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
    ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
    ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
    ("openblas_set_num_threads", "openblas_get_num_threads"),
)


@cache
def _openblas() -> tuple[tuple[Any, Any], ...]:
    """Return (set, get) thread-count functions of every OpenBLAS numpy and scipy bundle."""
    found = []
    for package in ("numpy", "scipy"):
        spec = importlib.util.find_spec(package)
        if spec is None or spec.origin is None:
            continue
        libs = Path(spec.origin).parent.parent / f"{package}.libs"
        for path in sorted(libs.glob("lib*openblas*.so*")):
            try:
                lib = ctypes.CDLL(str(path))
            except OSError:
                continue
            for setter, getter in _SYMBOLS:
                if hasattr(lib, setter) and hasattr(lib, getter):
                    set_fn, get_fn = getattr(lib, setter), getattr(lib, getter)
                    set_fn.argtypes, set_fn.restype = [ctypes.c_int], None
                    get_fn.argtypes, get_fn.restype = [], ctypes.c_int
                    found.append((set_fn, get_fn))
                    break
    return tuple(found)


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """Limit OpenBLAS to one thread inside the block, then restore its thread counts."""
    # MixedLM multiplies many ~100x100 matrices; a second BLAS thread only adds
    # hand-over and spin-wait costs, which grow sharply when the cores are busy.
    libraries = _openblas()
    previous = [get() for _set, get in libraries]
    for set_threads, _get in libraries:
        set_threads(1)
    try:
        yield
    finally:
        for (set_threads, _get), count in zip(libraries, previous, strict=True):
            set_threads(count)


def blas_threads() -> list[int]:
    """Return the current thread count of each OpenBLAS found (empty if none)."""
    return [get() for _set, get in _openblas()]
