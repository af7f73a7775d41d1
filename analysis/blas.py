"""Run small dense linear algebra on one BLAS thread."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy  # noqa: F401  # loads the BLAS threadpoolctl must see
from threadpoolctl import threadpool_info, threadpool_limits


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """Limit BLAS to one thread inside the block, then restore its thread counts."""
    # MixedLM multiplies many small matrices, where a second BLAS thread only adds
    # hand-over and spin-wait time (bench/utility_fit.py measures it against BLAS's default).
    with threadpool_limits(limits=1, user_api="blas"):
        yield


def blas_threads() -> list[int]:
    """Return the current thread count of each BLAS library loaded (empty if none)."""
    return [int(info["num_threads"]) for info in threadpool_info()
            if info.get("user_api") == "blas"]
