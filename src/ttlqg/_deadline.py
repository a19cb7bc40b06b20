"""The one deadline wait every process uses (``time.monotonic_ns``, common to all processes).

Kept below both :mod:`ttlqg.optics` and :mod:`ttlqg.realtime` so the bench process and
the real-time loops share it without the optics depending on the real-time layer.
"""

from __future__ import annotations

import ctypes
import sys
import time

WAKE_ALLOWANCE_NS = 120_000
"""The spin a real-time wait keeps before a deadline at high rates (ns). A ``SCHED_FIFO``
sleep (or one with a 1 ns timer slack, :func:`fine_timer_slack`) on a 2-core VM came back
20 us late at its median, 38 us at its p99 and 90-100 us at its p99.9 (20 000 sleeps,
``clock_nanosleep``); a spin shorter than that turns one wake-up in a few hundred into a
missed deadline (at 4 kHz an 83 us spin dropped 0.12% of a driver's frames)."""

NAP_NS = 10_000
"""The sleep a real-time wait shorter than its spin margin still takes (ns), so that it blocks.
A shorter sleep has expired before the kernel would switch away, and does not block: at
``SCHED_FIFO`` on a 2-core VM 13% of 8 us sleeps blocked, 98% of 10 us ones."""

NAP_ALLOWANCE_NS = 60_000
"""The shortest stretch before a deadline in which a real-time process naps (ns). A 10 us
nap at ``SCHED_FIFO`` on the same VM took 23 us at its median, 33 us at its p99, 45 us at
its p99.9 and 57 us at its p99.99 (40 000 naps). A process whose every wait is shorter than
its spin margin (a bench at 8 kHz: two deadlines a period, each with 62 us of margin) would
otherwise never block, and a real-time process must: 0.2 s without blocking and the
runaway guard demotes it (``RLIMIT_RTTIME``), 950 ms of each second and the kernel
throttles it for the rest (50 ms stalls, measured)."""


def nap() -> None:
    """Block once, for about :data:`NAP_NS` (more on a VM: :data:`NAP_ALLOWANCE_NS`)."""
    time.sleep(NAP_NS / 1e9)


_PR_SET_TIMERSLACK, _PR_GET_TIMERSLACK = 29, 30


def spin_margin_ns(period_ns: int) -> int:
    """How long before each deadline a real-time process stops sleeping and spins (ns).

    The period's last tenth, at most 1 ms (a loop on time takes a fraction of its CPU), and
    at least :data:`WAKE_ALLOWANCE_NS` or half the period where the tenth is shorter:
    above 1 kHz a tenth of the period (25 us at 4 kHz) is within a sleep's own lateness,
    and half the period leaves the other half asleep, far from the kernel's real-time
    throttling (950 ms of each second). At 100 Hz and 1 kHz the margin is the tenth (1 ms,
    100 us); at 4 kHz 120 us, at 8 kHz 62 us (under a sleep's p99.9: its frames are
    dropped now and then).

    Parameters
    ----------
    period_ns : int
        The frame period, ns.
    """
    tenth = min(period_ns // 10, 1_000_000)
    if period_ns >= 1_000_000:  # 1 kHz and slower: the tenth, as before the faster rates were run
        return tenth
    return max(tenth, min(WAKE_ALLOWANCE_NS, period_ns // 2))


def fine_timer_slack() -> int | None:
    """Give the calling thread a 1 ns timer slack (Linux ``PR_SET_TIMERSLACK``); return the one it had (ns).

    A thread at normal scheduling sleeps 50 us longer than asked by default (the kernel
    gathers its wake-ups): at 4 kHz its sleeps came back 71 us late at their median, 20 us
    with the slack at 1 ns. ``SCHED_FIFO`` threads have none already. None where the call
    is not had (not Linux); restore with :func:`set_timer_slack`.
    """
    previous = _prctl(_PR_GET_TIMERSLACK, 0)
    if previous is None or previous < 0:
        return None
    _prctl(_PR_SET_TIMERSLACK, 1)
    return previous


def set_timer_slack(slack_ns: int | None) -> None:
    """Set the calling thread's timer slack back (:func:`fine_timer_slack`'s return; None does nothing)."""
    if slack_ns is not None:
        _prctl(_PR_SET_TIMERSLACK, max(int(slack_ns), 1))


def _prctl(option: int, value: int) -> int | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(option, ctypes.c_ulong(value), 0, 0, 0))
    except (OSError, AttributeError):  # pragma: no cover - a libc without prctl
        return None


def sleep_then_spin(deadline_ns: int, margin_ns: int) -> int:
    """Sleep until ``margin_ns`` before ``deadline_ns``, spin to it; return the lateness in ns.

    A ``margin_ns`` at least as long as the wait spins all of it.
    """
    remaining = deadline_ns - time.monotonic_ns()
    if remaining > margin_ns:
        time.sleep((remaining - margin_ns) / 1e9)
    while True:
        now = time.monotonic_ns()
        if now >= deadline_ns:
            return now - deadline_ns
