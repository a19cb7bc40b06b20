"""Disturbance schedules: the absolute tip/tilt put on the mirror's disturbance channel each frame.

A schedule produces values (never increments) for frames ``0 .. n-1`` at ``fs``; schedules
add (``a + b``). Every parameter is checked when the schedule is made: a sine above the
Nyquist frequency is an error, not an alias.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import _validation as check
from ..controllers import OpenLoop
from ..errors import ParameterError, ShapeError
from ..models import StateSpace
from ..simulate import simulate
from ..telemetry.readers import read_telemetry

__all__ = [
    "Schedule",
    "NoDisturbance",
    "Step",
    "ImpulseTrain",
    "Sine",
    "WhiteNoise",
    "Stochastic",
    "Replay",
    "Sum",
    "parse_schedule",
    "SCHEDULE_KINDS",
]

SCHEDULE_KINDS = {
    "none": "none",
    "step": "step:tip=0.05,tilt=0,start=10",
    "impulse": "impulse:tip=0.05,tilt=0,period=50,start=0",
    "sine": "sine:amplitude=0.05,frequency=2,angle=0,phase=0",
    "noise": "noise:tip=0.01,tilt=0.01,seed=0",
    "file": "file:path=run.npy",
}
"""Each kind :func:`parse_schedule` reads, spelled with every option at its default (``file``:
the telemetry file to replay, no default). ``ttlqg run --help`` lists them (tested)."""


class Schedule(ABC):
    """Per-frame absolute disturbance, shape ``(n_frames, 2)`` (tip, tilt), command units."""

    @abstractmethod
    def values(self, n_frames: int, fs: float) -> NDArray:
        """The disturbance of frames ``0 .. n_frames - 1`` at ``fs`` Hz."""

    def __add__(self, other: Schedule) -> Schedule:
        if not isinstance(other, Schedule):
            return NotImplemented
        return Sum((self, other))

    def describe(self) -> dict:
        """Parameters, for telemetry files."""
        return {"type": type(self).__name__, **{k: _plain(v) for k, v in vars(self).items()}}


@dataclass(frozen=True)
class NoDisturbance(Schedule):
    """Zero disturbance."""

    def values(self, n_frames: int, fs: float) -> NDArray:
        """Zeros."""
        return np.zeros((_frames(n_frames), 2))


@dataclass(frozen=True)
class Step(Schedule):
    """A step of ``amplitude`` (tip, tilt) from frame ``start`` on."""

    amplitude: tuple[float, float] = (0.05, 0.0)
    start: int = 10

    def __post_init__(self) -> None:
        object.__setattr__(self, "amplitude", _pair(self.amplitude, "amplitude"))
        check.frame_count(self.start, "start")

    def values(self, n_frames: int, fs: float) -> NDArray:
        """The step."""
        out = np.zeros((_frames(n_frames), 2))
        out[self.start :] = self.amplitude
        return out


@dataclass(frozen=True)
class ImpulseTrain(Schedule):
    """``amplitude`` on one frame every ``period`` frames, from ``start``."""

    amplitude: tuple[float, float] = (0.05, 0.0)
    period: int = 50
    start: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "amplitude", _pair(self.amplitude, "amplitude"))
        check.frame_count(self.period, "period", minimum=1)
        check.frame_count(self.start, "start")

    def values(self, n_frames: int, fs: float) -> NDArray:
        """The impulses."""
        out = np.zeros((_frames(n_frames), 2))
        out[self.start :: self.period] = self.amplitude
        return out


@dataclass(frozen=True)
class Sine(Schedule):
    """``amplitude * sin(2 pi frequency t + phase)`` along ``angle`` (radians from the tip axis)."""

    amplitude: float = 0.05
    frequency: float = 2.0
    angle: float = 0.0
    phase: float = 0.0

    def __post_init__(self) -> None:
        check.positive(self.amplitude, "amplitude", allow_zero=True)
        check.positive(self.frequency, "frequency")
        check.real_scalar(self.angle, "angle")
        check.real_scalar(self.phase, "phase")

    def values(self, n_frames: int, fs: float) -> NDArray:
        """The sine; raises if ``frequency`` is not below ``fs / 2``."""
        fs = check.positive(fs, "fs")
        if self.frequency >= fs / 2:
            raise ParameterError(f"frequency={self.frequency:g} Hz must be below the Nyquist frequency {fs / 2:g} Hz")
        t = np.arange(_frames(n_frames)) / fs
        wave = self.amplitude * np.sin(2 * np.pi * self.frequency * t + self.phase)
        return np.column_stack([wave * np.cos(self.angle), wave * np.sin(self.angle)])


@dataclass(frozen=True)
class WhiteNoise(Schedule):
    """Gaussian white noise of standard deviation ``sigma`` per axis, seeded."""

    sigma: tuple[float, float] = (0.01, 0.01)
    seed: int = 0

    def __post_init__(self) -> None:
        sigma = _pair(self.sigma, "sigma")
        if min(sigma) < 0:
            raise ParameterError(f"sigma must be >= 0, got {sigma}")
        object.__setattr__(self, "sigma", sigma)

    def values(self, n_frames: int, fs: float) -> NDArray:
        """The noise."""
        return np.random.default_rng(self.seed).standard_normal((_frames(n_frames), 2)) * np.array(self.sigma)


@dataclass(frozen=True)
class Stochastic(Schedule):
    """A realisation of a two-output disturbance model (atmosphere + vibrations), seeded.

    ``model`` is a :class:`~ttlqg.StateSpace` (undelayed, ``y = C x``; its measurement
    noise is not added: the bench has its own) or a :class:`~ttlqg.DisturbanceModel`.
    """

    model: object
    seed: int = 0

    def __post_init__(self) -> None:
        model = self.model.to_statespace() if hasattr(self.model, "to_statespace") else self.model
        if not isinstance(model, StateSpace) or model.n_outputs != 2:
            raise ParameterError("model must be a two-output StateSpace or DisturbanceModel")
        object.__setattr__(self, "model", model)

    def values(self, n_frames: int, fs: float) -> NDArray:
        """The realisation, started from the stationary distribution."""
        model: StateSpace = self.model  # type: ignore[assignment]
        if model.fs is not None and not np.isclose(model.fs, fs):
            raise ParameterError(f"model.fs={model.fs:g} Hz must equal the experiment's fs={fs:g} Hz")
        # The core simulation, open loop, noise-free output: y - v = C x from a stationary start.
        plant = model if model.is_strictly_proper else model.with_delay(1)
        run = simulate(plant, {"open loop": OpenLoop(plant.n_inputs)}, _frames(n_frames), self.seed)
        return run["open loop"].noiseless_residuals

    def describe(self) -> dict:
        """Type, seed and the model's size."""
        return {"type": "Stochastic", "seed": self.seed, "n_states": self.model.n_states}  # type: ignore[attr-defined]


