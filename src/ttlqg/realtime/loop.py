"""The control loop of an :class:`~ttlqg.realtime.Experiment`: one frame after another, offline or in real time.

:func:`control_loop` is the per-frame work the experiment's module docstring describes
(measure, control, clip, command, timestamp, attribute every drop); :class:`LoopTiming`
holds the real-time clock it keeps to; the mirror goes flat however the loop ends.
"""

from __future__ import annotations

import copy
import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .. import _validation as check
from ..controllers import Controller
from ..optics import Calibration
from ..optics.protocol import NOTE_HOST_STALL, Optics
from .clock import wait_until
from .compiled import CompiledController, compiled_loop
from .processes import _death, _stop_process
from .telemetry import (
    CLIPPED,
    CRITERION_BEFORE_FIRST,
    CRITERION_COMMAND_LATE,
    CRITERION_COMPUTED_LONG,
    CRITERION_IMAGE_LATE,
    CRITERION_MISSED,
    CRITERION_PICKED_UP_LATE,
    CRITERION_SKIPPED,
    CRITERION_WOKE_LATE,
    DROP_BENCH,
    DROP_HOST,
    DROP_LOOP,
    DROP_STARTUP,
    DROPPED,
    NONFINITE,
    Telemetry,
)

if TYPE_CHECKING:
    from .experiment import Experiment

__all__ = ["control_loop", "LoopTiming"]


@dataclass(frozen=True)
class LoopTiming:
    """The real-time loop's clock and its partners, fixed when frame 0 is scheduled.

    Attributes
    ----------
    disturbance_process : multiprocessing.Process or None
        The disturbance writer (None when the bench folds the disturbance in).
    disturbance_times : ndarray or None
        Where the writer records when each frame's disturbance landed (ns).
    start_ns, first_counter : int
        Monotonic time of frame 0's exposure start, and the bench's frame counter then.
    ready_after_ns : int
        Exposure start to image ready, ns.
    lead_ns, margin_ns : int
        The loop wakes ``lead_ns`` before a frame is due; ``margin_ns`` is the sleep's
        allowance before spinning (:func:`ttlqg.realtime.wait_until`).
    loop_stall_ns : int
        A wake-up later than this was the host's stall, not the loop's own cost.
    """

    disturbance_process: Any
    disturbance_times: NDArray | None
    start_ns: int
    first_counter: int
    ready_after_ns: int
    lead_ns: int
    margin_ns: int
    loop_stall_ns: int

    def thresholds(self, period_ns: int) -> dict[str, int]:
        """The attribution tests' thresholds (ns) at this period: the loop's and the run's metadata's one source.

        ``image_late``: an image later than this after its exposure start came late;
        ``stalled``: a wait, or a pick-up, later than this lost its CPU (half the slack
        after the read-out: longer, and the deadline cannot be made); ``computed_long``:
        :attr:`loop_stall_ns`.
        """
        stalled = (period_ns - self.ready_after_ns) // 2
        return {"image_late": self.ready_after_ns + stalled, "stalled": stalled, "computed_long": self.loop_stall_ns}


