"""Experiments: optics, a duration and a disturbance schedule, run with one controller at a time.

``Experiment.run(controller)`` per frame ``k``: the disturbance of frame ``k`` goes on the
mirror's disturbance channel, the frame is read, measured (one matrix product), the
controller returns the tip/tilt correction, which is clipped to the actuator range and
written to the correction channel, and every event is timestamped. The same
experiment runs with several controllers in turn on the same schedule (paired).

Two modes:

* ``offline=True``: one process, the simulated bench's own clock, as fast as the machine
  goes; deterministic for a seed. For long acquisitions and for tests.
* ``offline=False``: real time. The simulated bench runs in its own process
  (:class:`~ttlqg.optics.SharedBench`) and puts the schedule on the mirror itself at each
  exposure start (or a writer process does, through the shared disturbance channel: the
  path of a lab's own optics behind the shared-memory layout); the control loop runs in
  the calling process. A ready barrier starts the run: each process imports, warms up
  and reports ready, the bench with its frame cost measured as it will run (at its
  priority, on its CPU, a frame a period: :mod:`ttlqg.optics.budget`), and only then is
  frame 0 scheduled, a few periods ahead. The cost must fit the frame on the first run of
  a bench that was not chosen to fit the machine; a bench chosen so (``fit_to_machine``),
  or one that has started a run here, is never refused: a cost over budget is recorded
  and a late frame is a dropped frame with its cause.
  Every dropped frame is attributed (telemetry ``drop_cause``). An iteration whose
  command lands after the next exposure has begun drops the next frame, so the loop
  stays on the discrete-time grid (paper, 3.4). The controller steps over every frame it
  does not measure with its ``predict()`` where it has one (an LQG's time update, whose
  command goes to the mirror at once), so its model stays on the frame grid too.

Safety: on a normal end, a controller exception, a non-finite measurement or command,
SIGINT or SIGTERM, or the death of a process, the mirror goes back to the best flat
(correction, disturbance and calibration channels zeroed), the processes stop, the
telemetry of every completed frame is kept (and saved when a path is given) and the
result says why the run ended.
"""

from __future__ import annotations

import contextlib
import datetime
import gc
import logging
import multiprocessing
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import _validation as check
from .._deadline import WAKE_ALLOWANCE_NS, spin_margin_ns
from .._memory import available_memory
from .._priority import DEFAULT_PRIORITY, PriorityGrant, check_priority, demoted, request_realtime
from .._version import __version__
from ..controllers import Controller
from ..errors import ParameterError, ShapeError
from ..optics import BenchConfig, Calibration, SimulatedBench, bring_up, check_alignment
from ..optics.budget import (
    DEFAULT_HEADROOM,
    BenchChoice,
    BenchTooSlowError,
    FrameCost,
    budget_shortfall,
    fit_bench,
    suggest,
)
from ..optics.protocol import Optics
from ..optics.shared import BenchProcessError, SharedMemoryOptics
from ..optics.shared_bench import CostProbe, SharedBench
from ..optics.shared_layout import DriverState, Word
from ..tuning.self_tuning import SelfTuning
from .asynchronous import Asynchronous
from .clock import SCHEDULING_MODES
from .compiled import check_loop_path, loop_path, warm_kernels
from .loop import LoopTiming, _warm_loop, control_loop
from .processes import WriterWord, _death, _disturbance_main, _signals_to_flag, _stop_process
from .schedules import Schedule
from .telemetry import ExperimentResult, Telemetry

__all__ = ["Experiment", "choose_bench", "bench_cpu", "process_priority"]

logger = logging.getLogger(__name__)


TELEMETRY_BYTES_PER_FRAME = 256
"""Memory a frame of telemetry takes, with room to spare (timestamps, measurement, command, disturbance)."""


def process_priority(realtime_priority: int | None, scheduling: str) -> int | None:
    """The ``SCHED_FIFO`` priority the real-time processes ask for: none for the ``"spin"`` wait.

    The "spin" wait never sleeps: at a real-time priority it would hold its CPU against
    everything else until the runaway guard demoted it.

    Parameters
    ----------
    realtime_priority : int or None
        The priority asked for (:class:`Experiment`'s ``realtime_priority``).
    scheduling : {"sleep-spin", "spin"}
        How the processes wait for their deadlines.
    """
    return realtime_priority if scheduling == "sleep-spin" else None