@dataclass(frozen=True)
class Replay(Schedule):
    """A recorded series (``(n, 2)``, command units), repeated when the run is longer."""

    series: NDArray
    name: str = "replay"

    def __post_init__(self) -> None:
        data = check.as_series(self.series, "series", min_length=1)
        if data.shape[1] != 2:
            raise ShapeError(f"series must have 2 columns (tip, tilt), got {data.shape[1]}")
        object.__setattr__(self, "series", data)

    def values(self, n_frames: int, fs: float) -> NDArray:
        """The recording, tiled to ``n_frames``."""
        n = _frames(n_frames)
        repeats = -(-n // self.series.shape[0])
        return np.tile(self.series, (repeats, 1))[:n]

    def describe(self) -> dict:
        """Type, name and length."""
        return {"type": "Replay", "name": self.name, "n_samples": int(self.series.shape[0])}


@dataclass(frozen=True)
class Sum(Schedule):
    """The sum of schedules."""

    parts: tuple[Schedule, ...]

    def values(self, n_frames: int, fs: float) -> NDArray:
        """Sum of the parts."""
        return sum(part.values(n_frames, fs) for part in self.parts)

    def describe(self) -> dict:
        """The parts."""
        return {"type": "Sum", "parts": [part.describe() for part in self.parts]}


def parse_schedule(spec: str) -> Schedule:
    """Build a schedule from a command-line spec: ``kind:key=value,...`` joined by ``+``.

    Kinds (:data:`SCHEDULE_KINDS`, each option at its default): ``none``;
    ``step:tip=0.05,tilt=0,start=10`` (a step at frame ``start``);
    ``impulse:tip=0.05,tilt=0,period=50,start=0`` (one-frame impulses every ``period``
    frames); ``sine:amplitude=0.05,frequency=2,angle=0,phase=0`` (Hz, radians);
    ``noise:tip=0.01,tilt=0.01,seed=0`` (white, rms per axis); ``file:path=run.npy``
    (replay telemetry). Example: ``sine:amplitude=0.05,frequency=3+noise:tip=0.005``.

    Parameters
    ----------
    spec : str
        The specification.

    Returns
    -------
    Schedule
    """
    parts = [part.strip() for part in spec.split("+") if part.strip()]
    if not parts:
        raise ParameterError("schedule spec is empty")
    schedules = [_parse_one(part) for part in parts]
    return schedules[0] if len(schedules) == 1 else Sum(tuple(schedules))


def _parse_one(text: str) -> Schedule:
    kind, _, arguments = text.partition(":")
    options: dict[str, str] = {}
    for item in filter(None, arguments.split(",")):
        key, equal, value = item.partition("=")
        if not equal:
            raise ParameterError(f"schedule option {item!r} must be key=value")
        options[key.strip()] = value.strip()

    def number(key: str, default: float) -> float:
        given = options.pop(key, default)
        try:
            value = float(given)
        except ValueError as error:
            raise ParameterError(f"schedule option {key} must be a number, got {given!r}") from error
        if not np.isfinite(value):
            raise ParameterError(f"schedule option {key} must be finite, got {given!r}")
        return value

    kind = kind.strip().lower()
    if kind == "none":
        schedule: Schedule = NoDisturbance()
    elif kind == "step":
        schedule = Step((number("tip", 0.05), number("tilt", 0.0)), int(number("start", 10)))
    elif kind == "impulse":
        schedule = ImpulseTrain(
            (number("tip", 0.05), number("tilt", 0.0)), int(number("period", 50)), int(number("start", 0))
        )
    elif kind == "sine":
        schedule = Sine(number("amplitude", 0.05), number("frequency", 2.0), number("angle", 0.0), number("phase", 0.0))
    elif kind == "noise":
        schedule = WhiteNoise((number("tip", 0.01), number("tilt", 0.01)), int(number("seed", 0)))
    elif kind == "file":
        path = options.pop("path", "")
        schedule = Replay(read_telemetry(path, min_samples=1), name=path)
    else:
        raise ParameterError(f"unknown schedule kind {kind!r}: use one of {', '.join(SCHEDULE_KINDS)}")
    if options:
        raise ParameterError(f"unknown option(s) {sorted(options)} for schedule {kind!r}")
    return schedule


def _pair(value: ArrayLike, name: str) -> tuple[float, float]:
    array = check.as_finite(value, name).reshape(-1)
    if array.size != 2:
        raise ShapeError(f"{name} must be (tip, tilt), got {np.shape(value)}")
    return (float(array[0]), float(array[1]))


def _frames(n_frames: int) -> int:
    return check.frame_count(n_frames, "n_frames", minimum=1)


def _plain(value: object) -> object:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple):
        return list(value)
    return value
