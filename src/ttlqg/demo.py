"""The paper's experiment (section 4) end to end on the simulated FAST bench: ``ttlqg demo``.

1. Bench start-up: alignment by grid search, calibration, linearity check.
2. Open-loop acquisition (offline, the paper's 100 s) with an injected atmosphere plus
   vibrations, and identification of the disturbance model.
3. The loop delay, measured in real time with a random step sequence
   (:mod:`ttlqg.realtime.delay`), used in the LQG design.
4. Closed-loop runs in real time on the same disturbance schedule (a realisation the
   identification never saw): open loop, integrator (per-axis gains chosen by predicted
   variance, with a 6 dB gain margin), LQG.
5. Residual RMS, improvement ratios, predicted vs achieved variance, dropped frames,
   latency.

:func:`run_demo` computes and returns a :class:`DemoResult`, which holds every run and
the numbers the report shows; it writes nothing but, when asked, each run's telemetry
as it runs (so a run that fails leaves it). :func:`ttlqg.report.write_demo` writes the
rest into one folder: figures, the model, the calibration, ``summary.json`` and
``report.html``.
"""

from __future__ import annotations

import datetime
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from . import __version__
from .analysis import best_integrator, predicted_variance, variance_standard_error
from .controllers import LQG, Controller, Integrator, OpenLoop
from .disturbance import AXIS_NAMES, Atmosphere, AxisModel, DisturbanceModel, Vibration
from .errors import TtlqgError
from .identification import IdentificationResult, identify
from .models import StateSpace
from .optics import BenchConfig, Calibration, SimulatedBench, bring_up
from .optics.align import AlignmentResult
from .optics.budget import BenchChoice, fit_bench
from .optics.linearity import LinearityResult
from .realtime import Experiment, NoDisturbance, StepSequence, Stochastic, estimate_delay
from .realtime.delay import DelayEstimate
from .realtime.telemetry import ExperimentResult
from .self_tuning import SelfTuning
from .simulate import replay
from .spectra import empirical_rejection_transfer

ACQUISITION_FILE = "openloop_acquisition.h5"
"""The open-loop acquisition's telemetry file, in the demo's folder."""
DELAY_FILE = "delay_steps.h5"
"""The delay measurement's telemetry file."""

__all__ = [
    "DemoError",
    "DemoSettings",
    "DemoResult",
    "ControllerRun",
    "injected_disturbance",
    "measured_mean_square",
    "run_demo",
]


class DemoError(TtlqgError, RuntimeError):
    """A stage of the demo failed; the message says which and why."""