def bench_cpu(pin_cpus: bool) -> int | None:
    """The CPU a pinned run puts its bench process on (the last allowed), or None when the run is not pinned.

    A pinned run puts the control loop (and a disturbance writer) on the first allowed CPU.

    Parameters
    ----------
    pin_cpus : bool
        Whether the run is pinned (:class:`Experiment`'s ``pin_cpus``).
    """
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    return cpus[-1] if pin_cpus and len(cpus) >= 2 else None


def choose_bench(
    config: BenchConfig,
    *,
    headroom: float = DEFAULT_HEADROOM,
    scheduling: str = "sleep-spin",
    pin_cpus: bool = False,
    realtime_priority: int | None = DEFAULT_PRIORITY,
) -> BenchChoice:
    """The largest bench of the ladder that keeps up, each candidate timed where a run's bench process runs.

    A :class:`~ttlqg.optics.CostProbe` on the bench process's CPU (:func:`bench_cpu`) at its
    priority (:func:`process_priority`) times each candidate of
    :func:`~ttlqg.optics.budget.bench_ladder` paced at the frame rate, stepping down until
    one fits (:func:`~ttlqg.optics.budget.fit_bench`: every step is in the choice).

    Parameters
    ----------
    config : BenchConfig
        The bench asked for.
    headroom, scheduling, pin_cpus, realtime_priority
        As :class:`Experiment`.

    Raises
    ------
    BenchTooSlowError
        Not even the smallest quadratic bench keeps up (every measurement in the message).
    """
    with CostProbe(cpu=bench_cpu(pin_cpus), priority=process_priority(realtime_priority, scheduling)) as probe:
        return fit_bench(config, headroom=headroom, measure=probe.measure)


