"""A control law slower than a frame, run beside the loop: the loop applies the latest command and never waits.

:class:`Asynchronous` keeps the schedule of :class:`ttlqg.MultiRateLaw` (the law steps on
the mean of every ``r`` frames, its command written ``q`` frames after the slow frame's last
measurement and held), but the law's step runs in a worker: at the end of each slow frame
the loop hands the mean over and goes on; at the apply frame it takes the command if it
is there. A command that is not there yet is *late*: the held command stays, and the late
one is written at the first frame it is there (used late, not dropped), and counted
(:attr:`Asynchronous.late`, :attr:`Asynchronous.lateness`).

The worker is a process (default) or a thread. A thread shares the interpreter: a law
whose compute holds the GIL (pure Python: a prototype) takes it from the loop for up to the
switch interval (5 ms) at a time, and a worker thread preempted while it holds the GIL
stalls a loop that has its CPU; numpy, BLAS and sleeping release it. A process has its own
interpreter, at the cost of a pipe per step and of a core. Measured on the 2-core VM
(``benchmarks/bench_asynchronous.py``, the simulated bench at 100 Hz in real time, a law of
25 ms a step): with the law computing in pure Python, the thread worker's run dropped
671 of 2000 frames (the loop's waits and pick-ups late: the GIL), the process worker's 3;
with the law sleeping (releasing the GIL) both held (6 and 3 drops), the thread returning
more commands on time (8 late against 149: the pipe and the process's wake-up on a loaded
second core). The process is the default; the thread suits a law that releases the GIL.
"""

from __future__ import annotations

import collections
import math
import multiprocessing
import queue
import select
import threading
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import _validation as check
from ..controllers import Controller
from ..disturbance import DisturbanceModel
from ..errors import ParameterError, TtlqgError
from ..multirate import MultiRateLaw, law_command, multirate_lqg

__all__ = ["Asynchronous", "WorkerError", "measure_compute"]

WORKERS = ("thread", "process")


class WorkerError(TtlqgError, RuntimeError):
    """The worker of an :class:`Asynchronous` law ended (a process that died, a pipe closed)."""


def measure_compute(law: Controller, *, n_steps: int = 200, seed: int = 0) -> dict[str, float]:
    """The law's step time on random measurements, after a warm-up: median, p99 and max, seconds.

    Parameters
    ----------
    law : Controller
        The law (reset afterwards).
    n_steps : int, optional
        Steps timed. Default 200.
    seed : int, optional
        Seed of the measurements.
    """
    n = check.count(n_steps, "n_steps", minimum=5)
    rng = np.random.default_rng(seed)
    ys = rng.standard_normal((n + 5, law.n_measurements)) * 1e-3
    law.reset()
    for y in ys[:5]:
        law.step(y)
    times = np.empty(n)
    for i, y in enumerate(ys[5:]):
        started = time.perf_counter()
        law.step(y)
        times[i] = time.perf_counter() - started
    law.reset()
    return {"median": float(np.median(times)), "p99": float(np.percentile(times, 99)), "max": float(times.max())}


def _serve(law: Controller, inbox: Any, send: Any) -> None:
    """The worker's loop: step the law on each slow frame's mean, in order; ``None`` ends it, ``"reset"`` resets."""
    while True:
        item = inbox()
        if item is None:
            return
        if item == "ping":
            send(("pong", None, 0.0))
            continue
        if isinstance(item, str):
            law.reset()
            continue
        index, mean = item
        started = time.perf_counter()
        command = np.array(law_command(law, mean), dtype=float)
        send((index, command, time.perf_counter() - started))


def _process_main(law: Controller, connection: Any) -> None:  # pragma: no cover - runs in the child
    _serve(law, connection.recv, connection.send)


