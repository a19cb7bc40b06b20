"""One thread per core, ours: BLAS single-threaded while ttlqg runs its own threads.

The heavy fits (the validated predictor's ridge grid, the identification's axes) are
many independent factorisations of a few hundred unknowns. Left to OpenBLAS, each uses
every core, and two Python threads each asking for every core oversubscribe the
machine; on a machine that shares its CPUs with other work OpenBLAS's waiting threads
make it far worse. Measured on a 2-core VM with two other processes running (16
Cholesky factorisations of 1024 unknowns): 3.7 s with OpenBLAS's two threads, 1.6 s
with one, 1.5 s with one each in two Python threads
(``python benchmarks/bench_identify.py`` prints the same comparison for the floor).

:func:`own_threads` sets BLAS to one thread for its block and says how many threads
of its own the caller may run instead: as many as BLAS was allowed when the outermost
block began (so a process that limited BLAS to one thread, like the self-tuning worker,
stays on one core), at most the CPUs the process may run on. Blocks nest, in one
thread or several: the inner ones inherit the outer one's width. The BLAS limit is process-wide (that is how
OpenBLAS is built): another thread of the caller's that uses BLAS meanwhile runs on
one thread too.

:func:`map_in_own_threads` runs independent calls on it, as many at once as the width
allows (the one pattern every caller uses).
"""

from __future__ import annotations

import functools
import os
import threading
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import Any, ParamSpec, TypeVar

__all__ = ["own_threads", "in_own_threads", "map_in_own_threads"]

_P = ParamSpec("_P")
_R = TypeVar("_R")
_T = TypeVar("_T")

# The limit is process-wide, so the blocks are counted process-wide: the first sets it,
# the last restores it, whichever threads they run in (two identifications in two threads
# must not restore each other's limit in the wrong order).
_LOCK = threading.Lock()
_depth = 0
_width = 1
_limiter: Any = None


@contextmanager
def own_threads() -> Iterator[int]:
    """BLAS on one thread inside the block; yields how many threads the caller may run.

    Yields
    ------
    int
        At least 1: the BLAS thread count when the outermost block began, capped by the
        CPUs this process may run on.
    """
    global _depth, _width, _limiter
    with _LOCK:
        if _depth == 0:
            from threadpoolctl import threadpool_info, threadpool_limits  # a real-time process need not load it

            if hasattr(os, "sched_getaffinity"):
                cpus = len(os.sched_getaffinity(0))
            else:
                cpus = os.cpu_count() or 1
            allowed = [library["num_threads"] for library in threadpool_info() if library.get("user_api") == "blas"]
            _width = max(1, min([cpus, *allowed]))
            _take_blas_control()
            _limiter = threadpool_limits(limits=1, user_api="blas")
        _depth += 1
        width = _width
    try:
        yield width
    finally:
        with _LOCK:
            _depth -= 1
            if _depth == 0:
                _take_blas_control()  # the last block may end in another thread than the first began
                _limiter.restore_original_limits()
                _limiter = None
                _take_blas_control()  # and leave it to whoever sets a limit next


def _take_blas_control() -> None:
    """Let the calling thread change OpenBLAS's limit, whichever thread changed it last.

    Recent threadpoolctl (3.8 here) lets one thread at a time change OpenBLAS's process-wide limit:
    the first to set it, while it lives; the others' calls do nothing, silently. So a
    block restored in another thread than the one that began it left BLAS on one thread
    for good, and a block begun in a worker after the main thread had set a limit ran
    BLAS on every core. Between our blocks no thread of ours holds the limit, so taking
    control (and giving it up after the restore) is safe; older threadpoolctl has no
    such rule and nothing to take.
    """
    import threadpoolctl

    controller = getattr(threadpoolctl, "OpenBLASController", None)
    clear = getattr(controller, "clear_controlling_thread", None)
    if clear is not None:
        clear(force=True)


def in_own_threads(function: Callable[_P, _R]) -> Callable[_P, _R]:
    """Decorator: the function runs inside :func:`own_threads` (its helpers then see the width)."""

    @functools.wraps(function)
    def wrapper(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        with own_threads():
            return function(*args, **kwargs)

    return wrapper


def map_in_own_threads(function: Callable[[_T], _R], items: Iterable[_T]) -> list[_R]:
    """``[function(item) for item in items]``, as many at once as :func:`own_threads` allows.

    In order; one after another in the caller's thread when the width is 1 (or there is
    one item). Worth it where ``function`` spends its time outside the GIL (LAPACK,
    scipy's filters). An exception in any call is raised here.
    """
    items = list(items)
    with own_threads() as width:
        workers = min(len(items), width)
        if workers <= 1:
            return [function(item) for item in items]
        with ThreadPoolExecutor(max_workers=workers) as pool:
            return list(pool.map(function, items))