def control_loop(
    experiment: Experiment,
    optics: Optics,
    controller: Controller,
    calibration: Calibration,
    telemetry: Telemetry,
    stop: dict,
    realtime: LoopTiming | None,
    compiled: CompiledController | None = None,
) -> str:
    """Run an experiment's frames through ``controller``: measure, control, clip, command, timestamp.

    Offline (``realtime=None``) each frame is computed on the bench's simulated clock; in
    real time the loop keeps to ``realtime``'s schedule and attributes every dropped frame
    (the bench late, the host stalled, the loop late, the start-up). The mirror goes flat
    however the loop ends, and the telemetry holds every frame done.

    Parameters
    ----------
    experiment : Experiment
        The run: its schedule, duration and frame rate.
    optics : Optics
        The bench (simulated, shared memory, or a lab's).
    controller : Controller
        What closes the loop; reset first.
    calibration : Calibration
        The bench's linear measurement of the modes.
    telemetry : Telemetry
        Where every frame is recorded (preallocated).
    stop : dict
        Set by the signal handlers (``stop["signal"]``): the loop ends at the next frame.
    realtime : LoopTiming or None
        The real-time clock and partner processes; None runs offline.
    compiled : CompiledController, optional
        In real time on a shared-memory bench: the controller's compiled form, whose frames
        then run on the compiled path (:func:`ttlqg.realtime.compiled.compiled_loop`, the
        same frames, drops and attribution as this function's); None, this function's.

    Returns
    -------
    str
        Why the loop ended: ``"completed"``, or the reason it stopped early (a signal, a
        process's death, a non-finite measurement or command, the controller's error).
    """
    n_modes = len(calibration.modes)
    measure = calibration.linear_measurement(np.float32)
    coefficients = np.empty(n_modes, dtype=np.float32)
    warm = np.empty(n_modes, dtype=np.float32)
    last_image = np.zeros(optics.frame_shape, dtype=np.float32)
    correction = np.zeros(n_modes)
    disturbance = np.zeros(n_modes)
    limit = optics.max_command
    period = round(1e9 / experiment.fs)
    _flat(optics, calibration)
    controller.reset()
    predict = getattr(controller, "predict", None)  # optional: a frame without measurement
    # Optional too: a controller that advances by each frame's measured interval (ttlqg.TimingAwareLQG).
    step_timed = getattr(controller, "step_timed", None)
    predict_timed = getattr(controller, "predict_timed", None)
    nominal = period * 1e-9
    stands_at: int | None = None  # the exposure start (ns) the controller's estimate has reached
    # Optional too: a controller told each frame's delay mode (ttlqg.ModeDependentLQG): the mode is
    # how old the newest command was when the exposure began, from when each command was written
    # (a prediction written after a late command counts for the frame it was made for).
    step_mode = getattr(controller, "step_mode", None)
    mode_for = getattr(controller, "mode_for", None)
    if step_mode is None or mode_for is None:
        step_mode = None
    written = np.zeros(experiment.n_frames + 1, dtype=np.int64)
    reason = "completed"
    next_frame = 0  # the frame the controller's next step is for
    base = realtime.first_counter if realtime is not None else None  # offline: this run's first frame
    woke_late = 0  # how late the loop's last wait returned (ns): a host stall when long
    if realtime is not None:
        limits = realtime.thresholds(period)
        stalled = limits["stalled"]  # a process that lost its CPU this long cannot make its deadline
        image_late, computed_stall = limits["image_late"], limits["computed_long"]
        writer = realtime.disturbance_process

    def advance(row: int) -> str | None:
        """Frame ``row`` gets no measurement: the controller predicts over it (or holds).

        A timed controller predicts over the nominal interval (the frame's own exposure start
        never reached the loop); its clock moves on by that much.
        """
        nonlocal stands_at
        if predict_timed is not None:
            try:
                command = predict_timed(nominal)
            except Exception as error:
                return f"controller raised {type(error).__name__} at frame {row}: {error}"
            if stands_at is not None:
                stands_at += period
            if not np.all(np.isfinite(command)):
                return f"non-finite command at frame {row}"
            correction[:2] = np.clip(command, -limit, limit)
        elif predict is not None:
            try:
                command = predict()
            except Exception as error:
                return f"controller raised {type(error).__name__} at frame {row}: {error}"
            if not np.all(np.isfinite(command)):
                return f"non-finite command at frame {row}"
            correction[:2] = np.clip(command, -limit, limit)
        if row < experiment.n_frames:
            telemetry.command[row] = correction[:2]
        return None

    try:
        if compiled is not None and realtime is not None:
            return compiled_loop(experiment, optics, compiled, calibration, telemetry, stop, realtime)
        while telemetry.n_done < experiment.n_frames:
            if stop["signal"]:
                return f"interrupted by {stop['signal']}"
            if realtime is None:
                k = telemetry.n_done
                disturbance[:2] = experiment.disturbance[k]
                optics.set_dm("disturbance", disturbance)
            else:
                if writer is not None and not writer.is_alive():
                    return _death("disturbance", writer.exitcode, telemetry.n_done)
                # Sleep until just before the next frame is due, then poll.
                due = realtime.start_ns + telemetry.n_done * period + realtime.ready_after_ns
                woke_late = wait_until(due - realtime.lead_ns, experiment.scheduling, margin_ns=realtime.margin_ns)
                # Warm the cache: the measurement matrix (2 MB at 320 x 320) is evicted
                # by the bench's transforms between frames, and read cold it costs
                # 5-8x its warm time; one product on the last image, while waiting,
                # brings it back before the frame arrives.
                measure(last_image, out=warm)
            frame = optics.get_frame()
            wall = time.monotonic_ns()
            if base is None:
                base = frame.counter
            if frame.counter < base:  # a free-running camera's frame from before this run
                continue
            k = frame.counter - base
            if k > telemetry.n_done:  # published frames the loop missed: a host stall if it woke late
                host = realtime is not None and woke_late > stalled
                threshold = stalled if realtime is not None else 0
                _missed(experiment, telemetry, k, frame, DROP_HOST if host else DROP_LOOP, woke_late, threshold)
            if k >= experiment.n_frames:
                telemetry.n_done = experiment.n_frames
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
            telemetry.wake_late_ns[k] = woke_late
            image = frame.image if frame.image.dtype == np.float32 else frame.image.astype(np.float32)
            measure(image, out=coefficients)
            measured = time.monotonic_ns()
            last_image = image
            # The loop's own time is the latency it publishes: the cheap check (float32).
            if not check.sum_is_finite(coefficients):
                telemetry.flags[k] |= NONFINITE
                _record(experiment, telemetry, k, frame, coefficients, correction, realtime, wall, measured, measured)
                return f"non-finite measurement at frame {k}"
            try:
                if step_timed is not None:  # the interval since the exposure its estimate stands at
                    start = frame.exposure_start_ns
                    elapsed = nominal if stands_at is None else (start - stands_at) * 1e-9
                    stands_at = start
                    command = step_timed(coefficients[:2].astype(np.float64), max(elapsed, 1e-9))
                elif step_mode is not None:
                    mode = mode_for(_transport(written, k, frame.exposure_start_ns))
                    command = step_mode(coefficients[:2].astype(np.float64), mode)
                else:
                    command = controller.step(coefficients[:2].astype(np.float64))
            except Exception as error:
                return f"controller raised {type(error).__name__} at frame {k}: {error}"
            # Tip and tilt as floats: checked and clipped in Python, cheaper than the
            # numpy calls on two numbers.
            values = np.asarray(command, dtype=np.float64)
            if values.shape != (2,):
                _record(experiment, telemetry, k, frame, coefficients, correction, realtime, wall, measured, measured)
                return f"controller returned a command of shape {values.shape} at frame {k}, expected (2,)"
            tip, tilt = values.tolist()
            if not (math.isfinite(tip) and math.isfinite(tilt)):
                telemetry.flags[k] |= NONFINITE
                _record(experiment, telemetry, k, frame, coefficients, correction, realtime, wall, measured, measured)
                return f"non-finite command at frame {k}"
            clipped_tip, clipped_tilt = min(max(tip, -limit), limit), min(max(tilt, -limit), limit)
            if clipped_tip != tip or clipped_tilt != tilt:
                telemetry.flags[k] |= CLIPPED
            correction[0], correction[1] = clipped_tip, clipped_tilt
            optics.set_dm("correction", correction)
            commanded = time.monotonic_ns()
            _record(experiment, telemetry, k, frame, coefficients, correction, realtime, wall, measured, commanded)
            written[k] = telemetry.command_ns[k]
            next_frame = k + 1
            if realtime is not None and commanded > frame.exposure_start_ns + period:
                # The command missed frame k + 1: drop that frame (paper, 3.4), and give
                # the mirror the controller's prediction for it now, so frame k + 2
                # sees the command it would have had.
                if k + 1 < experiment.n_frames:
                    readout = frame.ready_ns - frame.exposure_start_ns
                    if readout > image_late:  # the image itself came late
                        cause = DROP_HOST if frame.note & NOTE_HOST_STALL else DROP_BENCH
                        test = (CRITERION_IMAGE_LATE, readout, image_late)
                    else:
                        # The host's when the loop lost its CPU somewhere; the test that
                        # fired by the widest margin is the one recorded.
                        tests = (
                            (CRITERION_WOKE_LATE, woke_late, stalled),
                            (CRITERION_PICKED_UP_LATE, wall - frame.ready_ns, stalled),
                            (CRITERION_COMPUTED_LONG, commanded - wall, computed_stall),
                        )
                        fired = [t for t in tests if t[1] > t[2]]
                        if fired:
                            cause, test = DROP_HOST, max(fired, key=lambda t: t[1] - t[2])
                        else:
                            late_by = commanded - frame.exposure_start_ns
                            cause, test = DROP_LOOP, (CRITERION_COMMAND_LATE, late_by, period)
                    telemetry.attribute(k + 1, cause, *test)
                failure = advance(k + 1)
                if failure:
                    return failure
                optics.set_dm("correction", correction)
                written[k + 1] = time.monotonic_ns()
                next_frame = k + 2
    except Exception as error:
        reason = f"{type(error).__name__}: {error}"
    finally:
        if realtime is not None and realtime.disturbance_process is not None:
            # The disturbance channel belongs to its process: stop it before the flat.
            _stop_process(realtime.disturbance_process)
        _flat(optics, calibration)
    return reason

