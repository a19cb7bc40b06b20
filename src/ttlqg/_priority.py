"""Real-time scheduling for the real-time processes, where the operating system permits it.

Every trusted real-time controller (CACAO, DARC, MagAO-X) runs its loop threads at a
real-time priority with memory locked: a process of normal priority shares its CPU with
whatever else runs there (one busy process beside a spinning probe cost it 2.0 s of 4 in
gaps over 0.5 ms; at ``SCHED_FIFO`` priority 50, 0.22 s). :func:`request_realtime` asks
for ``SCHED_FIFO`` at a priority and locks the process's memory (``mlockall``) where it
may (root, ``CAP_SYS_NICE``, a non-zero ``RLIMIT_RTPRIO``) and otherwise leaves the
process as it is and says why, in a :class:`PriorityGrant` the run's metadata keeps.

A process at a real-time priority that never sleeps takes its CPU from everything of normal
priority, the shell included. What guards against that here, in order:

1. the waits sleep most of the period and spin only its end (:mod:`ttlqg._deadline`), so
   a loop on time uses a fraction of its CPU;
2. ``RLIMIT_RTTIME``: a process that runs for :data:`RUNAWAY_S` at a real-time priority
   without sleeping once (a loop that overruns every frame and never waits) gets
   ``SIGXCPU``, whose handler here puts it back to normal scheduling
   (:func:`demoted`) and lets it go on;
3. the kernel's own real-time throttling (``/proc/sys/kernel/sched_rt_runtime_us``, 950 ms
   of each second by default); where that is switched off, the hard ``RLIMIT_RTTIME``
   (:data:`RUNAWAY_S` + 1 s) ends a process whose handler could not run.

Only the calling thread is raised (Linux schedules threads): a worker thread or a helper
process started afterwards keeps normal priority unless it asks itself.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ._deadline import fine_timer_slack, set_timer_slack
from .errors import ParameterError

__all__ = ["PriorityGrant", "request_realtime", "demoted", "check_priority", "DEFAULT_PRIORITY", "RUNAWAY_S"]

DEFAULT_PRIORITY = 50
"""The ``SCHED_FIFO`` priority (1-99) real-time runs ask for: the middle of the range, where the
kernel's threaded interrupt handlers also run by default; a lab that wants its loop above them
(or below a camera driver's thread) chooses another."""

RUNAWAY_S = 0.2
"""Seconds a real-time process may run without sleeping before it is put back to normal
scheduling (``RLIMIT_RTTIME``'s soft limit): 20 periods at 100 Hz, far beyond any frame's work."""

_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4  # <sys/mman.h>
_THROTTLE = Path("/proc/sys/kernel/sched_rt_runtime_us")

_demoted: dict[str, Any] = {"demoted": False}


@dataclass(frozen=True)
class PriorityGrant:
    """What a process asked of the scheduler and what it got.

    Attributes
    ----------
    requested : int or None
        The ``SCHED_FIFO`` priority asked for; None when real-time priority was not asked.
    policy : str
        The scheduling policy the process runs with: ``"SCHED_FIFO"`` when granted,
        otherwise the one it kept (``"SCHED_OTHER"``).
    priority : int
        Its real-time priority (0 under normal scheduling).
    memory_locked : bool
        Whether its pages are locked in memory (``mlockall``).
    reason : str
        Why real-time priority or locked memory was not had (empty when both were, or when
        neither was asked).
    guard : str
        What keeps a loop that overruns from starving the machine (module docstring).
    """

    requested: int | None
    policy: str
    priority: int
    memory_locked: bool
    reason: str
    guard: str

    @property
    def granted(self) -> bool:
        """True when the process runs at the real-time priority it asked for."""
        return self.requested is not None and self.policy == "SCHED_FIFO"

    def describe(self) -> str:
        """One line for a person: what the process runs with, and why not more."""
        if self.requested is None:
            return "normal scheduling (real-time priority not requested)"
        if self.granted:
            locked = "memory locked" if self.memory_locked else f"memory not locked: {self.reason}"
            return f"SCHED_FIFO priority {self.priority}, {locked}"
        return f"normal scheduling: {self.reason}"

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types (the run's metadata)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PriorityGrant:
        """Rebuild from :meth:`to_dict`."""
        return cls(**{name: data[name] for name in cls.__dataclass_fields__})


def check_priority(value: Any, name: str) -> int | None:
    """``value`` as a ``SCHED_FIFO`` priority (an integer 1-99) or None; ParameterError naming ``name`` if not."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 99:
        raise ParameterError(f"{name} must be a SCHED_FIFO priority, an integer in 1..99, or None; got {value!r}")
    return value


def _throttle_us() -> int | None:
    """The kernel's real-time runtime per period (us), -1 when switched off, None when unknown."""
    try:
        return int(_THROTTLE.read_text().strip())
    except (OSError, ValueError):
        return None


def _why_not_permitted(error: OSError) -> str:
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    return (
        f"SCHED_FIFO refused ({error.strerror}): it needs root, CAP_SYS_NICE or RLIMIT_RTPRIO "
        f"(here {soft}; raise it in /etc/security/limits.conf, e.g. '@realtime - rtprio 60')"
    )


def _lock_memory() -> str:
    """Lock this process's pages; return why not ('' when locked)."""
    libc = ctypes.CDLL(None, use_errno=True)
    # MCL_ONFAULT: lock the pages in use and those touched later, without faulting in every
    # mapping now (MCL_CURRENT alone took a ttlqg process from 100 MB resident to 330 MB:
    # thread stacks and reserved arenas it never uses).
    for flags in (_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT, _MCL_CURRENT | _MCL_FUTURE):
        if libc.mlockall(flags) == 0:
            return ""
        code = ctypes.get_errno()
        if code != 22:  # EINVAL: a kernel before 4.4 without MCL_ONFAULT; try without
            break
    import resource

    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    return f"mlockall refused ({os.strerror(code)}; RLIMIT_MEMLOCK {soft} bytes)"


def _locked_bytes() -> int:
    """This process's locked memory (``VmLck``, bytes; 0 when unknown)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmLck:"):
                return 1024 * int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return 0


def _on_sigxcpu(_number: int, _frame: object) -> None:
    """``RLIMIT_RTTIME``'s soft limit: this thread ran too long without sleeping; back to normal."""
    with contextlib.suppress(OSError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    _demoted["demoted"] = True


def demoted() -> bool:
    """True when this process was put back to normal scheduling by the runaway guard (module docstring)."""
    return bool(_demoted["demoted"])


def request_realtime(
    priority: int | None, *, lock_memory: bool = True, runaway_s: float = RUNAWAY_S
) -> tuple[PriorityGrant, Callable[[], None]]:
    """Run the calling thread at ``SCHED_FIFO`` ``priority`` and lock memory, where permitted.

    Whatever the priority (None included), the thread's timer slack goes to 1 ns
    (:func:`ttlqg._deadline.fine_timer_slack`: a thread at normal scheduling would sleep
    50 us past each deadline), and back with the rest on ``restore``.

    Parameters
    ----------
    priority : int or None
        ``SCHED_FIFO`` priority, 1-99; None asks for nothing (the grant says so).
    lock_memory : bool, optional
        Also lock the process's memory (``mlockall``), default True.
    runaway_s : float, optional
        Seconds without sleeping after which the guard puts the thread back to normal
        scheduling (:data:`RUNAWAY_S`).

    Returns
    -------
    grant : PriorityGrant
        What was asked and what was had, with the reason for anything refused.
    restore : callable
        Puts the thread's scheduling, its limits, the signal handler and the memory lock
        back as they were; call it when the real-time part ends.

    Raises
    ------
    ParameterError
        ``priority`` outside 1-99 or ``runaway_s`` not positive.
    """
    grant, restore = _request_fifo(priority, lock_memory=lock_memory, runaway_s=runaway_s)
    slack = fine_timer_slack()

    def restore_all() -> None:
        restore()
        set_timer_slack(slack)

    return grant, restore_all


def _request_fifo(
    priority: int | None, *, lock_memory: bool, runaway_s: float
) -> tuple[PriorityGrant, Callable[[], None]]:
    """:func:`request_realtime` but for the timer slack."""
    guard = (
        f"waits sleep all but the end of each period; {runaway_s:g} s without a sleep puts a process back to "
        "normal scheduling (RLIMIT_RTTIME, SIGXCPU)"
    )
    if check_priority(priority, "priority") is None:
        return PriorityGrant(None, "SCHED_OTHER", 0, False, "", ""), lambda: None
    if not runaway_s > 0:
        raise ParameterError(f"runaway_s must be > 0 seconds, got {runaway_s!r}")
    if not sys.platform.startswith("linux"):
        return PriorityGrant(priority, "SCHED_OTHER", 0, False, f"real-time priority is for Linux ({sys.platform})",
                             ""), lambda: None  # fmt: skip
    import resource

    throttle = _throttle_us()
    if threading.current_thread() is not threading.main_thread() and throttle == -1:
        # No handler for the guard's SIGXCPU off the main thread, and no kernel throttling behind it.
        reason = "not the main thread, and the kernel's real-time throttling is off: nothing would guard a runaway"
        return PriorityGrant(priority, "SCHED_OTHER", 0, False, reason, ""), lambda: None
    previous_policy = os.sched_getscheduler(0)
    previous_param = os.sched_getparam(0)
    previous_limit = resource.getrlimit(resource.RLIMIT_RTTIME)
    previous_handler = None
    reasons: list[str] = []
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as error:
        return PriorityGrant(priority, "SCHED_OTHER", 0, False, _why_not_permitted(error), ""), lambda: None
    _demoted["demoted"] = False
    soft_us = round(runaway_s * 1e6)
    if threading.current_thread() is threading.main_thread():
        previous_handler = signal.signal(signal.SIGXCPU, _on_sigxcpu)
        hard_us = soft_us + 1_000_000 if throttle == -1 else previous_limit[1]
        with contextlib.suppress(ValueError, OSError):
            resource.setrlimit(resource.RLIMIT_RTTIME, (soft_us, hard_us))
    else:
        guard = "waits sleep all but the end of each period; the kernel's real-time throttling (950 ms of each s)"
    locked_before = _locked_bytes() > 0
    locked = False
    if lock_memory:
        why = _lock_memory()
        locked = not why
        if why:
            reasons.append(why)
    elif not locked_before:
        reasons.append("memory locking not requested")

    def restore() -> None:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, previous_policy, previous_param)
        with contextlib.suppress(ValueError, OSError):
            resource.setrlimit(resource.RLIMIT_RTTIME, previous_limit)
        if previous_handler is not None:
            signal.signal(signal.SIGXCPU, previous_handler)
        if locked and not locked_before:
            ctypes.CDLL(None, use_errno=True).munlockall()

    grant = PriorityGrant(priority, "SCHED_FIFO", priority, locked or locked_before, "; ".join(reasons), guard)
    return grant, restore
