"""A helper process never outlives the process that started it.

The real-time run's partners (the bench process, the disturbance writer, the self-tuning
design worker) spin or hold shared memory: left behind by a parent killed outright
(``kill -9``), one kept a CPU at 100% for minutes. Each calls :func:`die_with_parent`
first: on Linux the kernel then sends it SIGTERM the moment its parent dies
(``prctl(PR_SET_PDEATHSIG)``); a parent gone before the call is caught by its pid.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import signal

__all__ = ["die_with_parent"]

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def die_with_parent() -> None:
    """Make this process end (SIGTERM) when the process that started it ends; exit now if it has."""
    parent = multiprocessing.parent_process()
    expected = parent.pid if parent is not None else None
    with contextlib.suppress(OSError, AttributeError, TypeError):  # not Linux: the pid check below only
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    if expected is not None and os.getppid() != expected:  # the parent died before the request took hold
        os._exit(1)
