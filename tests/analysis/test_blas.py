"""one_blas_thread: one BLAS thread inside the block, the old counts restored after."""

from __future__ import annotations

import pytest

from analysis.blas import blas_threads, one_blas_thread


def test_one_thread_inside_and_restored_after() -> None:
    before = blas_threads()
    assert before, "numpy's BLAS was not found"
    with one_blas_thread():
        assert blas_threads() == [1] * len(before)
    assert blas_threads() == before


def test_restored_when_the_block_fails() -> None:
    before = blas_threads()
    with pytest.raises(RuntimeError), one_blas_thread():
        raise RuntimeError("fit failed")
    assert blas_threads() == before
