"""The demo's run: every stage, computed, nothing written but the runs' own telemetry."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..analysis import best_integrator, predicted_variance, variance_standard_error
from ..controllers import LQG, Controller, Integrator, OpenLoop
from ..disturbance import DisturbanceModel
from ..errors import TtlqgError
from ..identification import identify
from ..markov_delay import NEVER_SEEN, compare_markov_delay
from ..optics import BenchConfig, Calibration, SimulatedBench, bring_up
from ..optics.linearity import LinearityResult
from ..outputs import output_folder
from ..realtime import Experiment, NoDisturbance, StepSequence, Stochastic, estimate_delay, estimate_delay_modes
from ..realtime.experiment import choose_bench
from ..realtime.telemetry import ExperimentResult
from ..simulate import replay
from ..tuning.self_tuning import SelfTuning
from .progress import DemoProgress
from .result import ControllerRun, DemoResult, SelfTuningRun
from .settings import ACQUISITION_FILE, DELAY_FILE, DemoError, DemoSettings, injected_disturbance

__all__ = ["run_demo"]


def run_demo(
    settings: DemoSettings | None = None,
    *,
    telemetry_folder: str | Path | None = None,
    progress: Callable[[str], None] | None = None,
) -> DemoResult:
    """Run the whole experiment (:mod:`ttlqg.demo`); :func:`ttlqg.demo.write_demo` writes it.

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

    See Also
    --------
    DemoSettings : what runs (``DemoSettings.quick_settings()``: about a minute).
    write_demo : the report, the figures and the telemetry, from the result.

    Examples
    --------
    >>> from ttlqg.demo import DemoSettings, run_demo, write_demo
    >>> settings = DemoSettings.quick_settings(realtime=False, self_tune=False)
    >>> settings.identify.n_vibrations
    'auto'
    >>> demo = run_demo(settings)  # doctest: +SKIP
    >>> write_demo(demo, "demo_output")  # doctest: +SKIP
    """
    settings = settings or DemoSettings()
    record = DemoProgress(settings)
    told = progress or (lambda line: None)

    def say(line: str) -> None:
        record.note(line)
        told(line)

    folder = None if telemetry_folder is None else output_folder(telemetry_folder)
    try:
        return _run_stages(settings, folder, say, record)
    except Exception as error:  # every failure says where the demo stopped, and keeps what it did
        message = record.fail(error)
        say(f"stopped: {message}")
        raise DemoError(message, progress=record) from error


def _run_stages(
    settings: DemoSettings, folder: Path | None, say: Callable[[str], None], record: DemoProgress
) -> DemoResult:
    """The demo's stages in order (:func:`run_demo`), each begun and completed in ``record``."""

    def output(name: str) -> Path | None:
        return None if folder is None else folder / name

    started = record.started_utc
    clock = time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        record.complete_stage(stage, now - clock)
        clock = now

    # 1. Bench start-up: the bench chosen where it will run, then aligned and calibrated.
    record.begin("bench start-up")
    choice = None
    config = settings.bench
    if settings.realtime and settings.fit_to_machine:
        say(f"bench: timing the {config.detector_pixels} x {config.detector_pixels} {config.fidelity} bench in a "
            "process placed and scheduled as its run's will be")  # fmt: skip
        choice = choose_bench(config, scheduling=settings.scheduling, pin_cpus=settings.pin_cpus,
                              realtime_priority=settings.realtime_priority)  # fmt: skip
        config = choice.config
        record.bench, record.bench_choice = config.to_dict(), choice.to_dict()
        say(f"bench: {choice.describe()}")
    fs = float(config.frame_rate)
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
    record.begin("acquisition and identification")
    say(f"open loop: {settings.open_loop_seconds:g} s offline acquisition")
    acquisition = Experiment(
        Stochastic(injected, seed=settings.seed),
        settings.open_loop_seconds,
        config=config,
        calibration=calibration,
        verify_alignment=False,
    )
    open_loop = _completed(acquisition.run(OpenLoop(2), output=output(ACQUISITION_FILE)), "acquisition")
    record.record_run("acquisition", "open-loop acquisition (offline)", open_loop, ACQUISITION_FILE)
    data = open_loop.residuals - open_loop.residuals.mean(axis=0)
    identification = identify(data, fs, **settings.identify.kwargs())
    model = identification.model
    lap("acquisition and identification")
    found = ", ".join(
        f"{axis.name}: " + (" ".join(f"{v.frequency:.2f}" for v in axis.vibrations) or "none") + " Hz"
        for axis in model.axes
    )
    say(f"identified vibrations {found}")

    # 3. The loop delay, measured in real time. The first real-time run judges a bench that was
    # not fitted to the machine; once it has run, every later run records slow moments as
    # dropped frames instead of refusing the bench part-way through the demo.
    record.begin("delay measurement")
    say(f"delay: {settings.delay_seconds:g} s random step sequence in real time")
    delay_experiment = _realtime(settings, config, NoDisturbance(), settings.delay_seconds, calibration,
                                 refuse_slow_bench=choice is None)  # fmt: skip
    steps = StepSequence(delay_experiment.n_frames, amplitude=0.03, seed=settings.seed)
    delay_run = _completed(delay_experiment.run(steps, output=output(DELAY_FILE)), "delay measurement")
    record.record_run("delay", "delay step sequence", delay_run, DELAY_FILE)
    delay = estimate_delay(delay_run)
    used = max(1.0, round(delay.frames, 2))
    plant = model.to_statespace(delay=used)
    lap("delay measurement")
    say(f"measured delay {delay.frames:.3f} ± {delay.stderr:.3f} frames; LQG designed for {used:g}")
    # The same run's timestamps: does every exposure see the command of the frame before it?
    delay_modes = estimate_delay_modes(delay_run, base_delay=used)
    seen = int(np.count_nonzero(np.asarray(delay_modes.stationary) > NEVER_SEEN))
    modes_comparison = compare_markov_delay(model, delay_modes) if seen > 1 else None
    gain = None if modes_comparison is None else modes_comparison.gain("mode-dependent")
    say(delay_modes_sentence(delay_modes.delays, delay_modes.stationary, gain))

    # 4. Closed loop in real time, paired on one schedule.
    record.begin("closed-loop runs")
    integrator, _ = best_integrator(plant, per_axis=True, gain_margin=2.0)
    controllers: dict[str, Controller] = {"openloop": OpenLoop(2), "integrator": integrator, "lqg": LQG(plant)}
    closed = _realtime(
        settings, config, Stochastic(injected, seed=settings.seed + 1), settings.closed_loop_seconds, calibration,
        refuse_slow_bench=False,
    )
    runs = {}
    settle = round(settings.settle_seconds * fs)
    for key, controller in controllers.items():
        mode = "in real time" if settings.realtime else "offline"
        say(f"closed loop: {controller.name}, {settings.closed_loop_seconds:g} s {mode}")
        file = f"closed_loop_{key}.h5"
        result = _completed(closed.run(controller, output=output(file)), f"the {controller.name} run")
        record.record_run(key, controller.name, result, file)
        run = ControllerRun(key, controller, result, predicted_variance(plant, controller), file, settle)
        n_kept = int(np.count_nonzero(result.kept[settle:]))
        run.predicted_stderr = variance_standard_error(plant, controller, max(n_kept, 1))
        # The model is itself an estimate from one realisation (the acquisition): its error on
        # this controller's variance is at least that realisation's own sampling error.
        run.model_stderr = variance_standard_error(plant, controller, open_loop.residuals.shape[0])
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
        record.begin("self-tuning run")
        interval = settings.tune_interval_seconds
        say(f"self-tuning: from the integrator, re-tuned (LQG or predictive) every {interval:g} s "
            "from the loop's own telemetry")
        start = Integrator(integrator.gain)
        tuning = SelfTuning(fs, used, initial=start, interval=interval, asynchronous=settings.realtime)
        file = "closed_loop_self_tuning.h5"
        result = _completed(closed.run(tuning, output=output(file)), "the self-tuning run")
        record.record_run("self_tuning", tuning.name, result, file)
        self_tuning = SelfTuningRun(list(tuning.events), tuning.controller.name, result, file, settle)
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
        record.timings(),
        started,
        bench_choice=choice,
        self_tuning=self_tuning,
        telemetry_folder=folder,
        delay_modes=delay_modes,
        delay_modes_comparison=modes_comparison,
    )


