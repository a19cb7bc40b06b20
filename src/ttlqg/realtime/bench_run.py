"""One closed-loop run on the FAST bench, from the choices ``ttlqg run`` offers.

:class:`ControllerChoice` says which controller closes the loop (by kind, from a model
file, or from a controller file written by ``ttlqg tune``, optionally self-tuning);
:func:`run_on_bench` brings the bench up, runs it and returns the telemetry.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .._priority import DEFAULT_PRIORITY
from ..analysis import check_controller
from ..controller_file import check_controller_file, controller_kinds, load_controller
from ..controllers import Controller, DesignInputs, controller_class
from ..disturbance import DisturbanceModel
from ..errors import NotCausalError, ParameterError
from ..markov_delay import MarkovDelay, ModeDependentLQG, jump_variance
from ..models import MAX_DESIGN_DELAY
from ..optics import BenchConfig
from ..tuning.self_tuning import SelfTuning
from .experiment import Experiment
from .schedules import parse_schedule
from .telemetry import ExperimentResult

__all__ = ["ControllerChoice", "run_on_bench", "bench_kinds"]


def bench_kinds() -> tuple[str, ...]:
    """The controller kinds :class:`ControllerChoice` builds by name: every registered kind that needs no
    training series (a trained kind comes from a controller file written by ``ttlqg tune``)."""
    return controller_kinds(trained=False)

N_CORRECTED = 2
"""Modes the loop corrects: tip and tilt (the first two of the bench's modes)."""


@dataclass(frozen=True)
class ControllerChoice:
    """Which controller a bench run closes the loop with.

    Attributes
    ----------
    kind : str
        The controller by name, one of :func:`bench_kinds` (ignored when ``file`` is given).
    file : Path, optional
        A controller file written by ``ttlqg tune`` (:func:`ttlqg.load_controller`).
    gain, leak : float
        The integrator's gain and leak.
    model : Path, optional
        Model JSON (from ``ttlqg identify``) the LQG is designed from.
    delay : int or None
        Loop delay in frames the LQG (and a self-tuning loop) is designed for; None: 1,
        or the controller file's (a delay given with a file must be the file's).
    self_tune : bool
        Start with the controller above and re-tune an LQG from the loop's own telemetry
        (:class:`ttlqg.SelfTuning`).
    tune_interval : float
        Seconds between re-tunes.
    frame_times : {"nominal", "measured"}
        ``"measured"``: the LQG advances by each frame's measured interval and takes the
        gain for it (:class:`ttlqg.TimingAwareLQG`, from the model's continuous-time form);
        ``"nominal"`` (default): it steps by the frame period.
    delay_model : Path, optional
        A delay chain (``ttlqg delay-modes -o``, :class:`ttlqg.MarkovDelay`) for the
        ``markov-lqg`` kind: the mode-dependent LQG, told each frame's delay mode by the loop.
    """

    kind: str = "integrator"
    file: Path | None = None
    gain: float = 0.3
    leak: float = 1.0
    model: Path | None = None
    delay: int | None = None
    self_tune: bool = False
    tune_interval: float = 20.0
    frame_times: str = "nominal"
    delay_model: Path | None = None

    @property
    def design_delay(self) -> int:
        """The delay designs are made for: the one given, else 1 frame."""
        return 1 if self.delay is None else int(self.delay)

    def build(self, fs: float, *, realtime: bool, say: Callable[[str], None] | None = None) -> Controller:
        """The controller, checked against the bench's frame rate ``fs`` (Hz).

        Parameters
        ----------
        fs : float
            The bench's frame rate in Hz: a controller file must be for it; a model made at
            another rate is taken to it through its continuous-time form
            (:meth:`ttlqg.DisturbanceModel.at_rate`), and ``say`` is told.
        realtime : bool
            Whether the loop runs in real time (a self-tuning loop then designs in a worker).
        say : callable, optional
            Called with a line of text about what was done to the inputs.

        Raises
        ------
        ParameterError
            An unknown kind, an LQG without a model, a file for another frame rate.
        NotCausalError
            An LQG or self-tuning loop with a delay under one frame.
        """
        controller: Controller
        if self.file is not None:
            controller, document = load_controller(self.file)
            # A delay given beside a file must be the file's: never ignored silently.
            check_controller_file(document, fs=fs, delay=self.delay, source=self.file.name)
            if isinstance(controller, ModeDependentLQG):
                jump_variance(controller.plant, controller)  # mean-square stable on its chain, or refused
            else:
                check_controller(controller, n_axes=N_CORRECTED, delay=document["delay"], name=self.file.name)
        else:
            if self.kind not in bench_kinds():
                raise ParameterError(f"kind must be one of {list(bench_kinds())}, got {self.kind!r}")
            model = None
            if self.model is not None:  # read and checked whenever given, never ignored
                self._check_delay("a controller designed from a model")
                model = DisturbanceModel.load(self.model)
                if not np.isclose(model.fs, fs):
                    made = model.fs
                    try:
                        model = model.at_rate(fs)
                    except ParameterError as error:
                        raise ParameterError(
                            f"the model's fs={made:g} Hz differs from the frame rate {fs:g} Hz and it cannot be "
                            f"resampled: {error}"
                        ) from error
                    if say is not None:
                        say(f"model {self.model.name}: made at {made:g} Hz, resampled to the frame rate {fs:g} Hz "
                            "through its continuous-time form")  # fmt: skip
            if self.frame_times not in ("nominal", "measured"):
                raise ParameterError(f"frame_times must be 'nominal' or 'measured', got {self.frame_times!r}")
            if self.frame_times == "measured":
                if self.kind != "lqg" or model is None:
                    raise ParameterError("measured frame times are for an LQG designed from a model (--model)")
                from ..timing import TimedPlant, TimingAwareLQG

                controller = TimingAwareLQG(TimedPlant(model, self.design_delay, nominal=1.0 / fs))
                check_controller(controller, n_axes=N_CORRECTED, delay=self.design_delay, name="the timed LQG")
                return controller if not self.self_tune else self._self_tuning(controller, fs, realtime)
            chain = self._delay_chain(fs)
            inputs = DesignInputs(N_CORRECTED, self.design_delay, fs, model=model, gain=self.gain, leak=self.leak,
                                  delay_chain=chain)  # fmt: skip
            controller = controller_class(self.kind).design(inputs)
            if chain is not None:
                # Its loop is the jumping delay: mean-square stable there, or refused (UnstableClosedLoopError).
                jump_variance(controller.plant, controller)
                if say is not None:
                    say(f"delay modes {list(chain.delays)} frames, shares "
                        f"{[round(float(p), 4) for p in chain.stationary]}: the loop tells the LQG each frame's mode")
            else:
                check_controller(controller, n_axes=N_CORRECTED, delay=self.design_delay, name=f"the {self.kind}")
        return self._self_tuning(controller, fs, realtime) if self.self_tune else controller

    def _delay_chain(self, fs: float) -> MarkovDelay | None:
        """The delay chain of a ``markov-lqg`` choice (required there, refused elsewhere)."""
        if self.kind != ModeDependentLQG.KIND:
            if self.delay_model is not None:
                raise ParameterError(f"a delay model is for the {ModeDependentLQG.KIND} controller, not {self.kind}")
            return None
        if self.delay_model is None:
            raise ParameterError(f"the {ModeDependentLQG.KIND} controller needs the loop's delay modes (--delay-model "
                                 "FILE, from `ttlqg delay-modes`)")  # fmt: skip
        if self.self_tune:
            raise ParameterError(f"a self-tuning loop re-designs an ordinary LQG, not the {ModeDependentLQG.KIND}")
        chain = MarkovDelay.load(self.delay_model)
        if chain.fs is not None and not np.isclose(chain.fs, fs):
            raise ParameterError(f"the delay model was measured at {chain.fs:g} Hz, the loop runs at {fs:g} Hz")
        return chain

    def _self_tuning(self, controller: Controller, fs: float, realtime: bool) -> Controller:
        self._check_delay("a self-tuning loop")
        return SelfTuning(fs, self.design_delay, initial=controller, interval=self.tune_interval, asynchronous=realtime)

    def _check_delay(self, what: str) -> None:
        if self.design_delay > MAX_DESIGN_DELAY:
            raise ParameterError(f"delay must be at most {MAX_DESIGN_DELAY} frames, got {self.design_delay}")
        if self.design_delay < 1:
            raise NotCausalError(
                f"delay must be >= 1 frame for {what}, got {self.design_delay}: a command computed from frame k "
                "cannot act on frame k"
            )


def run_on_bench(
    choice: ControllerChoice,
    duration: float,
    *,
    schedule: str = "none",
    config: BenchConfig | None = None,
    frame_rate: float | None = None,
    offline: bool = False,
    scheduling: str = "sleep-spin",
    pin_cpus: bool = False,
    fit_to_machine: bool = True,
    realtime_priority: int | None = DEFAULT_PRIORITY,
    output: str | Path | None = None,
    progress: Callable[[str], None] | None = None,
    loop_path: str = "auto",
) -> ExperimentResult:
    """Bring the bench up (align, calibrate) and run one closed loop on it.

    Parameters
    ----------
    choice : ControllerChoice
        The controller.
    duration : float
        Seconds of closed loop.
    schedule : str, optional
        The injected disturbance (:func:`ttlqg.realtime.parse_schedule`). Default none.
    config : BenchConfig, optional
        The bench (default: the simulated SEAL-like bench).
    frame_rate : float, optional
        Frame rate in Hz, replacing the configuration's.
    offline, scheduling, pin_cpus, fit_to_machine, realtime_priority, loop_path
        As :class:`~ttlqg.realtime.Experiment`.
    output : path, optional
        Telemetry HDF5 file (written even when the run ends early).
    progress : callable, optional
        Called with a line of text at each stage.

    Returns
    -------
    ExperimentResult
    """
    say = progress or (lambda line: None)
    config = config or BenchConfig()
    if frame_rate is not None:
        config = replace(config, frame_rate=frame_rate)
    controller = choice.build(float(config.frame_rate), realtime=not offline, say=say)
    experiment = Experiment(parse_schedule(schedule), duration, config=config, offline=offline,
                            scheduling=scheduling, pin_cpus=pin_cpus, fit_to_machine=fit_to_machine,
                            realtime_priority=realtime_priority, loop_path=loop_path)  # fmt: skip
    if experiment.bench_choice is not None:
        say(f"bench: {experiment.bench_choice.describe()}")
    say("aligning and calibrating the bench")
    experiment.prepare()
    say(f"running {controller.name} for {duration:g} s ({'offline' if offline else 'real time'})")
    return experiment.run(controller, output=output)
