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
  (:class:`~ttlqg.optics.SharedBench`) and a disturbance process writes the schedule at
  each frame's exposure start, both on the common clock; the control loop runs in the
  calling process. An iteration whose command lands after the next exposure has begun
  drops the next frame, so the loop stays on the discrete-time grid (paper, 3.4). The
  controller steps over every frame it does not measure with its ``predict()`` where it
  has one (an LQG's time update, whose command goes to the mirror at once), so its model
  stays on the frame grid too.

Safety: on a normal end, a controller exception, a non-finite measurement or command,
SIGINT or SIGTERM, or the death of a process, the mirror goes back to the best flat
(correction, disturbance and calibration channels zeroed), the processes stop, the
telemetry of every completed frame is kept (and saved when a path is given) and the
result says why the run ended.
"""

from __future__ import annotations

import contextlib
import datetime
import logging
import multiprocessing
import os
import platform
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import _validation as check
from ..controllers import Controller
from ..errors import ParameterError, ShapeError
from ..optics import BenchConfig, Calibration, FastSensor, SimulatedBench, align, calibrate, check_alignment
from ..optics.fast import sidelobe_geometry
from ..optics.protocol import Optics
from .clock import SCHEDULING_MODES, wait_until
from .schedules import Schedule
from .telemetry import CLIPPED, DROPPED, NONFINITE, ExperimentResult, Telemetry

__all__ = ["Experiment"]

logger = logging.getLogger(__name__)


class Experiment:
    """A FAST-bench experiment (module docstring).

    Parameters
    ----------
    schedule : Schedule
        Disturbance per frame (absolute tip/tilt).
    duration : float
        Seconds of closed loop.
    config : BenchConfig, optional
        The simulated bench (default SEAL-like); ignored when ``optics`` is given.
    optics : Optics, optional
        A lab's own optics (then ``calibration`` is required and the run is real time on it).
    calibration : Calibration, optional
        Skip alignment and calibration and use this one.
    offline : bool, optional
        Run offline on the simulated bench (default) or in real time.
    scheduling : {"sleep-spin", "spin"}, optional
        How real-time processes wait for their deadlines.
    pin_cpus : bool, optional
        Real time on Linux: the bench process on the last CPU, the control loop and the
        disturbance process on the first (default False).
    verify_alignment : bool, optional
        Run the alignment check before each run (default True).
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
    ):
        if not isinstance(schedule, Schedule):
            raise ParameterError(f"schedule must be a ttlqg.realtime Schedule, got {type(schedule).__name__}")
        if scheduling not in SCHEDULING_MODES:
            raise ParameterError(f"scheduling must be one of {SCHEDULING_MODES}, got {scheduling!r}")
        if optics is not None and calibration is None:
            raise ParameterError("an Experiment on your own optics needs its calibration")
        self.schedule = schedule
        self.config = config or BenchConfig()
        self.fs = float(self.config.frame_rate)
        self.duration = check.positive(duration, "duration")
        self.n_frames = max(1, round(self.duration * self.fs))
        self.offline = bool(offline) and optics is None
        self.scheduling = scheduling
        self.verify_alignment = verify_alignment
        self.pin_cpus = bool(pin_cpus)
        self._external = optics
        self._bench = SimulatedBench(self.config) if optics is None else None
        self.calibration = calibration
        self.disturbance = schedule.values(self.n_frames, self.fs)

    def prepare(self) -> Calibration:
        """Align and calibrate on the simulated bench (once), or run the alignment check."""
        optics = self._external or self._bench
        if self.calibration is None:
            geometry = sidelobe_geometry(self.config)
            best = align(optics, geometry).best_flat
            self.calibration = calibrate(optics, FastSensor(geometry), best)
        elif self.verify_alignment:
            self.calibration = check_alignment(optics, self.calibration)
        return self.calibration

    def run(self, controller: Controller, *, output: str | Path | None = None) -> ExperimentResult:
        """Run the loop with ``controller``; save the telemetry to ``output`` if given.

        Returns
        -------
        ExperimentResult
            ``reason`` is ``"completed"`` or why the run stopped.
        """
        if controller.n_inputs != 2 or controller.n_measurements != 2:
            raise ShapeError(f"controller must take and return tip/tilt (2 values), got {controller.n_inputs}")
        calibration = self.prepare()
        started = datetime.datetime.now(datetime.timezone.utc).isoformat()
        telemetry = Telemetry(self.n_frames, len(calibration.modes))
        with _signals_to_flag() as stop:
            if self.offline:
                reason = self._loop(self._bench, controller, calibration, telemetry, stop, realtime=None)
            else:
                reason = self._run_realtime(controller, calibration, telemetry, stop)
        result = ExperimentResult(telemetry.arrays(), reason, self._metadata(controller, started), self.fs)
        if output is not None:
            result.save(output)
        if reason != "completed":
            logger.warning("experiment ended early: %s", reason)
        return result

    # ------------------------------------------------------------------ loops

    def _loop(
        self,
        optics: Optics,
        controller: Controller,
        calibration: Calibration,
        telemetry: Telemetry,
        stop: dict,
        realtime: dict | None,
    ) -> str:
        n_modes = len(calibration.modes)
        measure = calibration.linear_measurement(np.float32)
        coefficients = np.empty(n_modes, dtype=np.float32)
        warm = np.empty(n_modes, dtype=np.float32)
        last_image = np.zeros(optics.frame_shape, dtype=np.float32)
        correction = np.zeros(n_modes)
        disturbance = np.zeros(n_modes)
        limit = optics.max_command
        period = round(1e9 / self.fs)
        _flat(optics, calibration)
        controller.reset()
        predict = getattr(controller, "predict", None)  # optional: a frame without measurement
        reason = "completed"
        next_frame = 0  # the frame the controller's next step is for
        base = 0 if realtime is not None else None  # offline: rows count from this run's first frame

        def advance(row: int) -> str | None:
            """Frame ``row`` gets no measurement: the controller predicts over it (or holds)."""
            if predict is not None:
                try:
                    command = predict()
                except Exception as error:
                    return f"controller raised {type(error).__name__} at frame {row}: {error}"
                if not np.all(np.isfinite(command)):
                    return f"non-finite command at frame {row}"
                correction[:2] = np.clip(command, -limit, limit)
            if row < self.n_frames:
                telemetry.command[row] = correction[:2]
            return None

        try:
            while telemetry.n_done < self.n_frames:
                if stop["signal"]:
                    return f"interrupted by {stop['signal']}"
                if realtime is not None:
                    if not realtime["disturbance_process"].is_alive():
                        return _death("disturbance", realtime["disturbance_process"].exitcode, telemetry.n_done)
                else:
                    k = telemetry.n_done
                    disturbance[:2] = self.disturbance[k]
                    optics.set_dm("disturbance", disturbance)
                if realtime is not None:  # sleep until just before the next frame is due, then poll
                    due = realtime["start_ns"] + telemetry.n_done * period + realtime["ready_after_ns"]
                    wait_until(due - realtime["lead_ns"], self.scheduling, margin_ns=realtime["margin_ns"])
                    # Warm the cache: the measurement matrix (2 MB at 320 x 320) is evicted
                    # by the bench's transforms between frames, and read cold it costs
                    # 5-8x its warm time; one product on the last image, while waiting,
                    # brings it back before the frame arrives.
                    measure(last_image, out=warm)
                frame = optics.get_frame()
                if base is None:
                    base = frame.counter
                k = frame.counter - base
                for missed in range(telemetry.n_done, min(k, self.n_frames)):  # frames the loop never saw
                    telemetry.flags[missed] |= DROPPED
                    telemetry.frame[missed] = missed
                if k >= self.n_frames:
                    telemetry.n_done = self.n_frames
                    break
                if k < next_frame:  # dropped to get back on the grid after a late command
                    telemetry.flags[k] |= DROPPED
                    telemetry.frame[k] = k
                    telemetry.n_done = k + 1
                    continue
                while next_frame < k:  # frames that went by unseen: the controller steps over them
                    failure = advance(next_frame)
                    if failure:
                        return failure
                    next_frame += 1
                wall = time.monotonic_ns()
                image = frame.image if frame.image.dtype == np.float32 else frame.image.astype(np.float32)
                measure(image, out=coefficients)
                measured = time.monotonic_ns()
                last_image = image
                if not np.all(np.isfinite(coefficients)):
                    telemetry.flags[k] |= NONFINITE
                    self._record(telemetry, k, frame, coefficients, correction, realtime, measured, measured, wall)
                    return f"non-finite measurement at frame {k}"
                try:
                    command = controller.step(coefficients[:2].astype(np.float64))
                except Exception as error:
                    return f"controller raised {type(error).__name__} at frame {k}: {error}"
                if not np.all(np.isfinite(command)):
                    telemetry.flags[k] |= NONFINITE
                    self._record(telemetry, k, frame, coefficients, correction, realtime, measured, measured, wall)
                    return f"non-finite command at frame {k}"
                clipped = np.clip(command, -limit, limit)
                if np.any(clipped != command):
                    telemetry.flags[k] |= CLIPPED
                correction[:2] = clipped
                optics.set_dm("correction", correction)
                commanded = time.monotonic_ns()
                self._record(telemetry, k, frame, coefficients, correction, realtime, measured, commanded, wall)
                next_frame = k + 1
                if realtime is not None and commanded > frame.exposure_start_ns + period:
                    # The command missed frame k + 1: drop that frame (paper, 3.4), and give
                    # the mirror the controller's prediction for it now, so frame k + 2
                    # sees the command it would have had.
                    failure = advance(k + 1)
                    if failure:
                        return failure
                    optics.set_dm("correction", correction)
                    next_frame = k + 2
        except Exception as error:
            reason = f"{type(error).__name__}: {error}"
        finally:
            if realtime is not None:  # the disturbance channel belongs to its process: stop it first
                _stop_process(realtime["disturbance_process"])
            _flat(optics, calibration)
        return reason

    def _record(
        self,
        telemetry: Telemetry,
        k: int,
        frame: Any,
        coefficients: NDArray,
        correction: NDArray,
        realtime: dict | None,
        measured: int,
        commanded: int,
        wall: int,
    ) -> None:
        telemetry.frame[k] = k
        telemetry.exposure_start_ns[k] = frame.exposure_start_ns
        telemetry.image_ready_ns[k] = frame.ready_ns
        if realtime is None:  # offline: the bench's simulated clock plus the real compute time
            telemetry.measured_ns[k] = frame.ready_ns + (measured - wall)
            telemetry.command_ns[k] = frame.ready_ns + (commanded - wall)
            telemetry.disturbance_ns[k] = frame.exposure_start_ns
        else:
            telemetry.measured_ns[k] = measured
            telemetry.command_ns[k] = commanded
            telemetry.disturbance_ns[k] = realtime["disturbance_times"][k]
        telemetry.measurement[k] = coefficients
        telemetry.command[k] = correction[:2]
        telemetry.disturbance[k] = self.disturbance[k]
        telemetry.n_done = k + 1

    def _run_realtime(self, controller: Controller, calibration: Calibration, telemetry: Telemetry, stop: dict) -> str:
        if self._external is not None:
            raise ParameterError(
                "real-time runs on your own optics need a disturbance channel writer: not supported yet"
            )
        from multiprocessing import shared_memory

        from ..optics.shared import SharedBench

        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # inherited by the spawned processes
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        times = shared_memory.SharedMemory(create=True, size=8 * self.n_frames)
        period_ns = round(1e9 / self.fs)
        process = None
        try:
            cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
            pin = self.pin_cpus and len(cpus) >= 2
            with SharedBench(self.config, start_delay=2.0, cpu=cpus[-1] if pin else None) as shared:
                if pin:
                    previous_affinity = set(cpus)
                    os.sched_setaffinity(0, {cpus[0]})  # the control loop (and its spawned helper)
                optics = shared.optics(spin=self.scheduling == "spin")
                _flat(optics, calibration)
                context = multiprocessing.get_context("spawn")
                process = context.Process(
                    target=_disturbance_main,
                    args=(
                        shared.name,
                        self.config.modes,
                        self.config.max_command,
                        self.disturbance,
                        shared.start_ns,
                        self.fs,
                        times.name,
                        self._disturbance_lead_ns(),
                    ),
                    name="ttlqg-disturbance",
                    daemon=True,
                )
                process.start()
                arrival = np.ndarray((self.n_frames,), dtype=np.int64, buffer=times.buf)
                realtime = {
                    "disturbance_process": process,
                    "disturbance_times": arrival,
                    "start_ns": shared.start_ns,
                    "ready_after_ns": round(1e9 * (self.config.exposure + self.config.readout_time)),
                    "lead_ns": min(300_000, period_ns // 20),
                    "margin_ns": min(1_000_000, period_ns // 10),
                }
                optics._poll = min(0.0002, 0.02 / self.fs)
                # The loop wakes lead_ns before each frame is due: poll without sleeping
                # through that lead and as long again, so a frame on time is caught at once.
                optics.spin_window = 2 * realtime["lead_ns"] / 1e9
                from threadpoolctl import threadpool_limits

                # Three BLAS thread pools on two cores stall for milliseconds: one thread each.
                with threadpool_limits(limits=1):
                    reason = self._loop(optics, controller, calibration, telemetry, stop, realtime)
                if not shared.alive() and (reason == "completed" or reason.startswith("BenchProcessError")):
                    reason = _death("bench", shared.exitcode, telemetry.n_done)  # the cause, not the symptom
                if pin:
                    os.sched_setaffinity(0, previous_affinity)
                del arrival, realtime
        finally:
            if process is not None:
                _stop_process(process)
            times.close()
            times.unlink()
        return reason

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
        from .. import __version__

        parameters: dict[str, Any] = {"name": controller.name, "type": type(controller).__name__}
        for attribute in ("gain", "leak", "K", "L"):
            if hasattr(controller, attribute):
                parameters[attribute] = np.asarray(getattr(controller, attribute)).tolist()
        return {
            "controller": parameters,
            "schedule": self.schedule.describe(),
            "config": self.config.to_dict(),
            "duration": self.duration,
            "n_frames": self.n_frames,
            "offline": self.offline,
            "scheduling": self.scheduling,
            "disturbance_lead_ns": self._disturbance_lead_ns(),
            "software_version": __version__,
            "host": platform.node(),
            "start_utc": started,
            "calibration": None if self.calibration is None else self.calibration.to_dict(),
        }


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


def _flat(optics: Optics, calibration: Calibration) -> None:
    zero = np.zeros(len(calibration.modes))
    for channel in ("correction", "disturbance", "calibration"):
        optics.set_dm(channel, zero)
    optics.set_dm("flat", calibration.best_flat)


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
    start_ns: int,
    fs: float,
    times_name: str,
    lead: int,
) -> None:
    """The disturbance process: frame k's value at its exposure start on the common clock."""
    from multiprocessing import shared_memory

    from ..optics.shared import SharedMemoryOptics

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the control process decides when to stop
    optics = SharedMemoryOptics(name, modes, max_command)
    block = shared_memory.SharedMemory(name=times_name)
    arrival = np.ndarray((values.shape[0],), dtype=np.int64, buffer=block.buf)
    period = round(1e9 / fs)
    margin = 0  # sleep only, early enough to absorb its overshoot
    command = np.zeros(len(modes))
    try:
        for k in range(values.shape[0]):
            # A helper never spins for long: on two cores only the control loop may.
            wait_until(start_ns + k * period - lead, "sleep-spin", margin_ns=margin)  # just before the exposure
            command[:2] = values[k]
            optics.set_dm("disturbance", command)
            arrival[k] = time.monotonic_ns()
    finally:
        del arrival
        block.close()
        optics.close()
