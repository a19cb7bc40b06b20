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
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .._version import __version__
from ..analysis import INTEGRATOR_GAINS
from ..disturbance import AXIS_NAMES
from ..errors import ParameterError, ShapeError
from ..persistence import Document, is_hdf5_path, to_jsonable, write_document

if TYPE_CHECKING:
    from ..disturbance import DisturbanceModel
    from ..simulate import SimulationResult

__all__ = [
    "replay_experiment",
    "ReplayResult",
    "tune_controllers",
    "TuneResult",
    "TUNED",
    "MAX_REPLAY_DELAY",
    "INTEGRATOR_GAINS",
]

TUNED = ("integrator", "lqg", "predictive")
"""The controllers :func:`tune_controllers` chooses among."""

MAX_REPLAY_DELAY = 100
"""Largest loop delay (frames) ``replay`` designs for: the LQG gains two states per frame of
delay, and 100 frames (0.1 s at 1 kHz) is beyond any AO loop."""

@dataclass(frozen=True)
class ReplayResult(Document):
    """What :func:`replay_experiment` measured.

    Attributes
    ----------
    scores : dict
        JSON-ready: ``rms`` (``openloop``, ``integrator``, ``lqg``, ``predictive`` and any
        extra controller: one value per axis, on the test part), ``floor`` (RMS of the
        d-step prediction error per axis, on the test part), ``ratio_to_floor``,
        ``integrator_gain``, ``training`` (predicted and replayed RMS of the integrator
        and the LQG on the training part), ``lqg_worse_than_integrator`` (axis names),
        ``warnings``, ``model`` (its document), ``config``.
    runs : dict of str to SimulationResult
        Each controller's replay on the test part.
    model : DisturbanceModel
        The model identified on the training part.
    """

    SCHEMA = "ttlqg.replay"
    WHAT = "replay result"

    scores: dict[str, Any]
    runs: dict[str, SimulationResult]
    model: DisturbanceModel

    @property
    def delay(self) -> int:
        """Loop delay in frames."""
        return int(self.scores["config"]["delay"])

    @property
    def fs(self) -> float:
        """Sampling frequency in Hz."""
        return float(self.scores["config"]["fs"])

    @property
    def axis_names(self) -> list[str]:
        """The measured axes."""
        return list(self.scores["config"]["axis_names"])

    def plot(self, *, title: str = "") -> Any:
        """Rejection transfer functions: replayed (the test part against open loop) and predicted."""
        from ..controllers import LQG, Integrator
        from ..plots import plot_rejection

        plant = self.model.to_statespace(delay=self.delay)
        controllers = {"integrator": Integrator(self.scores["integrator_gain"]), "lqg": LQG(plant)}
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
        """Build from :meth:`to_dict` output (or a file's)."""
        from ..disturbance import DisturbanceModel
        from ..simulate import SimulationResult

        cls.check(data)
        scores = data["scores"]
        runs = {name: SimulationResult.from_dict(run) for name, run in data["runs"].items()}
        return cls(scores, runs, DisturbanceModel.from_dict(scores["model"]))