@dataclass(frozen=True)
class DemoSettings:
    """What the demo runs.

    Attributes
    ----------
    bench : BenchConfig
        The simulated bench: the SEAL-like optics on a 160 x 160 detector (30 pupil
        pixels) by default, ``quick`` 128 x 128. The 320 x 320 bench takes ~5 ms of the
        10 ms frame to simulate on one core of a 2-core VM, and host stalls then make
        enough of its frames late to drop 0.5-2% of them; at 160 x 160 (2 ms) the
        real-time runs measure the controllers, not the simulator.
    open_loop_seconds : float
        Open-loop acquisition for identification (offline).
    closed_loop_seconds : float
        Each real-time closed-loop run.
    delay_seconds : float
        The real-time step-sequence run that measures the delay.
    settle_seconds : float
        Start of each closed-loop run left out of the statistics (the loop converging
        from a zero state onto a disturbance already under way).
    n_vibrations : int or "auto"
        Vibrations per axis for :func:`ttlqg.identify` (the paper fixed them to match the
        injected model; ``"auto"`` chooses by BIC).
    ar_order : int or "auto"
        Order of the atmosphere's AR model.
    refine : bool
        Refine the identification by the time-domain likelihood (:func:`ttlqg.identify`).
    seed : int
        Seed of the injected disturbance (acquisition ``seed``, closed loop ``seed + 1``).
    scheduling : {"sleep-spin", "spin"}
        How the real-time loop waits for its deadlines.
    pin_cpus : bool
        Pin the bench and control processes to separate CPUs.
    fit_to_machine : bool
        Measure the bench's frame cost here first and run the largest bench that keeps
        up in real time (:func:`ttlqg.optics.fit_bench`; the choice is in the report).
    realtime : bool
        Run the delay measurement and the closed loops in real time (the demo's point);
        False runs them offline on the bench's simulated clock (deterministic: for tests
        of the physics).
    quick : bool
        The short version (about a minute), for tests and a first look.
    self_tune : bool
        Run the self-tuning loop too (:class:`ttlqg.SelfTuning`): the closed-loop run again,
        starting from the integrator and re-tuning an LQG from its own telemetry, as on sky.
    tune_interval_seconds : float
        Seconds between its re-tunes (each identifies from the interval before it).
    """

    bench: BenchConfig = field(default_factory=lambda: BenchConfig(pupil_pixels=30, detector_pixels=160))
    open_loop_seconds: float = 100.0
    closed_loop_seconds: float = 30.0
    delay_seconds: float = 5.0
    settle_seconds: float = 1.0
    n_vibrations: int | str = "auto"
    ar_order: int | str = 2
    refine: bool = True
    seed: int = 1
    scheduling: str = "sleep-spin"
    pin_cpus: bool = False
    fit_to_machine: bool = True
    realtime: bool = True
    quick: bool = False
    self_tune: bool = True
    tune_interval_seconds: float = 10.0

    @classmethod
    def quick_settings(cls, **overrides: Any) -> DemoSettings:
        """About a minute on two cores: a 128 x 128 bench, 30 s of open loop, 8 s per controller."""
        values: dict[str, Any] = dict(
            bench=BenchConfig(pupil_pixels=24, detector_pixels=128),
            open_loop_seconds=30.0,
            closed_loop_seconds=8.0,
            delay_seconds=2.0,
            settle_seconds=0.5,
            quick=True,
            tune_interval_seconds=3.0,
        )
        values.update(overrides)
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {
            "bench": self.bench.to_dict(),
            "open_loop_seconds": self.open_loop_seconds,
            "closed_loop_seconds": self.closed_loop_seconds,
            "delay_seconds": self.delay_seconds,
            "settle_seconds": self.settle_seconds,
            "n_vibrations": self.n_vibrations,
            "ar_order": self.ar_order,
            "refine": self.refine,
            "seed": self.seed,
            "scheduling": self.scheduling,
            "pin_cpus": self.pin_cpus,
            "fit_to_machine": self.fit_to_machine,
            "realtime": self.realtime,
            "quick": self.quick,
            "self_tune": self.self_tune,
            "tune_interval_seconds": self.tune_interval_seconds,
        }


def injected_disturbance(fs: float) -> DisturbanceModel:
    """The disturbance the demo puts on the mirror: AR(2) atmosphere and vibrations per axis.

    Tip carries the paper's 9 Hz vibration, tilt one at 14 Hz and one at 27 Hz, each
    axis about 0.03 rad RMS in total: a tenth of the FAST linear range, as the paper's
    discussion asks of a controlled experiment. No measurement noise: the bench adds its own.

    Parameters
    ----------
    fs : float
        Frame rate in Hz (frequencies above ``0.45 fs`` are left out).
    """
    atmosphere = Atmosphere((1.8, -0.81), 0.0012)
    tip = (Vibration(9.0, 0.02, 0.00225),)
    tilt = (Vibration(14.0, 0.02, 0.003), Vibration(27.0, 0.03, 0.0043))
    axes = []
    for name, vibrations in (("tip", tip), ("tilt", tilt)):
        kept = tuple(v for v in vibrations if v.frequency < 0.45 * fs)
        axes.append(AxisModel(atmosphere, kept, 0.0, name=name))
    return DisturbanceModel(tuple(axes), fs, units="rad rms", config={"injected": True})


