"""Evaluation on telemetry: identify and tune on one part of a series, replay every controller on the rest.

:func:`replay_experiment` is what ``ttlqg replay`` prints and ``ttlqg sweep`` runs per
cell: the model is identified and the integrator's gain tuned on a training part; open
loop, integrator and LQG then run through the whole series (so they enter the test
part settled) and are scored on the test part, against the prediction floor of an AR
predictor trained on the training part and scored on the test part (never in-sample).
The LQG is also compared with the integrator on the training part, predicted and
replayed, and any axis where it is worse is flagged.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import _validation as check
from .._version import __version__
from ..analysis import INTEGRATOR_GAINS, predicted_variance
from ..controller_file import controller_document, controller_from_document, controller_kinds
from ..controllers import Controller, DesignInputs, controller_class
from ..disturbance import DisturbanceModel, default_axis_names
from ..errors import ParameterError, ShapeError, UnstableClosedLoopError
from ..identification import IdentifyOptions, identify
from ..models import MAX_DESIGN_DELAY, StateSpace
from ..persistence import Document, as_array, is_hdf5_path, to_jsonable, write_document
from ..plots import plot_rejection
from ..prediction import fit_ar_predictor
from ..simulate import SimulationResult, integrator_replay_variance, replay
from ..telemetry.checks import MIN_SAMPLES, check_resolvable, check_sampling_frequency

__all__ = [
    "replay_experiment",
    "ReplayResult",
    "ReplayConfig",
    "TrainingComparison",
    "tune_controllers",
    "TuneResult",
    "MAX_REPLAY_DELAY",
    "INTEGRATOR_GAINS",
    "FLOOR_DESCRIPTION",
]

MAX_REPLAY_DELAY = MAX_DESIGN_DELAY
"""Largest loop delay (frames) ``replay`` designs for (:data:`ttlqg.models.MAX_DESIGN_DELAY`)."""

FLOOR_DESCRIPTION = (
    "best linear predictor of the training part (order up to 512 lags, ridge and coupling of the axes "
    "chosen by blocked cross-validation unless given; ttlqg.prediction), scored on the test part"
)
"""How the replay's floor is computed, as its results say it."""

COMPARED = ("integrator", "lqg")
"""The two controllers compared on the training part (predicted by the model and replayed)."""


def _per_axis(values: Any, name: str) -> NDArray:
    return check.freeze(as_array(values, name, ndim=1).copy())


@dataclass(frozen=True)
class TrainingComparison:
    """RMS of the integrator and the LQG on the training part, per axis: predicted by the model and replayed.

    Attributes
    ----------
    predicted, replayed : dict of str to ndarray, shape (n_axes,)
        Keyed ``"integrator"`` and ``"lqg"``; a predicted RMS is ``inf`` where the
        closed loop is unstable on the model.
    """

    predicted: dict[str, NDArray]
    replayed: dict[str, NDArray]

    def to_dict(self) -> dict[str, dict[str, list[float]]]:
        """JSON-ready."""
        return {how: {name: values.tolist() for name, values in getattr(self, how).items()}
                for how in ("predicted", "replayed")}  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainingComparison:
        """Build from :meth:`to_dict` output."""
        return cls(*({name: _per_axis(values, f"training.{how}.{name}") for name, values in data[how].items()}
                     for how in ("predicted", "replayed")))  # fmt: skip


