"""The simulated bench in its own process, behind the shared-memory layout of :mod:`ttlqg.optics.shared_layout`.

:class:`SharedBench` starts the process (spawned: it imports ttlqg afresh), which warms
up, takes its real-time priority, measures its frame cost as it will run its frames
(paced at the frame rate, :func:`~ttlqg.optics.budget.measure_frame_cost`), reports ready
and then publishes one frame per period on the common clock;
:class:`~ttlqg.optics.SharedMemoryOptics` is how a client reads it. :class:`CostProbe`
is a process placed and scheduled the same way that only times benches, so that a bench
can be chosen by what it costs where it will run (:func:`~ttlqg.optics.budget.fit_bench`).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
import time
from multiprocessing import shared_memory
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import _validation as check
from .._deadline import NAP_ALLOWANCE_NS, NAP_NS, nap, sleep_then_spin, spin_margin_ns
from .._lifetime import die_with_parent
from .._priority import demoted, request_realtime
from ..errors import ShapeError
from .config import BenchConfig
from .protocol import DM_CHANNELS, NOTE_BENCH_SLOW, NOTE_HOST_STALL
from .shared import BenchProcessError, SharedMemoryOptics, _read_channel, _Views
from .shared_layout import (
    COST_WORDS,
    DESCRIPTION_WORDS,
    HEADER_WORDS,
    LAYOUT_VERSION,
    MAGIC,
    STEADY_WORDS,
    DriverState,
    Word,
    layout,
)

__all__ = ["SharedBench", "CostProbe"]

logger = logging.getLogger(__name__)


def _bench_main(
    name: str, config_dict: dict, cpu: int | None, disturbance: NDArray | None, priority: int | None = None
) -> None:
    """Body of the bench process: warm up, report ready, wait for the start, one frame per period.

    ``priority``: the ``SCHED_FIFO`` priority to run the frames at where permitted
    (:func:`ttlqg._priority.request_realtime`; None: normal scheduling), asked for after
    the warm-up (which runs for seconds without sleeping) and before the frame cost is
    measured, so that the cost is the one the frames will have; said in :attr:`Word.PRIORITY`.
    """
    from threadpoolctl import threadpool_limits

    # The bench process alone builds the bench: the client that starts it need not import it.
    from .budget import measure_frame_cost, warm_up
    from .simulated import SimulatedBench

    die_with_parent()  # a bench that spins must not outlive its client
    # Ctrl-C reaches the whole process group: the client decides when the bench stops (its
    # stop word), so an interrupted run ends as interrupted, not as "the bench process died".
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    block = shared_memory.SharedMemory(name=name)
    views: _Views | None = None
    try:
        _pin(cpu)
        # One core is the bench's: its matrix products must not spread onto the loop's.
        threadpool_limits(1)
        config = BenchConfig.from_dict(config_dict)
        bench = SimulatedBench(config)
        ny, nx = bench.frame_shape
        views = _Views(block, ny, nx, len(config.modes), len(DM_CHANNELS))
        header = views.header
        # Warm: FFT plans, buffers and caches exist before anyone waits for a frame (the
        # first frame computed cold came 2-5 ms late and was dropped). Then the priority,
        # then the cost, timed as the frames will run: at that priority, on this CPU, one
        # a period (measured at normal priority beside CPU-bound work, the p99 was 50x the
        # median, a competitor's scheduler slice, and a bench that keeps up was refused).
        warm_up(bench)
        grant, _ = request_realtime(priority)  # the process ends with its frames: nothing to restore
        cost = measure_frame_cost(bench, warm_frames=0, paced=True, where=_where(cpu, grant))
        header[COST_WORDS] = [round(1e9 * v) for v in (cost.frame_p50, cost.frame_p99, cost.frame_max, cost.noise_p99)]
        header[STEADY_WORDS] = [round(1e9 * cost.frame_steady), round(1e9 * cost.noise_steady)]
        header[Word.COST_FRAMES] = cost.n_frames
        header[Word.PRIORITY] = grant.priority if grant.granted else 0
        header[Word.MEMORY_LOCKED] = int(grant.memory_locked)
        header[Word.STATE] = DriverState.READY
        while not header[Word.STOP] and not header[Word.START_REQUEST]:
            time.sleep(0.001)
        if header[Word.STOP]:
            return
        header[Word.STATE] = DriverState.RUNNING
        _run_frames(bench, views, int(header[Word.START_REQUEST]), disturbance, cost, grant.granted)
    except BaseException:
        if views is not None:
            views.header[Word.STATE] = DriverState.FAILED
        raise
    finally:
        del views
        block.close()


def _run_frames(
    bench: Any, views: _Views, start_ns: int, disturbance: NDArray | None, cost: Any, realtime: bool = False
) -> None:
    """Frame ``k`` exposed at ``start_ns + k period``, published at its read-out time, until a stop request.

    ``disturbance`` (``(n, 2)`` tip/tilt), when given, goes on the bench's disturbance
    channel at each exposure start, exactly (frames past its end see none); otherwise the
    shared disturbance channel is read like the others. ``cost`` is the bench's warm
    :class:`~ttlqg.optics.budget.FrameCost`: a frame or a noise draw that took much
    longer lost its CPU on the way (a host stall, not the bench's computation).
    ``realtime``: the process runs at a real-time priority, so it sleeps most of each period.
    """
    config = bench.config
    period = round(1e9 / config.frame_rate)
    exposure = round(1e9 * config.exposure)
    readout = round(1e9 * (config.exposure + config.readout_time))
    slack = period - readout
    ready_by = readout + slack // 2  # latest useful image, from its exposure start
    # A frame half again as long as the slowest warm one, or a noise draw twice its warm
    # p99, lost its CPU on the way.
    stalled_ns = round(1.5e9 * cost.frame_max) + 100_000
    noise_stalled_ns = round(2e9 * cost.noise_p99) + 100_000
    # At normal priority the simulated bench is the heavy process: it spins between frames
    # to keep its core (on this kind of VM a frame computed right after a sleep takes
    # 20-80% longer than one computed on a busy core). At a real-time priority its core is
    # its own whenever it wants it, and a process that spun its whole period would reach
    # the kernel's real-time throttling: it sleeps, and spins only before each deadline
    # (the period's last tenth, longer above 1 kHz: ttlqg._deadline.spin_margin_ns).
    margin = spin_margin_ns(period) if realtime else period
    n_modes = len(config.modes)
    injected = np.zeros(n_modes)
    own = DM_CHANNELS.index("disturbance") if disturbance is not None else -1
    kernel = bench.frame_kernel  # None: the numpy path, channel by channel
    if disturbance is not None:
        disturbance = np.ascontiguousarray(disturbance, dtype=np.float64)
    bench.prepare_noise()

    def draw_noise() -> int:
        """Draw the next frame's noise; return how long it took (ns)."""
        started = time.monotonic_ns()
        bench.prepare_noise()
        return time.monotonic_ns() - started

    noise_ns = 0  # measured at each draw
    skipped, note = 0, 0  # frames skipped before the next one published, and why
    header = views.header
    # The words as plain ints, looked up once: the loop below runs at the frame rate.
    stop, compute, heartbeat, noise_word = int(Word.STOP), int(Word.COMPUTE), int(Word.HEARTBEAT), int(Word.NOISE)
    priority_word = int(Word.PRIORITY)
    sequence, counter, start_word = int(Word.FRAME_SEQUENCE), int(Word.FRAME_COUNTER), int(Word.EXPOSURE_START)
    ready, skipped_word, note_word = int(Word.FRAME_READY), int(Word.SKIPPED), int(Word.NOTE)
    k = 0
    while not header[stop]:
        exposure_start = start_ns + k * period
        woke_late = sleep_then_spin(exposure_start, margin)
        computing = time.monotonic_ns()
        if kernel is not None:  # one compiled call from the channels to the image (frame_kernel)
            frame = kernel.expose(views.channels, views.channel_seq, own, disturbance, k)
        else:
            for index, channel in enumerate(DM_CHANNELS):
                if index == own:
                    injected[:2] = disturbance[k] if k < disturbance.shape[0] else 0.0
                    bench.set_dm(channel, injected)
                else:
                    bench.set_dm(channel, _read_channel(views, index))
            frame = bench.get_frame()  # its own clock runs in step: frame k at k / frame_rate
        done = time.monotonic_ns()
        compute_ns = done - computing
        # The next frame's image-independent noise, while this one waits for its
        # read-out time, if it fits twice over; after publishing otherwise (there it
        # eats into the gap before the next exposure, which it can overrun).
        # Above 4 kHz the read-out's wait would sleep too little to block (NAP_NS), or not
        # at all, and the process would never block (a real-time process must:
        # NAP_ALLOWANCE_NS): it naps first, where a late wake-up only delays the noise draw.
        left = exposure_start + readout - done
        if realtime and left - noise_ns - margin < NAP_NS and left > NAP_ALLOWANCE_NS:
            nap()
        drawn = time.monotonic_ns() + 2 * noise_ns < exposure_start + readout
        if drawn:
            noise_ns = draw_noise()
        published_late = sleep_then_spin(exposure_start + readout, margin)
        # The host's when the process lost its CPU: it woke late for the exposure, its frame
        # took far longer than warm, or it had the image in time and woke late to publish it
        # (at SCHED_FIFO on a VM with CPU-bound work beside it, a sleep now and then came back
        # 3-5 ms late: counted as the bench's own slowness before).
        stall = (
            woke_late > slack // 2
            or compute_ns > stalled_ns
            or (done < exposure_start + readout and published_late > slack // 2)
        )
        header[sequence] += 1
        views.frame[:] = frame.image
        header[counter], header[start_word], header[ready] = k, exposure_start, time.monotonic_ns()
        header[skipped_word], header[note_word] = skipped, note | (NOTE_HOST_STALL if stall else 0)
        header[compute], header[noise_word] = compute_ns, noise_ns  # the latest noise draw's time
        header[sequence] += 1
        header[heartbeat] = time.monotonic_ns()
        skipped, note = 0, 0
        if not drawn:
            noise_ns = draw_noise()
        if realtime and demoted():  # the runaway guard put it back to normal scheduling: say so
            header[priority_word], realtime = 0, False
            margin = period
        k += 1
        # Late for the next exposure start: still read the mirror and deliver that frame
        # if, computed as long as the last one, it is ready within half the loop's slack
        # (the mirror channels do not change before its exposure ends, but for a late
        # command, whose frame the loop drops anyway); otherwise skip to the next frame
        # boundary, or a bench whose frames take most of the read-out time never catches up.
        now = time.monotonic_ns()
        late = now - (start_ns + k * period)
        if late > 0 and (late + compute_ns > ready_by or late > exposure):
            resume = (now - start_ns) // period + 1
            skipped = resume - k
            # Whose fault: the host's when this frame or its noise draw lost the CPU,
            # the bench's own computation otherwise.
            note = NOTE_HOST_STALL if (stall or noise_ns > noise_stalled_ns) else NOTE_BENCH_SLOW
            k = resume


def _where(cpu: int | None, grant: Any) -> str:
    """How a bench process measured its cost: its CPU, its scheduling, paced."""
    placement = "any CPU" if cpu is None else f"CPU {cpu}"
    return f"in its own process on {placement}, {grant.describe()}, paced at the frame rate"


def _probe_main(connection: Any, cpu: int | None, priority: int | None) -> None:
    """Body of a :class:`CostProbe`: time each configuration sent, as a bench process would run it."""
    from threadpoolctl import threadpool_limits

    from .budget import measure_frame_cost, warm_up
    from .simulated import SimulatedBench

    die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # its client stops it, as it stops a bench process
    _pin(cpu)
    threadpool_limits(1)
    while True:
        message = connection.recv()
        if message is None:
            return
        try:
            bench = SimulatedBench(BenchConfig.from_dict(message))
            warm_up(bench)  # at normal priority: compiling and planning run long without a sleep
            grant, restore = request_realtime(priority)
            try:
                cost = measure_frame_cost(bench, warm_frames=0, paced=True, where=_where(cpu, grant))
            finally:
                restore()
            connection.send(("cost", cost.to_dict()))
        except Exception as error:  # said to the client, which raises it; the probe serves the next
            connection.send(("error", f"{type(error).__name__}: {error}"))


class CostProbe:
    """A process that times simulated benches where and as a real-time bench process runs them (a context manager).

    It is placed on ``cpu`` and asks for ``priority`` as :class:`SharedBench` does, warms
    each bench at normal priority, then times its frames at that priority, one a period
    (:func:`~ttlqg.optics.budget.measure_frame_cost` with ``paced=True``). Its
    :meth:`measure` is what :func:`~ttlqg.optics.budget.fit_bench` takes to choose a bench
    by the cost it will have in the run.

    Parameters
    ----------
    cpu : int, optional
        Pin the probe to this CPU (Linux), as the run will pin its bench.
    priority : int, optional
        The ``SCHED_FIFO`` priority the timed frames run at where permitted (None: normal).
    timeout : float, optional
        Seconds one measurement may take before :meth:`measure` gives up.

    Examples
    --------
    >>> from ttlqg.optics import BenchConfig, CostProbe, fit_bench
    >>> with CostProbe(priority=50) as probe:          # doctest: +SKIP
    ...     choice = fit_bench(BenchConfig(), measure=probe.measure)
    """

    def __init__(self, *, cpu: int | None = None, priority: int | None = None, timeout: float = 120.0):
        self.cpu = cpu
        self.priority = priority
        self.timeout = check.positive(timeout, "timeout")
        self._process: multiprocessing.process.BaseProcess | None = None
        self._connection: Any = None

    def __enter__(self) -> CostProbe:
        context = multiprocessing.get_context("spawn")
        mine, theirs = context.Pipe()
        self._process = context.Process(
            target=_probe_main, args=(theirs, self.cpu, self.priority), name="ttlqg-cost-probe", daemon=True
        )
        self._process.start()
        theirs.close()
        self._connection = mine
        return self

    def measure(self, config: BenchConfig) -> Any:
        """``config``'s :class:`~ttlqg.optics.budget.FrameCost`, timed in the probe process.

        Raises
        ------
        BenchProcessError
            The probe is not running, died, failed to build the bench, or took longer than ``timeout``.
        """
        from .budget import FrameCost

        if self._connection is None or self._process is None:
            raise BenchProcessError("the cost probe is not running: use it as a context manager")
        try:
            self._connection.send(config.to_dict())
            if not self._connection.poll(self.timeout):
                raise BenchProcessError(f"the cost probe did not time the bench within {self.timeout:g} s")
            kind, value = self._connection.recv()
        except (EOFError, OSError) as error:
            raise BenchProcessError(f"the cost probe ended (exit code {self._process.exitcode}): {error}") from error
        if kind == "error":
            raise BenchProcessError(f"the cost probe could not time the bench: {value}")
        return FrameCost.from_dict(value)

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the probe process."""
        if self._connection is not None:
            with contextlib.suppress(OSError, BrokenPipeError):
                self._connection.send(None)
            self._connection.close()
            self._connection = None
        if self._process is not None and self._process.pid is not None:
            self._process.join(timeout=5.0)
            if self._process.is_alive():
                self._process.terminate()
                self._process.join(timeout=2.0)
        self._process = None


def _pin(cpu: int | None) -> None:
    """Pin the calling process to one CPU where the OS allows (Linux); a no-op otherwise."""
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {cpu})
        except OSError as error:
            logger.warning("could not pin to CPU %d: %s", cpu, error)


class SharedBench:
    """Run a simulated bench in its own process behind shared memory (a context manager).

    Entering spawns the process, which imports, builds the bench, warms it and measures
    its frame cost (:func:`~ttlqg.optics.budget.measure_frame_cost`), then reports ready
    and waits: frame 0 comes only after :meth:`start`.

    Parameters
    ----------
    config : BenchConfig, optional
        The bench.
    cpu : int, optional
        Pin the bench process to this CPU (Linux), away from the control loop's.
    disturbance : array_like, shape (n, 2), optional
        Tip/tilt the bench process itself puts on its disturbance channel at the exposure
        start of frames ``0 .. n - 1`` (exactly on time, no writer process); without it
        the shared disturbance channel is read like the others.
    priority : int, optional
        Run the frames at this ``SCHED_FIFO`` priority where permitted (1-99; default None,
        normal scheduling); what the process got is in :meth:`scheduling`.

    Examples
    --------
    >>> with SharedBench() as shared:          # doctest: +SKIP
    ...     cost = shared.wait_ready()
    ...     shared.start()
    ...     frame = shared.optics().get_frame()
    """

    def __init__(
        self,
        config: BenchConfig | None = None,
        *,
        cpu: int | None = None,
        disturbance: ArrayLike | None = None,
        priority: int | None = None,
    ):
        self.config = config or BenchConfig()
        self.cpu = cpu
        self.priority = priority
        self.disturbance = None if disturbance is None else check.as_finite(disturbance, "disturbance")
        if self.disturbance is not None and (self.disturbance.ndim != 2 or self.disturbance.shape[1] != 2):
            raise ShapeError(f"disturbance must have shape (n, 2), got {self.disturbance.shape}")
        self.start_ns: int | None = None
        self._block: shared_memory.SharedMemory | None = None
        self._process: multiprocessing.process.BaseProcess | None = None
        self._clients: list[SharedMemoryOptics] = []

    @property
    def name(self) -> str:
        """Name of the shared block."""
        if self._block is None:
            raise BenchProcessError("the shared bench is not running")
        return self._block.name

    def __enter__(self) -> SharedBench:
        c = self.config
        ny = nx = c.detector_pixels
        _, _, size = layout(ny, nx, len(c.modes), len(DM_CHANNELS))
        self._block = shared_memory.SharedMemory(create=True, size=size)
        views = _Views(self._block, ny, nx, len(c.modes), len(DM_CHANNELS))
        views.header[:] = 0
        views.header[DESCRIPTION_WORDS] = [MAGIC, LAYOUT_VERSION, ny, nx, len(c.modes), len(DM_CHANNELS)]
        views.header[Word.FRAME_COUNTER] = -1
        views.header[Word.WAITS_FOR_START] = 1  # this driver waits for a start request
        views.channel_seq[:] = 0
        views.channels[:] = 0.0
        del views
        context = multiprocessing.get_context("spawn")
        self._process = context.Process(
            target=_bench_main,
            args=(self._block.name, c.to_dict(), self.cpu, self.disturbance, self.priority),
            name="ttlqg-bench",
            daemon=True,
        )
        try:
            self._process.start()
        except BaseException:
            self.close()
            raise
        return self

    def _header(self) -> NDArray:
        return np.ndarray((HEADER_WORDS,), dtype="<i8", buffer=self._block.buf) if self._block else np.zeros(0)

    def wait_ready(self, timeout: float = 60.0) -> Any:
        """Wait until the bench process is warm; return its measured :class:`~ttlqg.optics.budget.FrameCost`.

        Raises
        ------
        BenchProcessError
            The process died, failed, or was not ready within ``timeout`` seconds.
        """
        from .budget import FrameCost

        deadline = time.monotonic() + check.positive(timeout, "timeout")
        header = self._header()
        while int(header[Word.STATE]) != DriverState.READY:
            if int(header[Word.STATE]) == DriverState.FAILED or not self.alive():
                raise BenchProcessError(f"the bench process failed while starting (exit code {self.exitcode})")
            if time.monotonic() > deadline:
                raise BenchProcessError(f"the bench process was not ready within {timeout:g} s")
            time.sleep(0.002)
        p50, p99, worst, noise = (int(v) / 1e9 for v in header[COST_WORDS])
        steady, noise_steady = (int(v) / 1e9 for v in header[STEADY_WORDS])
        where = f"in the bench process{'' if self.cpu is None else f' on CPU {self.cpu}'}, paced at the frame rate"
        return FrameCost(p50, p99, worst, noise, int(header[Word.COST_FRAMES]), "", steady, noise_steady, where)

    def scheduling(self) -> dict[str, int]:
        """What the bench process runs its frames with, once ready: ``priority`` (0: normal) and ``memory_locked``."""
        header = self._header()
        return {"priority": int(header[Word.PRIORITY]), "memory_locked": int(header[Word.MEMORY_LOCKED])}

    def start(self, start_ns: int | None = None) -> int:
        """Ask for frame 0's exposure to start at ``start_ns`` (default: 50 ms from now); return it."""
        when = time.monotonic_ns() + 50_000_000 if start_ns is None else int(start_ns)
        self._header()[Word.START_REQUEST] = when
        self.start_ns = when
        return when

    def optics(self, *, timeout: float = 5.0, spin: bool = False) -> SharedMemoryOptics:
        """A client attached to the running bench (``timeout``: seconds :meth:`get_frame` waits)."""
        client = SharedMemoryOptics(self.name, self.config.modes, self.config.max_command, timeout=timeout, spin=spin)
        client._exposure = self.config.exposure
        self._clients.append(client)
        return client

    @property
    def exitcode(self) -> int | None:
        """The bench process's exit code: None while it runs, negative for a signal."""
        return None if self._process is None else self._process.exitcode

    def alive(self) -> bool:
        """True while the bench process runs."""
        return self._process is not None and self._process.is_alive()

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the bench process, detach every client and remove the shared block."""
        if self._block is None:
            return
        header = np.ndarray((HEADER_WORDS,), dtype="<i8", buffer=self._block.buf)
        header[Word.STOP] = 1
        del header
        if self._process is not None and self._process.pid is not None:
            self._process.join(timeout=5.0)
            if self._process.is_alive():
                logger.warning("bench process did not stop in 5 s; terminating it")
                self._process.terminate()
                self._process.join(timeout=2.0)
        for client in self._clients:
            client.close()
        self._clients.clear()
        self._block.close()
        self._block.unlink()
        self._block = None