@dataclass
class ControllerRun:
    """One real-time closed-loop run.

    Attributes
    ----------
    key : str
        ``"openloop"``, ``"integrator"`` or ``"lqg"``.
    controller : Controller
        What ran.
    result : ExperimentResult
        Its telemetry.
    predicted : ndarray, shape (2,)
        Predicted measured-residual variance per axis (identified model, measured delay).
    file : str
        Name of its telemetry file in the demo's folder.
    settle : int
        Leading frames left out of the statistics.
    predicted_stderr : ndarray, shape (2,) or None
        Standard error of the achieved mean square about ``predicted`` for a run of this
        length (:func:`ttlqg.variance_standard_error`): how far one realisation may
        fall from the prediction by chance.
    replayed : ndarray, shape (2,) or None
        The variance the same controller reaches when replayed (:func:`ttlqg.replay`,
        measured delay) on the paired open-loop run's measurements: the prediction
        for this realisation of the disturbance, free of its sampling fluctuation.
    """

    key: str
    controller: Controller
    result: ExperimentResult
    predicted: NDArray
    file: str
    settle: int = 0
    predicted_stderr: NDArray | None = None
    replayed: NDArray | None = None

    @property
    def residuals(self) -> NDArray:
        """Measured tip/tilt after the settling frames, dropped frames interpolated (for spectra)."""
        return self.result.interpolated_residuals()[self.settle :]

    @property
    def achieved(self) -> NDArray:
        """Mean square of the measured residual per axis, frames not dropped, after the settling frames."""
        return measured_mean_square(self.result, self.settle)

    @property
    def rms(self) -> NDArray:
        """Square root of :attr:`achieved`."""
        return np.sqrt(self.achieved)


def measured_mean_square(result: ExperimentResult, settle: int = 0) -> NDArray:
    """Mean square of a run's measured tip/tilt over frames not dropped, from frame ``settle`` on.

    Parameters
    ----------
    result : ExperimentResult
        The run.
    settle : int, optional
        Leading frames left out.

    Returns
    -------
    ndarray, shape (2,)
    """
    kept = result.kept
    kept[:settle] = False
    return np.mean(result.residuals[kept] ** 2, axis=0)


@dataclass
class SelfTuningRun:
    """The self-tuning run: the loop (with its re-tunes), its telemetry and its file.

    Attributes
    ----------
    tuning : SelfTuning
        The loop, holding its :attr:`~ttlqg.SelfTuning.events`.
    result : ExperimentResult
        Its run, on the disturbance of the other closed-loop runs.
    file : str
        Name of its telemetry file in the demo's folder.
    settle : int
        Frames left out after the start and after a switch in its statistics.
    """

    tuning: SelfTuning
    result: ExperimentResult
    file: str
    settle: int = 0

    @property
    def first_switch(self) -> int | None:
        """The frame of the first switch, or None."""
        return next((e.frame for e in self.tuning.events if e.accepted), None)

    def summary(self, lqg: ControllerRun) -> dict[str, Any]:
        """Its numbers, JSON-ready: re-tunes, and the residual before and after the first switch.

        ``after_over_lqg`` pairs the frames after the switch with the same frames of the LQG
        run designed from the open-loop acquisition (same disturbance, same schedule).
        """
        residuals = self.result.interpolated_residuals()
        switch = self.first_switch
        out: dict[str, Any] = {
            "events": [e.to_dict() for e in self.tuning.events],
            "switches": [e.frame for e in self.tuning.events if e.accepted],
            "running": self.tuning.controller.name,
            "dropped": self.result.n_dropped,
            "dropped_by_cause": self.result.drops_by_cause(),
            "file": self.file,
        }
        if switch is not None:
            before = np.mean(residuals[self.settle : switch] ** 2, axis=0)
            after = np.mean(residuals[switch + self.settle :] ** 2, axis=0)
            paired = np.mean(lqg.result.interpolated_residuals()[switch + self.settle :] ** 2, axis=0)
            out.update(
                rms_before=np.sqrt(before).tolist(),
                rms_after=np.sqrt(after).tolist(),
                lqg_rms_same_frames=np.sqrt(paired).tolist(),
                after_over_lqg=(after / paired).tolist(),
            )
        return out