def _transport(written: NDArray, k: int, exposure_start_ns: int, oldest: int = 8) -> int:
    """How many frames old the newest command written before exposure ``k`` began is (0: none in ``oldest``)."""
    for j in range(k - 1, max(k - 1 - oldest, -1), -1):
        if 0 < written[j] <= exposure_start_ns:
            return k - j
    return 0


def _missed(
    experiment: Experiment, telemetry: Telemetry, k: int, frame: Any, loop: int, woke_late: int, stalled: int
) -> None:
    """Rows ``n_done .. k - 1`` never reached the loop: flag them dropped, each with its cause.

    The camera says how many frames it skipped just before ``frame`` and why
    (``Frame.skipped``, ``Frame.note``); the rows before those it published, and the
    loop missed them: ``loop`` is their cause (``DROP_HOST`` when the loop woke late, by
    ``woke_late`` ns against ``stalled``, ``DROP_LOOP`` otherwise, counted as start-up
    before the loop's first frame).
    """
    first = telemetry.n_done
    skipped_from = max(first, k - frame.skipped)
    camera = DROP_HOST if frame.note & NOTE_HOST_STALL else DROP_BENCH
    for missed in range(first, min(k, experiment.n_frames)):
        telemetry.flags[missed] |= DROPPED
        telemetry.frame[missed] = missed
        if telemetry.drop_cause[missed]:
            continue  # a late command's drop, already attributed
        if missed >= skipped_from:
            telemetry.attribute(missed, camera, CRITERION_SKIPPED, frame.skipped, 0)
        elif first == 0 and loop == DROP_LOOP:  # published before the loop's first frame: the start-up's
            telemetry.attribute(missed, DROP_STARTUP, CRITERION_BEFORE_FIRST, woke_late, stalled)
        elif loop == DROP_HOST:
            telemetry.attribute(missed, DROP_HOST, CRITERION_WOKE_LATE, woke_late, stalled)
        else:
            telemetry.attribute(missed, DROP_LOOP, CRITERION_MISSED, woke_late, stalled)