def replay_experiment(
    data: np.ndarray,
    fs: float,
    delay: int,
    *,
    train_fraction: float = 0.5,
    n_vibrations: int | str = 10,
    ar_order: int | str = 2,
    refine: bool = True,
    floor_order: int | str = "aic",
    extra: dict[str, Any] | None = None,
) -> ReplayResult:
    """Identify and tune on a training part, then replay every controller on the rest.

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
    n_vibrations : int or "auto", optional
        Passed to :func:`ttlqg.identify`.
    ar_order : int or "auto", optional
        Passed to :func:`ttlqg.identify`.
    refine : bool, optional
        Passed to :func:`ttlqg.identify`.
    extra : dict of str to Controller, optional
        More controllers to replay beside the four (e.g. one read from a controller
        file), by name; their rows join ``rms`` and ``ratio_to_floor``.
    floor_order : int or "aic", optional
        Order of the d-step AR predictor that sets the floor (trained on the training
        part, scored on the test part); ``"aic"`` (default) chooses it.

    Returns
    -------
    ReplayResult
        The scores (JSON-ready), the runs on the test part and the model.
    """
    from .. import _validation as check
    from ..telemetry.checks import MIN_SAMPLES, check_resolvable, check_sampling_frequency

    # Every check that needs no fit comes first: a bad delay is refused in microseconds, not minutes.
    fs = check_sampling_frequency(fs)
    data = check.as_series(data, "data", min_length=2)
    delay = check.frame_count(delay, "delay", minimum=1)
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
    names = AXIS_NAMES if data.shape[1] == len(AXIS_NAMES) else tuple(f"axis{i}" for i in range(data.shape[1]))
    check_resolvable(data[:split], names)
    check_resolvable(data[split:], names)
    train, test = data[:split], data[split:]
    from ..controllers import LQG, Integrator, OpenLoop
    from ..identification import identify
    from ..prediction import fit_ar_predictor
    from ..predictive import Predictive
    from ..simulate import integrator_replay_variance, replay

    model = identify(train, fs, n_vibrations=n_vibrations, ar_order=ar_order, refine=refine).model
    plant = model.to_statespace(delay=delay)
    centred_train = train - train.mean(axis=0)
    variances = integrator_replay_variance(centred_train, INTEGRATOR_GAINS, delay)
    gains = INTEGRATOR_GAINS[np.argmin(variances, axis=0)]
    # One continuous run over the whole series (centred by the training mean, all the
    # controllers know), scored on the test part: the controllers enter it settled, as
    # the floor's predictor does with its lags in the training part.
    centred = data - train.mean(axis=0)
    controllers = {
        "openloop": OpenLoop(data.shape[1]),
        "integrator": Integrator(gains),
        "lqg": LQG(plant),
        # The data-driven alternative, trained on the same part: no model, a predictor.
        "predictive": Predictive.from_training(centred_train, delay),
    }
    for name, controller in (extra or {}).items():
        if name in controllers:
            raise ParameterError(f"extra controller name {name!r} is taken; choose another")
        controllers[name] = controller
    whole = replay(centred, controllers, delay)
    runs = {name: _part(run, slice(split, None)) for name, run in whole.items()}
    predictor = fit_ar_predictor(train, delay, order=floor_order)
    context = split - predictor.order - delay + 1  # the predictor's lags reach back into the training part
    floor = np.sqrt(predictor.error_variance(data[context:]))
    rms = {name: runs[name].rms.tolist() for name in controllers}
    settled = slice(split // 10, split)  # the first tenth of the training part lets the controllers settle
    training = _training_comparison(plant, controllers, {name: _part(run, settled) for name, run in whole.items()})
    names = list(model.measured_axis_names)
    worse, warnings = [], []
    for i, name in enumerate(names):
        reasons = [
            how
            for how in ("predicted", "replayed")
            # 0.5%: a tie (an f^-4 spectrum, where an integrator is near optimal) is not a verdict.
            if training[how]["lqg"][i] > training[how]["integrator"][i] * 1.005
        ]
        if reasons:
            worse.append(name)
            warnings.append(
                f"axis {name}: the LQG is {' and '.join(reasons)} worse than the tuned integrator on the training "
                "part; the model does not describe this axis well enough (see its adequacy and flags)"
            )
    for axis in model.axes:
        warnings += [f"axis {axis.name}: {flag}" for flag in (axis.fit.flags if axis.fit else ())]
    result = {
        "rms": rms,
        "floor": floor.tolist(),
        "ratio_to_floor": {name: (np.array(values) / floor).tolist() for name, values in rms.items()},
        "integrator_gain": gains.tolist(),
        "training": training,
        "lqg_worse_than_integrator": worse,
        "warnings": warnings,
        "model": to_jsonable(model.to_dict()),  # JSON-ready: the adequacy's integer keys as text
        "config": {
            "fs": fs,
            "delay": delay,
            "train_fraction": train_fraction,
            "n_train": int(split),
            "n_test": int(test.shape[0]),
            "n_vibrations": n_vibrations,
            "ar_order": ar_order,
            "refine": refine,
            "floor_order": predictor.order,
            "floor": "AR predictor (order by AIC unless given) trained on the training part, scored on the test part",
            "floor_units": "rms",
            "axis_names": names,
            "software_version": __version__,
        },
    }
    return ReplayResult(result, runs, model)


def _part(run: SimulationResult, part: slice) -> SimulationResult:
    """The samples ``part`` of a run."""
    from ..simulate import SimulationResult

    noiseless = None if run.noiseless_residuals is None else run.noiseless_residuals[part]
    return SimulationResult(run.name, run.residuals[part], run.commands[part], noiseless)


def _training_comparison(
    plant: Any, controllers: dict[str, Any], runs: dict[str, SimulationResult]
) -> dict[str, dict[str, list[float]]]:
    """RMS of the integrator and the LQG on the training part: predicted by the model and replayed."""
    from ..analysis import predicted_variance
    from ..errors import UnstableClosedLoopError

    predicted = {}
    for name in ("integrator", "lqg"):
        try:
            predicted[name] = np.sqrt(predicted_variance(plant, controllers[name])).tolist()
        except UnstableClosedLoopError:
            predicted[name] = [float("inf")] * plant.n_outputs
    return {"predicted": predicted, "replayed": {name: runs[name].rms.tolist() for name in ("integrator", "lqg")}}


@dataclass(frozen=True)
class TuneResult(Document):
    """What :func:`tune_controllers` measured and chose.

    Attributes
    ----------
    winner : str
        The controller with the lowest residual variance on the held-back part, summed
        over the axes (one of :data:`TUNED`).
    controller : Controller
        The winner, ready to run: trained on the training part as in the comparison.
    model : DisturbanceModel
        The model identified on the training part (the LQG's).
    result : dict
        :func:`replay_experiment`'s result, whose scores the choice was made on.
    """

    SCHEMA = "ttlqg.tune"
    WHAT = "tune result"

    winner: str
    controller: Any
    model: Any
    result: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        """Header, the winner, its controller document (as ``ttlqg tune`` writes it), the model and the scores."""
        from ..controller_file import controller_document

        config = self.result["config"]
        controller = controller_document(self.controller, delay=config["delay"], fs=config["fs"], model=self.model)
        return {**self.header(), "winner": self.winner, "controller": controller, "model": self.model.to_dict(),
                "result": self.result}  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TuneResult:
        """Build from :meth:`to_dict` output (or a file's); the controller is rebuilt from its document."""
        from ..controller_file import controller_from_document
        from ..disturbance import DisturbanceModel

        cls.check(data)
        if data["winner"] not in TUNED:
            raise ParameterError(f"winner must be one of {list(TUNED)}, got {data['winner']!r}")
        controller = controller_from_document(data["controller"])
        return cls(data["winner"], controller, DisturbanceModel.from_dict(data["model"]), data["result"])

    def scores(self) -> dict[str, Any]:
        """Held-back RMS, their ratio to the floor per controller, and the floor: JSON-ready."""
        return {
            "rms": {name: self.result["rms"][name] for name in TUNED},
            "ratio_to_floor": {name: self.result["ratio_to_floor"][name] for name in TUNED},
            "floor": self.result["floor"],
            "axis_names": self.result["config"]["axis_names"],
            "n_train": self.result["config"]["n_train"],
            "n_test": self.result["config"]["n_test"],
        }


def tune_controllers(data: np.ndarray, fs: float, delay: int, **options: Any) -> TuneResult:
    """Train integrator, LQG and predictive on the first part, score them on the rest, keep the best.

    The comparison is :func:`replay_experiment`'s (the same training part, the same
    held-back part and floor); the winner has the lowest summed residual variance on
    the held-back part.

    Parameters
    ----------
    data : ndarray, shape (n_samples, n_axes)
        Open-loop (or pseudo-open-loop) series, in units.
    fs : float
        Sampling frequency in Hz.
    delay : int
        Loop delay in whole frames.
    **options
        Passed to :func:`replay_experiment` (``train_fraction``, identification options).

    Returns
    -------
    TuneResult
    """
    from ..controllers import LQG, Integrator
    from ..predictive import Predictive

    replayed = replay_experiment(data, fs, delay, **options)
    result, model = replayed.scores, replayed.model
    totals = {name: float(np.sum(np.square(result["rms"][name]))) for name in TUNED}
    winner = min(totals, key=totals.__getitem__)
    split = result["config"]["n_train"]
    train = np.asarray(data, dtype=float)[:split]
    if winner == "integrator":
        controller: Any = Integrator(result["integrator_gain"])
    elif winner == "lqg":
        controller = LQG(model.to_statespace(delay=delay))
    else:  # trained on the raw series, so that its mean carries the offset the loop will see
        controller = Predictive.from_training(train, delay)
    return TuneResult(winner, controller, model, result)