@dataclass
class DemoResult:
    """Everything the demo measured (module docstring); :meth:`summary` is the report's table."""

    settings: DemoSettings
    alignment: AlignmentResult
    calibration: Calibration
    linearity: LinearityResult
    injected: DisturbanceModel
    open_loop: ExperimentResult
    identification: IdentificationResult
    delay: DelayEstimate
    delay_run: ExperimentResult
    plant: StateSpace
    runs: dict[str, ControllerRun]
    timings: dict[str, float]
    started_utc: str
    telemetry_folder: Path | None = None
    bench_choice: BenchChoice | None = None
    self_tuning: SelfTuningRun | None = None

    @property
    def model(self) -> DisturbanceModel:
        """The model identified from the open-loop acquisition (``identification.model``)."""
        return self.identification.model

    @property
    def bench(self) -> BenchConfig:
        """The bench that ran (the requested one, or the one chosen to fit the machine)."""
        return self.bench_choice.config if self.bench_choice is not None else self.settings.bench

    @property
    def fs(self) -> float:
        """Frame rate in Hz."""
        return float(self.bench.frame_rate)

    def bench_description(self) -> str:
        """Which bench ran and why, in one sentence (the report's lead paragraph)."""
        c = self.bench
        size = f"{c.detector_pixels} x {c.detector_pixels} {c.fidelity} bench"
        if not self.settings.realtime:
            return f"a {size}, every run offline"
        if self.bench_choice is None:
            return f"the requested {size} (not fitted to the machine)"
        return self.bench_choice.describe()

    def notch_depths(self) -> list[dict[str, Any]]:
        """Closed-loop / open-loop PSD (dB) at each injected vibration, per controller."""
        reference = self.runs["openloop"].residuals
        rejection = {
            key: empirical_rejection_transfer(self.runs[key].residuals, reference, self.fs)
            for key in ("integrator", "lqg")
        }
        rows = []
        for axis_index, axis in enumerate(self.injected.axes):
            for vibration in axis.vibrations:
                row: dict[str, Any] = {"axis": axis.name, "frequency": vibration.frequency}
                for key, (freqs, ratio) in rejection.items():
                    near = np.abs(freqs - vibration.frequency) <= max(2 * (freqs[1] - freqs[0]), 0.3)
                    row[key] = float(10 * np.log10(np.min(ratio[near, axis_index])))
                rows.append(row)
        return rows

    def summary(self) -> dict[str, Any]:
        """The numbers of the report, JSON-ready."""
        controllers = {}
        for key, run in self.runs.items():
            latency = run.result.latency_percentiles()
            n = int(run.result.arrays["frame"].size)
            controllers[key] = {
                "name": run.controller.name,
                "rms": run.rms.tolist(),
                "achieved_variance": run.achieved.tolist(),
                "predicted_variance": run.predicted.tolist(),
                "achieved_over_predicted": (run.achieved / run.predicted).tolist(),
                "predicted_variance_stderr": None if run.predicted_stderr is None else run.predicted_stderr.tolist(),
                "replayed_variance": None if run.replayed is None else run.replayed.tolist(),
                "achieved_over_replayed": None if run.replayed is None else (run.achieved / run.replayed).tolist(),
                "dropped": run.result.n_dropped,
                "dropped_by_cause": run.result.drops_by_cause(),
                "frames": n,
                "exposure_to_command_frames": latency["exposure_to_command"],
                "exposure_to_measurement_frames": latency["exposure_to_measurement"],
                "file": run.file,
                "reason": run.result.reason,
            }
        rms = {key: np.array(value["rms"]) for key, value in controllers.items()}
        settle = next(iter(self.runs.values())).settle
        lqg_ratio = {key: (rms[key] / rms["lqg"]).tolist() for key in ("openloop", "integrator")}
        closed = [self.runs[key] for key in ("integrator", "lqg")]

        def every(condition: Callable[[ControllerRun], NDArray]) -> bool:
            """The condition holds on both axes of the integrator and of the LQG run."""
            return bool(all(np.all(condition(run)) for run in closed))

        checks = {
            "lqg_below_integrator": bool(np.all(rms["lqg"] < rms["integrator"])),
            "achieved_within_10_percent": every(lambda run: np.abs(run.achieved / run.predicted - 1) <= 0.10),
            "achieved_within_2_standard_errors": every(
                lambda run: np.abs(run.achieved - run.predicted) <= 2 * run.predicted_stderr
            ),
            "achieved_within_10_percent_of_replay": every(lambda run: np.abs(run.achieved / run.replayed - 1) <= 0.10),
        }
        notches = self.notch_depths()
        checks["vibrations_notched_by_lqg"] = bool(all(row["lqg"] <= -10.0 for row in notches))
        return {
            "software_version": __version__,
            "started_utc": self.started_utc,
            "fs": self.fs,
            "units": "rad rms (mirror command units); variances in rad^2",
            "axis_names": list(AXIS_NAMES),
            "controllers": controllers,
            "improvement": {"over_lqg": lqg_ratio},
            "integrator_gain": np.asarray(self.runs["integrator"].controller.gain).tolist(),
            "delay": self.delay.to_dict(),
            "delay_used_frames": float(self.plant.delay),
            "settle_frames": settle,
            "checks": checks,
            "notch_depth_db": notches,
            "linear_range": self.linearity.linear_range().tolist(),
            "best_flat": self.calibration.best_flat.tolist(),
            "timings_s": self.timings,
            "settings": self.settings.to_dict(),
            "bench": self.bench.to_dict(),
            "bench_description": self.bench_description(),
            "bench_choice": None if self.bench_choice is None else self.bench_choice.to_dict(),
            "self_tuning": None if self.self_tuning is None else self.self_tuning.summary(self.runs["lqg"]),
        }


