"""The one deadline wait every process uses (``time.monotonic_ns``, common to all processes).

Kept below both :mod:`ttlqg.optics` and :mod:`ttlqg.realtime` so the bench process and
the real-time loops share it without the optics depending on the real-time layer.
"""

from __future__ import annotations

import time

WAKE_ALLOWANCE_NS = 100_000
"""The spin a real-time wait keeps before a deadline at high rates (ns): a ``SCHED_FIFO``
sleep on a 2-core VM came back 10-20 us late at its p99 and up to 100 us now and then, so
a spin shorter than this turns a wake-up's lateness into a missed deadline."""


def spin_margin_ns(period_ns: int) -> int:
    """How long before each deadline a real-time process stops sleeping and spins (ns).

    The period's last tenth, at most 1 ms (a loop on time takes a fraction of its CPU), and
    at least :data:`WAKE_ALLOWANCE_NS` or a third of the period where the tenth is shorter:
    above 1 kHz a tenth of the period (25 us at 4 kHz) is within a sleep's own lateness.
    At 100 Hz and 1 kHz the margin is the tenth (1 ms, 100 us).

    Parameters
    ----------
    period_ns : int
        The frame period, ns.
    """
    tenth = min(period_ns // 10, 1_000_000)
    return max(tenth, min(WAKE_ALLOWANCE_NS, period_ns // 3))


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