def delay_modes_sentence(delays: Any, shares: Any, gain: float | None) -> str:
    """The demo's line on the delay modes: those seen and their shares, and what a jump-aware LQG would gain.

    Parameters
    ----------
    delays, shares : sequence of float
        Each mode's delay (frames) and stationary share.
    gain : float or None
        The mode-dependent LQG's fractional variance below the best fixed design
        (:meth:`~ttlqg.markov_delay.MarkovDelayComparison.gain`); None where no comparison ran.

    Returns
    -------
    str
        Modes never seen are left out; one mode seen says the jump-aware LQG is the fixed
        design; a gain under 0.05% (or below zero) says it would be no better.
    """
    seen = [(float(d), float(p)) for d, p in zip(delays, shares, strict=True) if p > NEVER_SEEN]
    listed = ", ".join(f"{d:g} frames {100 * p:.2f}%" for d, p in seen)
    line = f"delay modes from the timestamps: {listed}"
    if len(seen) <= 1:
        return line + " (every frame in one mode: the mode-dependent LQG is the fixed design)"
    if gain is None:
        return line
    if gain < 0.0005:
        return line + "; the mode-dependent LQG would be no better than the best fixed design"
    return line + f"; the mode-dependent LQG would be {100 * gain:.1f}% below the best fixed design"


def _realtime(
    settings: DemoSettings,
    config: BenchConfig,
    schedule: Any,
    duration: float,
    calibration: Calibration,
    *,
    refuse_slow_bench: bool,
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
        realtime_priority=settings.realtime_priority,
        refuse_slow_bench=refuse_slow_bench,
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