class Experiment:
    """A FAST-bench experiment (module docstring).

    Parameters
    ----------
    schedule : Schedule
        Disturbance per frame (absolute tip/tilt).
    duration : float
        Seconds of closed loop.
    config : BenchConfig, optional
        The simulated bench (default SEAL-like); with ``optics``, only its frame rate is
        used unless ``frame_rate`` is given.
    optics : Optics, optional
        A lab's own optics (without ``calibration`` they are aligned and calibrated
        with the FAST geometry of ``config``, which must describe them). Real time needs them
        behind the shared-memory layout (:class:`~ttlqg.optics.SharedMemoryOptics` on the
        block their driver writes, :mod:`ttlqg.optics.shared`); the disturbance then goes
        on their ``disturbance`` channel from a writer process on the common clock.
    calibration : Calibration, optional
        Skip alignment and calibration and use this one.
    offline : bool, optional
        Run offline on the simulated bench (default) or in real time.
    scheduling : {"sleep-spin", "spin"}, optional
        How real-time processes wait for their deadlines.
    pin_cpus : bool, optional
        Real time on Linux: the bench process on the last CPU, the control loop (and a
        disturbance writer) on the first (default False).
    verify_alignment : bool, optional
        Run the alignment check before each run (default True).
    fit_to_machine : bool, optional
        Real time on the simulated bench: run the largest bench of
        :func:`~ttlqg.optics.budget.bench_ladder` that keeps up where it will run, each
        candidate timed in a process placed and scheduled as the bench process will be
        (:class:`~ttlqg.optics.CostProbe`), stepping down (detector size, then fidelity)
        until one fits (:attr:`bench_choice`, with every step in the metadata). Needs no
        ``calibration`` (the chosen bench is calibrated); its runs never refuse it. Default
        False: the requested bench, refused before frame 0 with
        :class:`~ttlqg.optics.budget.BenchTooSlowError` when its process measures a cost
        over its budget (unless ``refuse_slow_bench=False``).
    refuse_slow_bench : bool, optional
        Real time on the simulated bench without ``fit_to_machine``: refuse the bench, before
        frame 0, when its process's own measurement does not fit the budget (default True).
        False, or once one run of this experiment has started on the bench (the later runs
        of a paired comparison), the cost is only recorded
        (``metadata["realtime"]["budget_warning"]``) and a slow moment is a dropped frame
        with its cause, never an abort.
    headroom : float, optional
        Fraction of the frame budgets the bench may use (:mod:`ttlqg.optics.budget`).
    disturbance_in_bench : bool, optional
        Real time on the simulated bench: the bench process puts the disturbance on the
        mirror at each exposure start itself (default; one process fewer) instead of a
        writer process through the shared channel (the path a lab's optics take).
    frame_rate : float, optional
        Frame rate of your own ``optics`` in Hz (default ``config.frame_rate``).
    ready_timeout : float, optional
        Seconds each real-time process may take to become ready before the run is refused.
    realtime_priority : int or None, optional
        Real time: the ``SCHED_FIFO`` priority (1-99) the control loop, the bench process
        and a disturbance writer run their frames at, with memory locked, where the
        process may (root, ``CAP_SYS_NICE``, ``RLIMIT_RTPRIO``; :mod:`ttlqg._priority`
        says what guards the machine from a loop that overruns). Default
        :data:`~ttlqg._priority.DEFAULT_PRIORITY`; None runs them at normal priority.
        What each process got, and why not, is in the run's metadata
        (``metadata["realtime"]["priority"]``). The ``"spin"`` wait never sleeps, so it
        runs at normal priority.
    loop_path : {"auto", "compiled", "python"}, optional
        Real time: run the frames on the compiled path (:mod:`ttlqg.realtime.compiled`:
        numba, no Python object per frame) where the controller has a compiled form and
        the bench is in shared memory (``"auto"``, the default), always (``"compiled"``,
        refused where it cannot be had), or on the Python reference (``"python"``). The
        path taken and why is ``metadata["realtime"]["loop_path"]``.

    See Also
    --------
    ttlqg.optics.bring_up : align and calibrate the bench first.
    ttlqg.realtime.run_on_bench : a run from the choices ``ttlqg run`` offers.
    ttlqg.SelfTuning : a controller that re-designs itself during the run.

    Examples
    --------
    Offline on the simulated bench's own clock (the same result on any machine):

    >>> import ttlqg as tt
    >>> from ttlqg import optics
    >>> from ttlqg.realtime import Experiment, parse_schedule
    >>> config = optics.BenchConfig(pupil_pixels=24, detector_pixels=64, seed=1)
    >>> setup = optics.bring_up(optics.SimulatedBench(config), config, through="calibrate")
    >>> schedule = parse_schedule("sine:amplitude=0.02,frequency=2")
    >>> experiment = Experiment(schedule, 1.0, config=config, calibration=setup.calibration, verify_alignment=False)
    >>> result = experiment.run(tt.Integrator(0.3))
    >>> result.reason, result.arrays["frame"].size
    ('completed', 100)
    """

    def __init__(
        self,
        schedule: Schedule,
        duration: float,
        *,
        config: BenchConfig | None = None,
        optics: Optics | None = None,
        calibration: Calibration | None = None,
        offline: bool = True,
        scheduling: str = "sleep-spin",
        verify_alignment: bool = True,
        pin_cpus: bool = False,
        fit_to_machine: bool = False,
        headroom: float = DEFAULT_HEADROOM,
        disturbance_in_bench: bool = True,
        frame_rate: float | None = None,
        ready_timeout: float = 60.0,
        realtime_priority: int | None = DEFAULT_PRIORITY,
        refuse_slow_bench: bool = True,
        loop_path: str = "auto",
    ):
        if not isinstance(schedule, Schedule):
            raise ParameterError(f"schedule must be a ttlqg.realtime Schedule, got {type(schedule).__name__}")
        if scheduling not in SCHEDULING_MODES:
            raise ParameterError(f"scheduling must be one of {SCHEDULING_MODES}, got {scheduling!r}")
        self.headroom = check.positive(headroom, "headroom")
        if self.headroom > 1:
            raise ParameterError(f"headroom must be in (0, 1], got {headroom!r}")
        self.ready_timeout = check.positive(ready_timeout, "ready_timeout")
        self.realtime_priority = check_priority(realtime_priority, "realtime_priority")
        self.loop_path = check_loop_path(loop_path)
        self.schedule = schedule
        self.config = config or BenchConfig()
        self.offline = bool(offline) and optics is None
        self.scheduling = scheduling
        self.pin_cpus = bool(pin_cpus)
        self.bench_choice: BenchChoice | None = None
        # Whether a bench process whose own cost misses the budget is refused (module docstring):
        # until the bench is accepted, by fit_to_machine or by a run that started on it.
        self._refuse_slow_bench = bool(refuse_slow_bench)
        # Cheap checks before the costly ones (timing the bench): the run must fit in memory.
        rate = check.positive(frame_rate if frame_rate is not None else self.config.frame_rate, "frame_rate")
        frames = check.positive(duration, "duration") * rate
        if frames * TELEMETRY_BYTES_PER_FRAME > available_memory():
            raise ParameterError(
                f"duration {duration:g} s at {rate:g} Hz is {frames:.3g} frames, whose telemetry needs "
                f"{frames * TELEMETRY_BYTES_PER_FRAME / 2**30:.3g} GiB; "
                f"{available_memory() / 2**30:.3g} GiB are available"
            )
        if fit_to_machine and not self.offline and optics is None:
            if calibration is not None:
                raise ParameterError(
                    "fit_to_machine chooses and calibrates the bench itself: give no calibration "
                    "(or choose the bench first with ttlqg.realtime.experiment.choose_bench and calibrate that)"
                )
            self.bench_choice = choose_bench(
                self.config,
                headroom=self.headroom,
                scheduling=scheduling,
                pin_cpus=self.pin_cpus,
                realtime_priority=self.realtime_priority,
            )
            self.config = self.bench_choice.config
            self._refuse_slow_bench = False  # chosen where it runs: a later slow moment is a recorded drop
            if self.bench_choice.changed:
                logger.warning("bench changed to fit this machine: %s", self.bench_choice.describe())
        self.fs = check.positive(frame_rate if frame_rate is not None else self.config.frame_rate, "frame_rate")
        self.duration = check.positive(duration, "duration")
        self.n_frames = max(1, round(self.duration * self.fs))
        self.verify_alignment = verify_alignment
        self.disturbance_in_bench = bool(disturbance_in_bench)
        self._external = optics
        self._bench = SimulatedBench(self.config) if optics is None else None
        self.calibration = calibration
        self.disturbance = schedule.values(self.n_frames, self.fs)
        self._realtime_metadata: dict[str, Any] = {}

    def prepare(self) -> Calibration:
        """Align and calibrate on the simulated bench (once), or run the alignment check."""
        optics = self._external or self._bench
        if self.calibration is None:
            self.calibration = bring_up(optics, self.config, through="calibrate").calibration
        elif self.verify_alignment:
            self.calibration = check_alignment(optics, self.calibration)
        return self.calibration

    def run(self, controller: Controller, *, output: str | Path | None = None) -> ExperimentResult:
        """Run the loop with ``controller``; save the telemetry to ``output`` if given.

        Returns
        -------
        ExperimentResult
            ``reason`` is ``"completed"`` or why the run stopped.

        Raises
        ------
        BenchTooSlowError
            Real time: the bench process measured a frame cost that does not fit the frame
            (before frame 0; the message gives the cost, the budget and settings that fit).
        BenchProcessError
            Real time: a process never became ready (the message names it).
        """
        if controller.n_inputs != 2 or controller.n_measurements != 2:
            raise ShapeError(f"controller must take and return tip/tilt (2 values), got {controller.n_inputs}")
        tuning = controller if isinstance(controller, SelfTuning) else None
        if tuning is not None and not self.offline and not tuning.asynchronous:
            raise ParameterError(
                "a self-tuning controller in real time must design in its worker: SelfTuning(..., asynchronous=True) "
                "(a synchronous design would stop the loop for seconds)"
            )
        calibration = self.prepare()
        if tuning is not None and not self.offline:
            tuning.start_worker(wait=True)  # its spawn and imports over before frame 0
        if isinstance(controller, Asynchronous):
            if self.offline:
                # Offline, frames come as fast as they are computed: a worker would always be late.
                # The same schedule inline is what the run would be with the law in time.
                controller = controller.inline()
            elif not controller.wait_ready():
                raise ParameterError(f"the worker of {controller.name!r} did not start within 30 s")
        started = datetime.datetime.now(datetime.timezone.utc).isoformat()
        telemetry = Telemetry(self.n_frames, len(calibration.modes))
        self._realtime_metadata = {}
        with _signals_to_flag() as stop:
            try:
                if self.offline:
                    reason = control_loop(self, self._bench, controller, calibration, telemetry, stop, realtime=None)
                else:
                    reason = self._run_realtime(controller, calibration, telemetry, stop)
            finally:
                if tuning is not None:
                    tuning.close()
        result = ExperimentResult(telemetry.arrays(), reason, self._metadata(controller, started), self.fs)
        if output is not None:
            result.save(output)
        if reason != "completed":
            logger.warning("experiment ended early: %s", reason)
        return result

    def _run_realtime(self, controller: Controller, calibration: Calibration, telemetry: Telemetry, stop: dict) -> str:
        from multiprocessing import shared_memory


        if self._external is not None and not isinstance(self._external, SharedMemoryOptics):
            raise ParameterError(
                "real time on your own optics needs them behind the shared-memory layout of "
                "ttlqg.optics.shared (pass a SharedMemoryOptics on the block your camera driver writes); "
                f"got {type(self._external).__name__}, which runs offline only"
            )
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # inherited by the spawned processes
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        period_ns = round(1e9 / self.fs)
        cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
        bench_on = bench_cpu(self.pin_cpus)
        pin = bench_on is not None
        fold = self._external is None and self.disturbance_in_bench
        priority = process_priority(self.realtime_priority, self.scheduling)
        with contextlib.ExitStack() as stack:
            shared = None
            if self._external is None:
                shared = stack.enter_context(
                    SharedBench(
                        self.config,
                        cpu=bench_on,
                        disturbance=self.disturbance if fold else None,
                        priority=priority,
                    )
                )
                optics = shared.optics(spin=self.scheduling == "spin")
            else:
                optics = self._external
            if pin:
                previous_affinity = set(cpus)
                os.sched_setaffinity(0, {cpus[0]})  # the control loop (and a disturbance writer)
                stack.callback(os.sched_setaffinity, 0, previous_affinity)
            writer, arrival, control = None, None, None
            if not fold:
                # The writer's block: frame times, then its ready flag and the start time.
                size = self.n_frames + len(WriterWord)
                times = shared_memory.SharedMemory(create=True, size=8 * size)
                stack.callback(times.unlink)
                stack.callback(times.close)
                words = np.ndarray((size,), dtype=np.int64, buffer=times.buf)
                words[:] = 0
                arrival, control = words[: self.n_frames], words[self.n_frames :]
                stack.callback(lambda: _stop_process(writer) if writer is not None else None)
                writer = multiprocessing.get_context("spawn").Process(
                    target=_disturbance_main,
                    args=(
                        optics.name,
                        optics.modes,
                        optics.max_command,
                        self.disturbance,
                        self.fs,
                        times.name,
                        self._disturbance_lead_ns(),
                        # One below the loop and the camera: a helper that sleeps to its write
                        # never holds a CPU one of them wakes up for (above 2 kHz a camera
                        # delayed a few tens of us by it is a dropped frame).
                        None if priority is None else max(1, priority - 1),
                    ),
                    name="ttlqg-disturbance",
                    daemon=True,
                )
                writer.start()
            # The loop's own warm-up while the other processes start: the measurement
            # matrix, the controller on a copy, the telemetry pages.
            loop_cost = _warm_loop(calibration, controller, optics.frame_shape)
            # The compiled path where the run can take it, its kernels loaded (or compiled) now.
            compiled, path_reason = loop_path(self.loop_path, optics, controller)
            if compiled is not None:
                warm_kernels(compiled, calibration, optics.frame_shape)
            telemetry.touch()
            try:
                cost, budget_warning = self._wait_ready(shared, optics, writer, control)
            except BenchProcessError as error:  # a process that never became ready: the run ends before frame 0
                if shared is not None and not shared.alive():
                    return _death("bench", shared.exitcode, 0)
                return str(error)
            from threadpoolctl import threadpool_limits

            # Three BLAS thread pools on two cores stall for milliseconds: one thread each.
            # The cyclic garbage collector is off during the loop: a full collection stops
            # the interpreter for milliseconds, and the loop makes no reference cycles.
            # Both before frame 0 is scheduled: they take tens of milliseconds themselves.
            stack.enter_context(threadpool_limits(limits=1))
            gc.collect()
            gc.disable()
            stack.callback(gc.enable)
            # Last before frame 0: every helper process is already started (none inherits it).
            grant, restore = request_realtime(priority)
            stack.callback(restore)
            if self.realtime_priority is not None and priority is None:
                grant = PriorityGrant(self.realtime_priority, "SCHED_OTHER", 0, False,
                                      "the 'spin' wait never sleeps: it runs at normal priority", "")  # fmt: skip
            if grant.requested is not None and not grant.granted:
                logger.warning("real-time priority not had: %s", grant.reason)
            start_ns, first, ready_after = self._start(shared, optics, period_ns)
            if control is not None:
                control[WriterWord.START] = start_ns
            self._refuse_slow_bench = False  # this bench has started a run: the later runs record, never refuse
            self._realtime_metadata = {
                "frame_cost": None if cost is None else cost.to_dict(),
                "budget_warning": budget_warning,
                # Where the processes ran: pinned, the loop (and a writer) on the first CPU and
                # the bench on the last; unpinned (None), wherever the kernel places them.
                "placement": {
                    "pinned": pin,
                    "loop_cpu": cpus[0] if pin else None,
                    "bench_cpu": bench_on,
                },
                "loop_cost_s": loop_cost,
                "loop_path": {"path": "python" if compiled is None else "compiled", "reason": path_reason},
                "start_ns": start_ns,
                "first_counter": first,
                "disturbance_writer": "bench process" if fold else "writer process",
                "priority": {
                    "loop": grant.to_dict(),
                    "bench": None if shared is None else shared.scheduling(),
                    "writer": None if control is None else {"priority": int(control[WriterWord.PRIORITY])},
                },
            }
            realtime = LoopTiming(
                disturbance_process=writer,
                disturbance_times=arrival,
                start_ns=start_ns,
                first_counter=first,
                ready_after_ns=ready_after,
                # Woken this long before the image is due (a twentieth of the period, at most
                # 300 us; above 1 kHz at least 50 us or a quarter period: a twentieth of 250 us
                # is within a wake-up's own lateness) and spinning from spin_margin_ns before.
                lead_ns=max(min(300_000, period_ns // 20), min(50_000, period_ns // 4)),
                margin_ns=spin_margin_ns(period_ns),
                loop_stall_ns=round(3e9 * loop_cost) + 100_000,
            )
            optics.poll_interval = min(0.0002, 0.02 / self.fs)
            # The loop wakes lead_ns before each frame is due: poll without sleeping
            # through that lead and as long again (at least WAKE_ALLOWANCE_NS: a camera's
            # publication is as late as its own wake-up), so a frame on time is caught at once.
            optics.spin_window = max(2 * realtime.lead_ns, WAKE_ALLOWANCE_NS) / 1e9
            reason = control_loop(self, optics, controller, calibration, telemetry, stop, realtime, compiled)
            # The runaway guard's word, if it had to act (module docstring of ttlqg._priority).
            said = self._realtime_metadata["priority"]
            said["loop_demoted"] = grant.granted and demoted()
            if shared is not None:  # the bench says 0 once its guard demoted it
                said["bench_demoted"] = said["bench"]["priority"] > 0 and shared.scheduling()["priority"] == 0
            self._realtime_metadata["thresholds_ns"] = realtime.thresholds(period_ns)
            if shared is not None and not shared.alive():
                if reason == "completed" or reason.startswith("BenchProcessError"):
                    reason = _death("bench", shared.exitcode, telemetry.n_done)  # the cause, not the symptom
            del arrival, control, realtime
        return reason

    def _wait_ready(
        self, shared: Any, optics: Any, writer: Any, control: NDArray | None
    ) -> tuple[FrameCost | None, str | None]:
        """The ready barrier: every process warm, or a clear error naming the one that is not.

        Returns the bench process's own frame cost and, when that misses the budget on a
        bench that is not refused (``refuse_slow_bench``), the warning the run records.
        """
        deadline = time.monotonic() + self.ready_timeout
        cost, warning = None, None
        if shared is not None:
            cost = shared.wait_ready(self.ready_timeout)
            shortfall = budget_shortfall(self.config, cost, self.headroom)
            what = f"the {self.config.detector_pixels} x {self.config.detector_pixels} {self.config.fidelity} bench"
            if shortfall is not None and self._refuse_slow_bench:
                raise BenchTooSlowError(
                    f"{what} cannot keep up at {self.fs:g} Hz on this machine: {shortfall}; "
                    f"{suggest(self.config, cost, self.headroom)}"
                )
            if shortfall is not None:
                warning = (
                    f"{what}'s process measured {shortfall} before this run; the bench was accepted "
                    f"({'by fit_to_machine' if self.bench_choice is not None else 'for this experiment'}), so "
                    "the run goes on and any frame it delivers late is a dropped frame with its cause"
                )
                logger.warning(warning)
        else:
            while int(optics.header[Word.STATE]) not in (DriverState.READY, DriverState.RUNNING):
                if time.monotonic() > deadline:
                    state = int(optics.header[Word.STATE])
                    raise BenchProcessError(
                        f"the camera driver of shared block {optics.name!r} was not ready within "
                        f"{self.ready_timeout:g} s (its state word stayed {state}, "
                        f"{DriverState(state).name if state in {s.value for s in DriverState} else 'unknown'})"
                    )
                time.sleep(0.002)
        if writer is not None:
            while not control[WriterWord.READY]:
                if not writer.is_alive():
                    raise BenchProcessError(_death("disturbance", writer.exitcode, 0))
                if time.monotonic() > deadline:
                    raise BenchProcessError(f"the disturbance process was not ready within {self.ready_timeout:g} s")
                time.sleep(0.002)
        return cost, warning

    def _start(self, shared: Any, optics: Any, period_ns: int) -> tuple[int, int, int]:
        """Frame 0 of the run: its exposure start, its camera counter and the read-out delay (ns).

        A driver that waits (the simulated bench) is asked to start a few frames from now;
        on a free-running camera the run starts on a frame a few periods after the latest.
        """
        lead_in = max(3 * period_ns, 30_000_000)
        if int(optics.header[Word.WAITS_FOR_START]) == 1:
            start_ns = time.monotonic_ns() + lead_in
            if shared is not None:
                shared.start(start_ns)
            else:
                optics.header[Word.START_REQUEST] = start_ns
            ready_after = round(1e9 * (self.config.exposure + self.config.readout_time))
            return start_ns, 0, ready_after
        frame = optics.get_frame()  # a free-running camera: its own grid
        counter, exposure_start, ready = frame.counter, frame.exposure_start_ns, frame.ready_ns
        ahead = -(-(time.monotonic_ns() + lead_in - exposure_start) // period_ns)
        return exposure_start + ahead * period_ns, counter + ahead, ready - exposure_start

    def _disturbance_lead_ns(self) -> int:
        """How long before each exposure start the disturbance process writes that frame's value.

        In the middle of the previous frame's read-out: no exposure is running, so the
        mirror may move, the control loop is idle (it waits for that image), and a sleep
        that overshoots, or a host stall of up to half the read-out plus the idle gap
        (3.5 ms at 100 Hz), still lands before the exposure. (Written 1 ms ahead, 0.8% of
        the writes came late, and each late one showed the previous frame's disturbance
        to the sensor: a tenth of the LQG's residual variance.)
        """
        period = round(1e9 / self.fs)
        exposure = round(1e9 * self.config.exposure)
        readout = round(1e9 * self.config.readout_time)
        return (period - exposure) - readout // 2 if readout else (period - exposure) // 2

    def _metadata(self, controller: Controller, started: str) -> dict:
        parameters: dict[str, Any] = {"name": controller.name, "type": type(controller).__name__}
        for attribute in ("gain", "leak", "K", "L"):
            if hasattr(controller, attribute):
                parameters[attribute] = np.asarray(getattr(controller, attribute)).tolist()
        if isinstance(controller, SelfTuning):  # every re-tune, switched or refused, with its reason
            parameters["initial"] = controller.initial.name
            parameters["running"] = controller.controller.name
            parameters["self_tuning"] = [event.to_dict() for event in controller.events]
        return {
            "controller": parameters,
            "schedule": self.schedule.describe(),
            "config": self.config.to_dict(),
            "duration": self.duration,
            "n_frames": self.n_frames,
            "offline": self.offline,
            "scheduling": self.scheduling,
            "disturbance_lead_ns": self._disturbance_lead_ns(),
            "fit_to_machine": None if self.bench_choice is None else self.bench_choice.to_dict(),
            # The simulated bench's shot-noise sampler (the bench process imports the same packages).
            "shot_noise_sampler": None if self._bench is None else self._bench.shot_noise_sampler,
            "headroom": self.headroom,
            "realtime": self._realtime_metadata,
            "software_version": __version__,
            "host": platform.node(),
            "start_utc": started,
            "calibration": None if self.calibration is None else self.calibration.summary(),
        }
