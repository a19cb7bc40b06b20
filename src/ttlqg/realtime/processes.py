"""The real-time run's partner processes: the disturbance writer, stopping them, naming a death, signals."""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
import time
from collections.abc import Iterator
from enum import IntEnum

import numpy as np
from numpy.typing import NDArray

from .._lifetime import die_with_parent
from .._priority import request_realtime
from ..optics.shared import SharedMemoryOptics
from .clock import wait_until

__all__ = ["WriterWord"]  # and helpers of ttlqg.realtime.experiment


class WriterWord(IntEnum):
    """The disturbance writer's two control words, after its block's per-frame write times."""

    READY = 0
    """Set by the writer once attached."""
    START = 1
    """Exposure start (ns) of frame 0, set by the control loop when the run starts."""
    PRIORITY = 2
    """The writer's ``SCHED_FIFO`` priority once ready (0: normal scheduling)."""


def _death(name: str, exitcode: int | None, frames_done: int) -> str:
    """Why a run ended when one of its processes is gone, in one line."""
    reason = f"the {name} process died (exit code {exitcode})"
    if frames_done == 0:
        # The usual cause: a script without a main guard. Spawned processes import it, and
        # multiprocessing refuses to start a process while the script is being imported.
        reason += (
            " before the first frame; a script that starts real-time runs must start them under"
            " `if __name__ == '__main__':` (the processes are spawned and import the script)"
        )
    return reason


def _stop_process(process: multiprocessing.process.BaseProcess) -> None:
    if process.is_alive():
        process.terminate()
    process.join(timeout=2.0)


@contextlib.contextmanager
def _signals_to_flag() -> Iterator[dict]:
    """SIGINT and SIGTERM set a flag the loop reads (only in the main thread)."""
    flag: dict = {"signal": None}

    def handler(number: int, _frame: object) -> None:
        flag["signal"] = signal.Signals(number).name

    previous = {}
    try:
        for number in (signal.SIGINT, signal.SIGTERM):
            previous[number] = signal.signal(number, handler)
    except ValueError:  # not the main thread: no handlers, the loop still ends safely
        previous = {}
    try:
        yield flag
    finally:
        for number, old in previous.items():
            signal.signal(number, old)


def _disturbance_main(
    name: str,
    modes: tuple[str, ...],
    max_command: float,
    values: NDArray,
    fs: float,
    times_name: str,
    lead: int,
    priority: int | None = None,
) -> None:
    """The disturbance writer: frame k's value just before its exposure start on the common clock.

    Its block holds the write time of every frame, then the control words of
    :class:`WriterWord`: its ready flag (set here once attached), the exposure start of
    frame 0 (set by the control loop after the ready barrier) and the priority it got.
    ``priority``: its ``SCHED_FIFO`` priority where permitted
    (:func:`ttlqg._priority.request_realtime`), said in its :attr:`WriterWord.PRIORITY`.
    """
    from multiprocessing import shared_memory


    die_with_parent()  # never left writing to a loop that is gone
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the control process decides when to stop
    optics = SharedMemoryOptics(name, modes, max_command)
    block = shared_memory.SharedMemory(name=times_name)
    n = values.shape[0]
    words = np.ndarray((n + len(WriterWord),), dtype=np.int64, buffer=block.buf)
    arrival, control = words[:n], words[n:]
    period = round(1e9 / fs)
    command = np.zeros(len(modes))
    try:
        grant, _ = request_realtime(priority)  # the process ends with its frames: nothing to restore
        control[WriterWord.PRIORITY] = grant.priority if grant.granted else 0
        control[WriterWord.READY] = 1
        while not control[WriterWord.START]:
            time.sleep(0.001)
        start_ns = int(control[WriterWord.START])
        for k in range(n):
            # A helper never spins for long: on two cores only the control loop may;
            # it sleeps only, early enough (lead) to absorb its overshoot.
            wait_until(start_ns + k * period - lead, "sleep-spin", margin_ns=0)
            command[:2] = values[k]
            optics.set_dm("disturbance", command)
            arrival[k] = time.monotonic_ns()
    finally:
        del arrival, control, words
        block.close()
        optics.close()