class Asynchronous(MultiRateLaw):
    """The schedule of :class:`ttlqg.MultiRateLaw` with the law in a worker (module docstring).

    Parameters
    ----------
    law : Controller
        The slow law, designed for the slow rate and the slow design delay (:meth:`for_model`).
    frames_per_step : int
        ``r``.
    latency_frames : int
        ``q`` (``<= r``): the design's compute latency, frames.
    worker : {"thread", "process"}, optional
        Where the law runs. Default ``"process"`` (measured: module docstring).
    name : str, optional
        Label.

    Attributes
    ----------
    late : int
        Commands written after their frame (each counted once, when written).
    lateness : collections.Counter
        Frames late -> how many commands.
    compute_seconds : list of float
        The law's step time in the worker, per slow frame.
    """

    KIND = "asynchronous"

    def __init__(
        self, law: Controller, frames_per_step: int, latency_frames: int, *, worker: str = "process",
        name: str | None = None,
    ):  # fmt: skip
        super().__init__(law, frames_per_step, latency_frames, name=name)
        if worker not in WORKERS:
            raise ParameterError(f"worker must be one of {list(WORKERS)}, got {worker!r:.40}")
        self.worker = worker
        self.late = 0
        self.lateness: collections.Counter[int] = collections.Counter()
        self.compute_seconds: list[float] = []
        self._results: collections.deque = collections.deque()
        self._ready: dict[int, NDArray] = {}
        self._due: collections.deque = collections.deque()  # (slow frame, the frame it is due at)
        self._frame = 0
        self._started = False
        self._thread: threading.Thread | None = None
        self._inbox: queue.SimpleQueue | None = None
        self._process: Any = None
        self._connection: Any = None
        self._poller: Any = None
        self._answered = False
        # Started now: a spawned interpreter takes a second or two to import ttlqg, better
        # spent while the bench comes up than in the loop's first frames.
        self._start()

    @classmethod
    def for_model(
        cls,
        model: DisturbanceModel,
        loop_delay: float,
        compute_seconds: float,
        *,
        slow_law: Any = None,
        worker: str = "process",
    ) -> Asynchronous:
        """The LQG for a law needing ``compute_seconds`` per step: ``q = r = ceil(compute x fs)``, designed for it.

        Parameters
        ----------
        model : DisturbanceModel
            The model at the loop's rate.
        loop_delay : float
            The loop's own delay, frames.
        compute_seconds : float
            The law's step time to design for (for example :func:`measure_compute`'s p99).
        slow_law : callable, optional
            ``slow_law(law) -> Controller``: what runs in the worker instead of the designed
            LQG (for example the LQG inside a heavier prototype); its commands must be the LQG's.
        worker : {"thread", "process"}, optional
            Where the law runs.
        """
        seconds = check.positive(compute_seconds, "compute_seconds")
        r = max(1, math.ceil(seconds * model.fs - 1e-9))
        design = multirate_lqg(model, loop_delay, r, r)
        law = design.law if slow_law is None else slow_law(design.law)
        return cls(law, r, r, worker=worker, name=f"{design.law.name}, asynchronous ({r} frames a step)")

    # -- the worker ----------------------------------------------------------------------------

    def _start(self) -> None:
        if self.worker == "thread":
            self._inbox = queue.SimpleQueue()
            inbox = self._inbox
            self._thread = threading.Thread(target=_serve, args=(self.law, inbox.get, self._results.append),
                                            name="ttlqg-asynchronous-law", daemon=True)  # fmt: skip
            self._thread.start()
        else:
            context = multiprocessing.get_context("spawn")
            here, there = context.Pipe()
            self._connection = here
            self._process = context.Process(target=_process_main, args=(self.law, there), daemon=True,
                                            name="ttlqg-asynchronous-law")  # fmt: skip
            self._process.start()
            there.close()
            # One poll object on the pipe, made once: Connection.poll builds a selector per call
            # (about 150 us each here), a registered select.poll answers in microseconds.
            self._poller = None
            if hasattr(select, "poll"):
                self._poller = select.poll()
                self._poller.register(here.fileno(), select.POLLIN)
        self._started = True

    def _submit(self, item: Any) -> None:
        if not self._started:  # a copy before its reset (the loop's warm-up twin): no worker, nothing computed
            return
        if self.worker == "thread":
            self._inbox.put(item)
            return
        try:
            self._connection.send(item)
        except (BrokenPipeError, OSError) as error:
            code = self._process.exitcode if self._process is not None else None
            raise WorkerError(f"the worker process of {self.name!r} ended (exit code {code}): {error}") from None

    def _collect(self) -> None:
        """Take every result the worker has finished (never waits)."""
        if self.worker == "process" and self._started:
            try:
                while self._pipe_ready():
                    self._results.append(self._connection.recv())
            except (EOFError, OSError) as error:
                code = self._process.exitcode if self._process is not None else None
                raise WorkerError(f"the worker process of {self.name!r} ended (exit code {code}): {error}") from None
        while self._results:
            index, command, seconds = self._results.popleft()
            if index == "pong":
                self._answered = True
                continue
            self._ready[index] = command
            self.compute_seconds.append(seconds)

    def wait_ready(self, timeout: float = 30.0) -> bool:
        """Wait until the worker answers (a process imports ttlqg first); True when it did within ``timeout`` s."""
        self._answered = False
        try:
            self._submit("ping")
        except WorkerError:
            return False
        deadline = time.monotonic() + check.positive(timeout, "timeout")
        while time.monotonic() < deadline:
            try:
                self._collect()
            except WorkerError:
                return False
            if self._answered:
                return True
            if self._process is not None and not self._process.is_alive():
                return False
            time.sleep(0.005)
        return False

    def inline(self) -> MultiRateLaw:
        """The same law and schedule computed inline (what an offline run uses: there the law is always in time)."""
        return MultiRateLaw(self.law, self.frames_per_step, self.latency_frames, name=f"{self.name} (inline)")

    @property
    def outstanding(self) -> int:
        """Commands due and not yet back from the worker."""
        return len(self._due)

    def _pipe_ready(self) -> bool:
        """Whether the worker process has sent something (never waits)."""
        if self._poller is not None:
            return bool(self._poller.poll(0))
        return self._connection.poll(0)

    def close(self, *, wait: bool = False) -> None:
        """Stop the worker (also when the object is collected).

        A thread ends after the steps handed to it (``wait``: join it); a process is
        joined briefly and terminated if it has not ended.
        """
        if not self._started:
            return
        try:
            self._submit(None)
        except (OSError, ValueError, WorkerError):
            pass
        if self._thread is not None and wait:
            self._thread.join(timeout=10.0)
        if self._process is not None:
            self._process.join(timeout=2.0 if wait else 0.2)
            if self._process.is_alive():
                self._process.terminate()
            self._connection.close()
        self._started = False
        self._thread = self._process = self._connection = self._inbox = self._poller = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # pragma: no cover - interpreter shutdown
            pass

    def __getstate__(self) -> dict:
        """The schedule and the law, not the worker (a copy starts its own at its :meth:`reset`)."""
        state = self.__dict__.copy()
        for key in ("_thread", "_inbox", "_process", "_connection", "_poller"):
            state[key] = None
        state["_started"] = False
        state["_results"] = collections.deque()
        state["_due"] = collections.deque(self._due)
        state["_view"] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._view = self._held.view()
        self._view.setflags(write=False)

    # -- the loop's side ------------------------------------------------------------------------

    def reset(self) -> None:
        """Zero the schedule and the counters; the worker resets the law before its next step."""
        super().reset()
        self.late = 0
        self.lateness.clear()
        self.compute_seconds = []
        self._ready.clear()
        self._due.clear()
        self._frame = 0
        if self._started:
            self._collect()
            self._ready.clear()
            self._submit("reset")
        else:  # a copy: its own worker, on its own law
            self.law.reset()
            self._start()

    def _advance(self, y: NDArray | None) -> NDArray:
        """Frame ``y`` (None: dropped): join the sum, hand a finished slow frame over, write what is there.

        Never waits for the worker.
        """
        self._take(y)
        self._collect()
        r, q, k = self.frames_per_step, self.latency_frames, self._frame
        if self._phase == self.apply_phase:
            due = (k - (r - 1) - q) // r  # the slow frame whose command is due now
            if due >= 0:
                self._due.append((due, k))
        # Write what is due and there, oldest first (the newest written wins); stop at the first
        # one still out: it is late, and what comes after it waits behind it.
        while self._due and self._due[0][0] in self._ready:
            index, frame = self._due.popleft()
            self._held[:] = self._ready.pop(index)
            if k > frame:
                self.late += 1
                self.lateness[k - frame] += 1
        if self._phase == r - 1:
            self._submit((k // r, self._end_of_slow_frame()))
        self._phase = (self._phase + 1) % r
        self._frame += 1
        return self._view

    def __repr__(self) -> str:
        return (f"Asynchronous({self.law!r}, frames_per_step={self.frames_per_step}, latency={self.latency_frames}, "
                f"worker={self.worker!r})")  # fmt: skip