def run_demo(
    settings: DemoSettings | None = None,
    *,
    telemetry_folder: str | Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> DemoResult:
    """Run the whole experiment (module docstring); :func:`ttlqg.report.write_demo` writes it.

    Parameters
    ----------
    settings : DemoSettings, optional
        Default: the full demo.
    telemetry_folder : str or Path, optional
        Where each run writes its telemetry as it runs (created): a run that fails
        leaves its telemetry there. Default: kept in memory only.
    progress : callable, optional
        Called with a line of text as each stage starts and ends.

    Returns
    -------
    DemoResult

    Raises
    ------
    DemoError
        If a stage fails (alignment, calibration, linearity, a run ending early).
    """
    settings = settings or DemoSettings()
    say = progress or (lambda line: None)
    folder = None if telemetry_folder is None else Path(telemetry_folder)
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)

    def output(name: str) -> Path | None:
        return None if folder is None else folder / name
    choice = None
    config = settings.bench
    if settings.realtime and settings.fit_to_machine:
        say(f"bench: measuring the frame cost of the {config.detector_pixels} x {config.detector_pixels} bench here")
        choice = fit_bench(config)
        config = choice.config
        say(f"bench: {choice.describe()}")
    fs = float(config.frame_rate)
    started = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[stage] = round(now - clock, 2)
        clock = now

    # 1. Bench start-up.
    say(f"bench: {config.detector_pixels} x {config.detector_pixels} detector at {fs:g} Hz; aligning")
    bench = SimulatedBench(config)
    try:
        setup = bring_up(bench, config, through="linearity")
    except TtlqgError as error:
        raise DemoError(f"bench start-up failed: {error}") from error
    alignment, calibration, linearity = setup.alignment, setup.calibration, setup.linearity
    injected = injected_disturbance(fs)
    _check_linear_range(linearity, injected)
    lap("bench start-up")
    say(
        f"aligned (best flat tip {calibration.best_flat[0]:+.3f}, tilt {calibration.best_flat[1]:+.3f} rad), "
        f"calibrated, linear range tip/tilt {linearity.linear_range()[0]:.2f}/{linearity.linear_range()[1]:.2f} rad"
    )

    # 2. Open-loop acquisition and identification.
    say(f"open loop: {settings.open_loop_seconds:g} s offline acquisition")
    acquisition = Experiment(
        Stochastic(injected, seed=settings.seed),
        settings.open_loop_seconds,
        config=config,
        calibration=calibration,
        verify_alignment=False,
    )
    open_loop = _completed(acquisition.run(OpenLoop(2), output=output(ACQUISITION_FILE)), "acquisition")
    data = open_loop.residuals - open_loop.residuals.mean(axis=0)
    identification = identify(
        data, fs, units="rad rms", n_vibrations=settings.n_vibrations, ar_order=settings.ar_order,
        refine=settings.refine,
    )  # fmt: skip
    model = identification.model
    lap("acquisition and identification")
    found = ", ".join(
        f"{axis.name}: " + (" ".join(f"{v.frequency:.2f}" for v in axis.vibrations) or "none") + " Hz"
        for axis in model.axes
    )
    say(f"identified vibrations {found}")

    # 3. The loop delay, measured in real time.
    say(f"delay: {settings.delay_seconds:g} s random step sequence in real time")
    delay_experiment = _realtime(settings, config, NoDisturbance(), settings.delay_seconds, calibration)
    steps = StepSequence(delay_experiment.n_frames, amplitude=0.03, seed=settings.seed)
    delay_run = _completed(delay_experiment.run(steps, output=output(DELAY_FILE)), "delay measurement")
    delay = estimate_delay(delay_run)
    used = max(1.0, round(delay.frames, 2))
    plant = model.to_statespace(delay=used)
    lap("delay measurement")
    say(f"measured delay {delay.frames:.3f} +- {delay.stderr:.3f} frames; LQG designed for {used:g}")

    # 4. Closed loop in real time, paired on one schedule.
    integrator, _ = best_integrator(plant, per_axis=True, gain_margin=2.0)
    controllers: dict[str, Controller] = {"openloop": OpenLoop(2), "integrator": integrator, "lqg": LQG(plant)}
    closed = _realtime(
        settings, config, Stochastic(injected, seed=settings.seed + 1), settings.closed_loop_seconds, calibration
    )
    runs = {}
    settle = round(settings.settle_seconds * fs)
    for key, controller in controllers.items():
        mode = "in real time" if settings.realtime else "offline"
        say(f"closed loop: {controller.name}, {settings.closed_loop_seconds:g} s {mode}")
        file = f"closed_loop_{key}.h5"
        result = _completed(closed.run(controller, output=output(file)), f"the {controller.name} run")
        run = ControllerRun(key, controller, result, predicted_variance(plant, controller), file, settle)
        n_kept = int(np.count_nonzero(result.kept[settle:]))
        run.predicted_stderr = variance_standard_error(plant, controller, max(n_kept, 1))
        runs[key] = run
        say(
            f"  rms tip {run.rms[0]:.4f}, tilt {run.rms[1]:.4f} rad "
            f"(predicted {np.sqrt(run.predicted[0]):.4f}, {np.sqrt(run.predicted[1]):.4f}); "
            f"dropped {result.n_dropped}/{result.arrays['frame'].size} "
            f"({', '.join(f'{k} {v}' for k, v in result.drops_by_cause().items() if v) or 'none'})"
        )
    reference = runs["openloop"].result.interpolated_residuals()
    for key in ("integrator", "lqg"):
        replayed = replay(reference, {key: controllers[key]}, used)[key].residuals
        runs[key].replayed = np.mean(replayed[settle:] ** 2, axis=0)
    lap("closed-loop runs")

    # 5. Self-tuning from closed loop, as on sky: the same run, re-tuned from its own telemetry.
    self_tuning = None
    if settings.self_tune:
        interval = settings.tune_interval_seconds
        say(f"self-tuning: from the integrator, an LQG re-tuned every {interval:g} s from the loop's own telemetry")
        start = Integrator(integrator.gain)
        tuning = SelfTuning(fs, used, initial=start, interval=interval, asynchronous=settings.realtime)
        file = "closed_loop_self_tuning.h5"
        result = _completed(closed.run(tuning, output=output(file)), "the self-tuning run")
        self_tuning = SelfTuningRun(tuning, result, file, settle)
        for event in tuning.events:
            say(f"  re-tune at {event.frame / fs:.2f} s: {'switched' if event.accepted else 'kept'}: {event.reason}")
        lap("self-tuning run")

    return DemoResult(
        settings,
        alignment,
        calibration,
        linearity,
        injected,
        open_loop,
        identification,
        delay,
        delay_run,
        plant,
        runs,
        timings,
        started,
        bench_choice=choice,
        self_tuning=self_tuning,
        telemetry_folder=folder,
    )


def _realtime(
    settings: DemoSettings, config: BenchConfig, schedule: Any, duration: float, calibration: Calibration
) -> Experiment:
    return Experiment(
        schedule,
        duration,
        config=config,
        calibration=calibration,
        offline=not settings.realtime,
        scheduling=settings.scheduling,
        verify_alignment=False,
        pin_cpus=settings.pin_cpus,
    )


def _completed(result: ExperimentResult, what: str) -> ExperimentResult:
    if not result.completed:
        raise DemoError(f"{what} ended early: {result.reason}")
    return result


def _check_linear_range(linearity: LinearityResult, injected: DisturbanceModel) -> None:
    """The injected disturbance must stay well inside the sensor's linear range (4 sigma)."""
    ranges = linearity.linear_range()
    for index, axis in enumerate(injected.axes):
        rms = float(np.sqrt(injected.to_statespace().output_variance()[index]))
        if 4 * rms > ranges[index]:
            raise DemoError(
                f"linearity check failed: the {axis.name} linear range {ranges[index]:.3g} rad is below "
                f"4 x the injected rms {rms:.3g} rad"
            )