@dataclass(frozen=True)
class ReplayConfig:
    """How a replay was run: the split, the delay, the identification's options, the floor.

    Attributes
    ----------
    fs : float
        Sampling frequency in Hz.
    delay : int
        Loop delay in frames.
    train_fraction : float
        Leading share of the series the model was identified and the integrator tuned on.
    n_train, n_test : int
        Samples in the training and the test part.
    options : IdentifyOptions
        What the model was identified with.
    floor_order : int
        Longest history (lags per axis) of the floor's predictor.
    axis_names : tuple of str
        The measured axes.
    software_version : str
        The ttlqg that ran it.
    """

    fs: float
    delay: int
    train_fraction: float
    n_train: int
    n_test: int
    options: IdentifyOptions
    floor_order: int
    axis_names: tuple[str, ...]
    software_version: str = __version__

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready, with the floor's description."""
        return {
            "fs": self.fs,
            "delay": self.delay,
            "train_fraction": self.train_fraction,
            "n_train": self.n_train,
            "n_test": self.n_test,
            "identify": self.options.to_dict(),
            "floor_order": self.floor_order,
            "floor": FLOOR_DESCRIPTION,
            "floor_units": "rms",
            "axis_names": list(self.axis_names),
            "software_version": self.software_version,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ReplayConfig:
        """Build from :meth:`to_dict` output, or a file written before the options were recorded whole."""
        if "identify" in data:
            options = IdentifyOptions.from_dict(data["identify"])
        else:  # the first layout: the three options replay forwarded
            options = IdentifyOptions(n_vibrations=data["n_vibrations"], ar_order=data["ar_order"],
                                      refine=data["refine"])  # fmt: skip
        return cls(float(data["fs"]), int(data["delay"]), float(data["train_fraction"]), int(data["n_train"]),
                   int(data["n_test"]), options, int(data["floor_order"]), tuple(data["axis_names"]),
                   str(data.get("software_version", "")))  # fmt: skip


@dataclass(frozen=True)
class ReplayResult(Document):
    """What :func:`replay_experiment` measured.

    Attributes
    ----------
    rms : dict of str to ndarray, shape (n_axes,)
        Residual RMS per axis on the test part, per controller (the replayed kinds,
        ``openloop``, ``integrator``, ``lqg``, ``predictive``, and any extra one).
    floor : ndarray, shape (n_axes,)
        RMS of the d-step prediction error per axis on the test part
        (:data:`FLOOR_DESCRIPTION`).
    integrator_gain : ndarray, shape (n_axes,)
        The integrator's gain per axis, tuned on the training part.
    training : TrainingComparison
        The integrator against the LQG on the training part.
    lqg_worse_than_integrator : tuple of str
        Axes where the LQG is worse than the integrator on the training part.
    warnings : tuple of str
        Those axes and every flag of the model, as sentences.
    model : DisturbanceModel
        The model identified on the training part.
    config : ReplayConfig
        How the replay was run.
    runs : dict of str to SimulationResult
        Each controller's replay on the test part (empty when read from JSON).
    controllers : dict of str to Controller
        The controllers replayed, reset (not saved: empty when read from a file).
        :func:`tune_controllers` and :meth:`plot` use them instead of designing again.

    See Also
    --------
    replay_experiment : what makes it.
    TuneResult : the choice made on it.
    """

    SCHEMA = "ttlqg.replay"
    WHAT = "replay result"
    FIELDS = frozenset({"scores", "runs"})

    rms: dict[str, NDArray]
    floor: NDArray
    integrator_gain: NDArray
    training: TrainingComparison
    lqg_worse_than_integrator: tuple[str, ...]
    warnings: tuple[str, ...]
    model: DisturbanceModel
    config: ReplayConfig
    runs: dict[str, SimulationResult] = field(default_factory=dict)
    controllers: dict[str, Controller] = field(default_factory=dict, compare=False, repr=False)

    @property
    def ratio_to_floor(self) -> dict[str, NDArray]:
        """Each controller's RMS over the floor, per axis."""
        return {name: values / self.floor for name, values in self.rms.items()}

    @property
    def delay(self) -> int:
        """Loop delay in frames."""
        return self.config.delay

    @property
    def fs(self) -> float:
        """Sampling frequency in Hz."""
        return self.config.fs

    @property
    def axis_names(self) -> list[str]:
        """The measured axes."""
        return list(self.config.axis_names)

    @property
    def scores(self) -> dict[str, Any]:
        """Every number, JSON-ready: what a ``.json`` result file holds under ``scores``."""
        return {
            "rms": {name: values.tolist() for name, values in self.rms.items()},
            "floor": self.floor.tolist(),
            "ratio_to_floor": {name: values.tolist() for name, values in self.ratio_to_floor.items()},
            "integrator_gain": self.integrator_gain.tolist(),
            "training": self.training.to_dict(),
            "lqg_worse_than_integrator": list(self.lqg_worse_than_integrator),
            "warnings": list(self.warnings),
            "model": to_jsonable(self.model.to_dict()),  # JSON-ready: the adequacy's integer keys as text
            "config": self.config.to_dict(),
        }

    def plot(self, *, title: str = "") -> Any:
        """Rejection transfer functions: replayed (the test part against open loop) and predicted."""
        plant = self.model.to_statespace(delay=self.delay)
        controllers = {name: self.controllers[name] for name in COMPARED if name in self.controllers}
        if len(controllers) < len(COMPARED):  # read from a file: the controllers are designed again
            inputs = DesignInputs(self.model.n_measured, self.delay, self.fs, model=self.model, plant=plant,
                                  gain=self.integrator_gain)  # fmt: skip
            controllers = {name: controller_class(name).design(inputs) for name in COMPARED}
        return plot_rejection(self.runs, "openloop", self.fs, plant=plant, controllers=controllers, title=title)

    def to_dict(self) -> dict[str, Any]:
        """Header, the scores and every run."""
        runs = {name: run.to_dict() for name, run in self.runs.items()}
        return {**self.header(), "scores": self.scores, "runs": runs}

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write to ``path``: ``.h5``/``.hdf5`` holds the scores and every run; JSON the scores alone.

        The runs are the test part's series of every controller, megabytes as JSON
        text: a JSON file is the summary, and :meth:`load` gives it back without runs.
        """
        document = self.to_dict()
        if not is_hdf5_path(path):
            document["runs"] = {}
        return write_document(path, document)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ReplayResult:
        """Build from :meth:`to_dict` output (or a file's, either layout)."""
        cls.check(data)
        scores = data["scores"]
        return cls(
            rms={name: _per_axis(values, f"rms.{name}") for name, values in scores["rms"].items()},
            floor=_per_axis(scores["floor"], "floor"),
            integrator_gain=_per_axis(scores["integrator_gain"], "integrator_gain"),
            training=TrainingComparison.from_dict(scores["training"]),
            lqg_worse_than_integrator=tuple(scores["lqg_worse_than_integrator"]),
            warnings=tuple(scores["warnings"]),
            model=DisturbanceModel.from_dict(scores["model"]),
            config=ReplayConfig.from_dict(scores["config"]),
            runs={name: SimulationResult.from_dict(run) for name, run in data["runs"].items()},
        )


def replay_experiment(
    data: np.ndarray,
    fs: float,
    delay: int,
    *,
    train_fraction: float = 0.5,
    options: IdentifyOptions | None = None,
    n_vibrations: int | str | None = None,
    ar_order: int | str | None = None,
    refine: bool | None = None,
    floor_order: int | str = "validated",
    extra: dict[str, Controller] | None = None,
) -> ReplayResult:
    """Identify and tune on a training part, then replay every controller on the rest.

    Every registered kind that is ``REPLAYED`` (:func:`ttlqg.controller_file.controller_kinds`:
    open loop, integrator, LQG, predictive) is designed on the training part from the
    same :class:`~ttlqg.controllers.DesignInputs` and replayed through the whole series.

    Parameters
    ----------
    data : ndarray, shape (n_samples, n_axes)
        Open-loop (or pseudo-open-loop) series.
    fs : float
        Sampling frequency in Hz.
    delay : int
        Loop delay in frames.
    train_fraction : float, optional
        Leading share of the series used to identify the model and tune the integrator.
    options : IdentifyOptions, optional
        How to identify (default :class:`IdentifyOptions()`, :func:`ttlqg.identify`'s defaults).
    n_vibrations, ar_order, refine : optional
        Shorthands: each given one replaces that option of ``options``.
    floor_order : int, "validated" or "aic", optional
        Order of the d-step AR predictor that sets the floor (trained on the training
        part, scored on the test part): ``"validated"`` (default) is the best linear
        predictor the training part supports, as :mod:`ttlqg.prediction` says how;
        ``"aic"`` or an integer, weaker yardsticks, for comparison.
    extra : dict of str to Controller, optional
        More controllers to replay beside the registered ones (e.g. one read from a
        controller file), by name; their rows join ``rms`` and ``ratio_to_floor``.

    Returns
    -------
    ReplayResult
        The scores, the runs on the test part, the model and the controllers.

    See Also
    --------
    tune_controllers : the same comparison, keeping the best controller.
    ttlqg.tuning.sweep.run_sweep : many replays over files, delays and options.
    ttlqg.identify : the identification on the training part.

    Examples
    --------
    >>> import numpy as np, ttlqg as tt
    >>> rng = np.random.default_rng(0)
    >>> t = np.arange(6000) / 100.0
    >>> data = np.column_stack([np.sin(2 * np.pi * 9 * t), np.cos(2 * np.pi * 14 * t)])
    >>> data = data + 0.1 * rng.standard_normal(data.shape)
    >>> result = tt.replay_experiment(data, 100.0, 1, n_vibrations=1, refine=False)
    >>> sorted(result.rms)
    ['integrator', 'lqg', 'openloop', 'predictive']
    >>> bool(np.all(result.ratio_to_floor["lqg"] < 1.1))
    True
    """
    # Every check that needs no fit comes first: a bad delay is refused in microseconds, not minutes.
    fs = check_sampling_frequency(fs)
    data = check.as_series(data, "data", min_length=2)
    delay = check.frame_count(delay, "delay", minimum=1)
    given = {name: value for name, value in (("n_vibrations", n_vibrations), ("ar_order", ar_order),
                                              ("refine", refine)) if value is not None}  # fmt: skip
    if options is not None and not isinstance(options, IdentifyOptions):
        raise ParameterError(f"options must be an IdentifyOptions, got {type(options).__name__}")
    options = (options or IdentifyOptions()).replace(**given)
    train_fraction = check.real_scalar(train_fraction, "train_fraction")
    if not 0.05 <= train_fraction <= 0.95:
        raise ParameterError(f"train_fraction must be in [0.05, 0.95], got {train_fraction}")
    split = round(data.shape[0] * train_fraction)
    n_test = data.shape[0] - split
    if split < MIN_SAMPLES or n_test < MIN_SAMPLES:
        raise ShapeError(
            f"data: {data.shape[0]} samples split {split} / {n_test} at train_fraction={train_fraction:g}; "
            f"each part needs at least {MIN_SAMPLES} samples"
        )
    largest = min(MAX_REPLAY_DELAY, split // 20, n_test // 20)
    if delay > largest:
        raise ParameterError(
            f"delay must be at most {largest} frames for this series ({split} training and {n_test} test samples: "
            f"the prediction floor needs 20 samples per frame of delay; never more than {MAX_REPLAY_DELAY}), "
            f"got {delay}"
        )
    names = options.axis_names or default_axis_names(data.shape[1])
    check_resolvable(data[:split], names)
    check_resolvable(data[split:], names)
    train = data[:split]
    model = identify(train, fs, **options.kwargs()).model
    plant = model.to_statespace(delay=delay)
    centred_train = train - train.mean(axis=0)
    variances = integrator_replay_variance(centred_train, INTEGRATOR_GAINS, delay)
    gains = INTEGRATOR_GAINS[np.argmin(variances, axis=0)]
    # One continuous run over the whole series (centred by the training mean, all the
    # controllers know), scored on the test part: the controllers enter it settled, as
    # the floor's predictor does with its lags in the training part. The data-driven
    # kinds are trained on the same part: no model, a predictor.
    inputs = DesignInputs(data.shape[1], delay, fs, model=model, plant=plant, gain=gains, training=centred_train)
    controllers: dict[str, Controller] = {
        kind: controller_class(kind).design(inputs) for kind in controller_kinds(replayed=True)
    }
    for name, controller in (extra or {}).items():
        if name in controllers:
            raise ParameterError(f"extra controller name {name!r} is taken; choose another")
        controllers[name] = controller
    centred = data - train.mean(axis=0)
    whole = replay(centred, controllers, delay)
    for controller in controllers.values():
        controller.reset()  # handed on (to tune, to the plot) as designed, not as the replay left them
    runs = {name: _part(run, slice(split, None)) for name, run in whole.items()}
    predictor = fit_ar_predictor(train, delay, order=floor_order)
    context = split - predictor.order - delay + 1  # the predictor's lags reach back into the training part
    floor = np.sqrt(predictor.error_variance(data[context:]))
    settled = slice(split // 10, split)  # the first tenth of the training part lets the controllers settle
    training = _training_comparison(plant, controllers, {name: _part(run, settled) for name, run in whole.items()})
    measured = model.measured_axis_names
    worse, warnings = [], []
    for i, name in enumerate(measured):
        reasons = [
            how
            for how in ("predicted", "replayed")
            # 0.5%: a tie (an f^-4 spectrum, where an integrator is near optimal) is not a verdict.
            if getattr(training, how)["lqg"][i] > getattr(training, how)["integrator"][i] * 1.005
        ]
        if reasons:
            worse.append(name)
            warnings.append(
                f"axis {name}: the LQG is {' and '.join(reasons)} worse than the tuned integrator on the training "
                "part; the model does not describe this axis well enough (see its adequacy and flags)"
            )
    for axis in model.axes:
        warnings += [f"axis {axis.name}: {flag}" for flag in (axis.fit.flags if axis.fit else ())]
    config = ReplayConfig(fs, delay, train_fraction, int(split), int(n_test), options, predictor.order, measured)
    return ReplayResult(
        rms={name: check.freeze(runs[name].rms.copy()) for name in controllers},
        floor=check.freeze(floor),
        integrator_gain=check.freeze(gains.copy()),
        training=training,
        lqg_worse_than_integrator=tuple(worse),
        warnings=tuple(warnings),
        model=model,
        config=config,
        runs=runs,
        controllers=controllers,
    )


def _part(run: SimulationResult, part: slice) -> SimulationResult:
    """The samples ``part`` of a run."""
    noiseless = None if run.noiseless_residuals is None else run.noiseless_residuals[part]
    return SimulationResult(run.name, run.residuals[part], run.commands[part], noiseless)


def _training_comparison(
    plant: StateSpace, controllers: dict[str, Controller], runs: dict[str, SimulationResult]
) -> TrainingComparison:
    """RMS of the integrator and the LQG on the training part: predicted by the model and replayed."""
    predicted = {}
    for name in COMPARED:
        try:
            predicted[name] = np.sqrt(predicted_variance(plant, controllers[name]))
        except UnstableClosedLoopError:
            predicted[name] = np.full(plant.n_outputs, np.inf)
    return TrainingComparison(predicted, {name: runs[name].rms.copy() for name in COMPARED})


@dataclass(frozen=True)
class TuneResult(Document):
    """What :func:`tune_controllers` measured and chose.

    Attributes
    ----------
    winner : str
        The controller with the lowest residual variance on the held-back part, summed
        over the axes (one of the ``TUNED`` kinds).
    controller : Controller
        The winner, ready to run: as replayed, a trained kind trained again on the
        training part as the loop will see it (its mean included).
    model : DisturbanceModel
        The model identified on the training part (the LQG's).
    replay : ReplayResult
        The comparison the choice was made on (without its runs).

    See Also
    --------
    tune_controllers : what makes it.
    ttlqg.save_controller : the controller file ``ttlqg tune`` writes.
    """

    SCHEMA = "ttlqg.tune"
    WHAT = "tune result"
    FIELDS = frozenset({"winner", "controller", "model", "result"})

    winner: str
    controller: Controller
    model: DisturbanceModel
    replay: ReplayResult

    @property
    def result(self) -> dict[str, Any]:
        """The comparison's numbers, JSON-ready (:attr:`ReplayResult.scores`)."""
        return self.replay.scores

    def to_dict(self) -> dict[str, Any]:
        """Header, the winner, its controller document (as ``ttlqg tune`` writes it), the model and the scores."""
        config = self.replay.config
        controller = controller_document(self.controller, delay=config.delay, fs=config.fs, model=self.model)
        return {**self.header(), "winner": self.winner, "controller": controller, "model": self.model.to_dict(),
                "result": self.replay.scores}  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TuneResult:
        """Build from :meth:`to_dict` output (or a file's); the controller is rebuilt from its document."""
        cls.check(data)
        tuned = controller_kinds(tuned=True)
        if data["winner"] not in tuned:
            raise ParameterError(f"winner must be one of {list(tuned)}, got {data['winner']!r}")
        controller = controller_from_document(data["controller"])
        replayed = ReplayResult.from_dict({**ReplayResult.header(), "scores": data["result"], "runs": {}})
        return cls(data["winner"], controller, DisturbanceModel.from_dict(data["model"]), replayed)

    def scores(self) -> dict[str, Any]:
        """Held-back RMS, their ratio to the floor per controller, and the floor: JSON-ready."""
        replayed, tuned = self.replay, controller_kinds(tuned=True)
        return {
            "rms": {name: replayed.rms[name].tolist() for name in tuned},
            "ratio_to_floor": {name: replayed.ratio_to_floor[name].tolist() for name in tuned},
            "floor": replayed.floor.tolist(),
            "axis_names": replayed.axis_names,
            "n_train": replayed.config.n_train,
            "n_test": replayed.config.n_test,
        }


def tune_controllers(data: np.ndarray, fs: float, delay: int, **options: Any) -> TuneResult:
    """Train every ``TUNED`` kind (integrator, LQG, predictive) on the first part, keep the best on the rest.

    The comparison is :func:`replay_experiment`'s (the same training part, the same
    held-back part and floor); the winner has the lowest summed residual variance on
    the held-back part. Its controller is the replay's own (no second Riccati solve); a
    kind that learns from data is trained again on the raw training part, so that its
    mean carries the offset the loop will see.

    Parameters
    ----------
    data : ndarray, shape (n_samples, n_axes)
        Open-loop (or pseudo-open-loop) series, in units.
    fs : float
        Sampling frequency in Hz.
    delay : int
        Loop delay in whole frames.
    **options
        Passed to :func:`replay_experiment` (``train_fraction``, ``options``, the
        identification shorthands).

    Returns
    -------
    TuneResult

    See Also
    --------
    replay_experiment : the comparison.
    ttlqg.save_controller : write the winner as ``ttlqg tune`` does.

    Examples
    --------
    >>> import numpy as np, ttlqg as tt
    >>> rng = np.random.default_rng(0)
    >>> t = np.arange(6000) / 100.0
    >>> data = np.column_stack([np.sin(2 * np.pi * 9 * t), np.cos(2 * np.pi * 14 * t)])
    >>> data = data + 0.1 * rng.standard_normal(data.shape)
    >>> import pathlib, tempfile
    >>> tmp = pathlib.Path(tempfile.mkdtemp())
    >>> tuned = tt.tune_controllers(data, 100.0, 1, n_vibrations=1, refine=False)
    >>> tuned.winner
    'lqg'
    >>> path = tt.save_controller(tmp / "controller.json", tuned.controller, delay=1, fs=100.0)
    """
    replayed = replay_experiment(data, fs, delay, **options)
    tuned = controller_kinds(tuned=True)
    totals = {name: float(np.sum(np.square(replayed.rms[name]))) for name in tuned}
    winner = min(totals, key=totals.__getitem__)
    controller = replayed.controllers[winner]
    cls = controller_class(winner)
    if cls.TRAINED:
        train = np.asarray(data, dtype=float)[: replayed.config.n_train]
        inputs = DesignInputs(train.shape[1], replayed.delay, replayed.fs, model=replayed.model,
                              gain=replayed.integrator_gain, training=train)  # fmt: skip
        controller = cls.design(inputs)
    without_runs = replace(replayed, runs={}, controllers={})
    return TuneResult(winner, controller, replayed.model, without_runs)
