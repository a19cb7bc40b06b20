"""ttlqg._threads: BLAS on one thread while ttlqg runs its own, and the fits that use it."""

from __future__ import annotations

import threading

import numpy as np
import pytest
import scipy.linalg  # noqa: F401  (loads the BLAS the limits act on)
from threadpoolctl import threadpool_info, threadpool_limits

import ttlqg as tt
from ttlqg._threads import map_in_own_threads, own_threads


def _blas_threads() -> list[int]:
    return [library["num_threads"] for library in threadpool_info() if library["user_api"] == "blas"]


def test_blocks_nest_and_restore_the_callers_limit():
    before = _blas_threads()
    with own_threads() as width:
        assert width >= 1 and all(n == 1 for n in _blas_threads())
        with own_threads() as inner:
            assert inner == width  # the outer block's width, not the limit it set
        assert all(n == 1 for n in _blas_threads())
    assert _blas_threads() == before


def test_a_caller_that_limited_blas_keeps_its_one_core():
    with threadpool_limits(1), own_threads() as width:
        assert width == 1


def test_blocks_in_several_threads_restore_once_the_last_ends():
    """The first block begins in one thread and the last ends in another, the first still alive.

    threadpoolctl lets only the thread that set the limit change it while that thread
    lives: without taking control, the restore in the second thread did nothing.
    """
    before = _blas_threads()
    first_in, second_in, first_out, second_out = (threading.Event() for _ in range(4))
    seen: dict[str, list[int]] = {}

    def first() -> None:
        with own_threads():
            first_in.set()
            second_in.wait()
            seen["first"] = _blas_threads()
        first_out.set()
        second_out.wait()  # alive while the other thread ends the last block

    def second() -> None:
        first_in.wait()
        with own_threads():
            second_in.set()
            first_out.wait()
            seen["second, alone"] = _blas_threads()
        seen["after"] = _blas_threads()
        second_out.set()

    workers = [threading.Thread(target=first), threading.Thread(target=second)]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join()
    assert seen["first"] == seen["second, alone"] == [1] * len(before)
    assert seen["after"] == before
    assert _blas_threads() == before


def test_a_block_in_a_worker_limits_blas_after_the_main_thread_set_a_limit():
    before = _blas_threads()
    with own_threads():  # the main thread sets (and restores) a limit first, and stays alive
        pass
    seen: list[list[int]] = []

    def work() -> None:
        with own_threads():
            seen.append(_blas_threads())

    worker = threading.Thread(target=work)
    worker.start()
    worker.join()
    assert seen == [[1] * len(before)]
    assert _blas_threads() == before


def test_a_validated_fit_in_threads_equals_the_sequential_one():
    """The ridge grid's solves spread over threads give the predictor solved one after another, bit for bit."""
    rng = np.random.default_rng(4)
    t = np.arange(6000)
    data = np.column_stack([np.sin(0.3 * t) + 0.1 * rng.standard_normal(t.size), rng.standard_normal(t.size)])
    data[:, 1] += 0.5 * np.roll(data[:, 0], 3)
    with threadpool_limits(1):  # width 1: sequential
        sequential = tt.prediction.fit_ar_predictors(data, (1, 2))
    threaded = tt.prediction.fit_ar_predictors(data, (1, 2))
    for a, b in zip(sequential, threaded, strict=True):
        assert a.order == b.order
        np.testing.assert_array_equal(a.coefficients, b.coefficients)
        np.testing.assert_array_equal(a.training_variance, b.training_variance)


def test_map_in_own_threads_keeps_the_order_and_raises_what_a_call_raises():
    items = list(range(40))
    assert map_in_own_threads(lambda i: i * i, items) == [i * i for i in items]
    with threadpool_limits(1):  # width 1: every call in the caller's thread
        callers = map_in_own_threads(lambda _: threading.get_ident(), items)
    assert set(callers) == {threading.get_ident()}

    def fails_on_seven(i: int) -> int:
        if i == 7:
            raise ValueError("seven")
        return i

    with pytest.raises(ValueError, match="seven"):
        map_in_own_threads(fails_on_seven, items)