def _record(
    experiment: Experiment,
    telemetry: Telemetry,
    k: int,
    frame: Any,
    coefficients: NDArray,
    correction: NDArray,
    realtime: LoopTiming | None,
    received: int,
    measured: int,
    commanded: int,
) -> None:
    telemetry.frame[k] = k
    telemetry.exposure_start_ns[k] = frame.exposure_start_ns
    telemetry.image_ready_ns[k] = frame.ready_ns
    if realtime is None:  # offline: the bench's simulated clock plus the real compute time
        telemetry.received_ns[k] = frame.ready_ns
        telemetry.measured_ns[k] = frame.ready_ns + (measured - received)
        telemetry.command_ns[k] = frame.ready_ns + (commanded - received)
        telemetry.disturbance_ns[k] = frame.exposure_start_ns
    else:
        telemetry.received_ns[k] = received
        telemetry.measured_ns[k] = measured
        telemetry.command_ns[k] = commanded
        times = realtime.disturbance_times
        telemetry.disturbance_ns[k] = frame.exposure_start_ns if times is None else times[k]
    telemetry.bench_compute_ns[k] = frame.compute_ns
    telemetry.bench_noise_ns[k] = frame.noise_ns
    telemetry.measurement[k] = coefficients
    telemetry.command[k] = correction[:2]
    telemetry.disturbance[k] = experiment.disturbance[k]
    telemetry.n_done = k + 1


def _warm_loop(calibration: Calibration, controller: Controller, frame_shape: tuple[int, int]) -> float:
    """Run the loop's per-frame work on a copy of the controller; return its warm cost (s, the worst of 25).

    The first products and steps of a fresh process are several times slower than warm
    ones (caches, lazily allocated pages); done here they stay out of frame 0.
    """
    measure = calibration.linear_measurement(np.float32)
    image = np.zeros(frame_shape, dtype=np.float32)
    out = np.empty(len(calibration.modes), dtype=np.float32)
    twin = copy.deepcopy(controller)
    worst = 0
    for _ in range(25):
        started = time.perf_counter_ns()
        measure(image, out=out)
        twin.step(out[:2].astype(np.float64))
        worst = max(worst, time.perf_counter_ns() - started)
    return worst / 1e9


def _flat(optics: Optics, calibration: Calibration) -> None:
    zero = np.zeros(len(calibration.modes))
    for channel in ("correction", "disturbance", "calibration"):
        optics.set_dm(channel, zero)
    optics.set_dm("flat", calibration.best_flat)
