"""Tune for a delay that jumps: identify on one part of a series, replay every candidate on the rest, on the modes.

:func:`tune_for_delay_modes` is ``ttlqg tune --delay-model``: the model is identified on
the training part (:func:`ttlqg.identify`); the candidates are the designs of
:func:`ttlqg.compare_markov_delay` (the LQG for each mode and for the mean delay, the
mode-independent one, the mode-dependent one, the best integrator on the jumping delay);
each is replayed on the held-back part with one delay-mode sequence for all
(:func:`ttlqg.replay_markov_delay`: the recorded modes where given, else drawn from the
chain), and the one with the lowest residual variance there, summed over the axes, wins.
A candidate that is not mean-square stable on the chain is not replayed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import _validation as check
from ..controller_file import controller_document, controller_from_document
from ..controllers import Controller
from ..disturbance import DisturbanceModel
from ..errors import ParameterError, UnstableClosedLoopError
from ..identification import IdentifyOptions, identify
from ..markov_delay import JumpPlant, MarkovDelay, jump_designs, jump_variance, replay_markov_delay
from ..persistence import Document

__all__ = ["DelayModesTuning", "tune_for_delay_modes"]

SETTLE_FRAMES = 200
"""Frames of each replay left out of its score: the controllers start from rest."""


@dataclass(frozen=True, eq=False)
class DelayModesTuning(Document):
    """What :func:`tune_for_delay_modes` measured and chose.

    Attributes
    ----------
    winner : str
        The candidate with the lowest held-back residual variance (summed over the axes).
    controller : Controller
        The winner, ready to run (a ``markov-lqg`` needs the loop to tell it each frame's mode).
    model : DisturbanceModel
        The model identified on the training part.
    chain : MarkovDelay
        The delay modes.
    scores : dict
        Per candidate: held-back ``rms`` per axis, the ``predicted`` variance per axis
        (:func:`ttlqg.jump_variance`, measured residual) or None when not mean-square stable,
        and the frames replayed.
    """

    SCHEMA: ClassVar[str] = "ttlqg.delay_modes_tuning"
    WHAT: ClassVar[str] = "delay-modes tuning"

    winner: str
    controller: Controller
    model: DisturbanceModel
    chain: MarkovDelay
    scores: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        """Header, the winner and its controller document, the model, the chain and the scores."""
        delay = max(1, int(np.floor(self.chain.delays[0] + 1e-9)))
        document = controller_document(self.controller, delay=delay, fs=self.model.fs, model=self.model)
        return {**self.header(), "winner": self.winner, "controller": document, "model": self.model.to_dict(),
                "chain": self.chain.to_dict(), "scores": self.scores}  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DelayModesTuning:
        """Build from :meth:`to_dict` output (or a file's); the controller is rebuilt from its document."""
        cls.check(data)
        return cls(str(data["winner"]), controller_from_document(data["controller"]),
                   DisturbanceModel.from_dict(data["model"]), MarkovDelay.from_dict(data["chain"]),
                   dict(data["scores"]))  # fmt: skip


def tune_for_delay_modes(
    data: ArrayLike,
    fs: float,
    chain: MarkovDelay,
    *,
    modes: ArrayLike | None = None,
    train_fraction: float = 0.5,
    seed: int = 0,
    options: IdentifyOptions | dict[str, Any] | None = None,
) -> DelayModesTuning:
    """Identify on the first part, replay each candidate on the rest on the delay modes, keep the best (module doc).

    Parameters
    ----------
    data : array_like, shape (n_samples, n_axes)
        Open-loop (or pseudo-open-loop) telemetry, units.
    fs : float
        Frame rate, Hz.
    chain : MarkovDelay
        The loop's delay modes (``ttlqg delay-modes``).
    modes : array_like of int, shape (n_samples,), optional
        The recorded mode of each frame (indices into ``chain.delays``); default: drawn from
        the chain for the held-back part.
    train_fraction : float, optional
        Share of the series identified on. Default 0.5.
    seed : int, optional
        Seed of the drawn modes.
    options : IdentifyOptions or dict, optional
        The identification's options (``ttlqg tune``'s), or keywords of :func:`ttlqg.identify`.

    Returns
    -------
    DelayModesTuning
    """
    series = check.as_series(data, "data", min_length=4 * SETTLE_FRAMES)
    fs = check.positive(fs, "fs")
    if not isinstance(chain, MarkovDelay):
        raise ParameterError(f"chain must be a ttlqg.MarkovDelay, got {type(chain).__name__}")
    if chain.fs is not None and not np.isclose(chain.fs, fs):
        raise ParameterError(f"the delay modes were measured at {chain.fs:g} Hz, the data is at {fs:g} Hz")
    fraction = check.positive(train_fraction, "train_fraction")
    if not 0.1 <= fraction <= 0.9:
        raise ParameterError(f"train_fraction must be in [0.1, 0.9], got {fraction}")
    n_train = round(fraction * series.shape[0])
    train, test = series[:n_train], series[n_train:]
    if test.shape[0] < 2 * SETTLE_FRAMES:
        raise ParameterError(f"the held-back part has {test.shape[0]} frames: at least {2 * SETTLE_FRAMES} needed")
    test_modes = None
    if modes is not None:
        recorded = np.asarray(modes)
        if recorded.shape != (series.shape[0],):
            raise ParameterError(f"modes must hold one mode per frame ({series.shape[0]}), got shape {recorded.shape}")
        test_modes = recorded[n_train:]
    keywords = options.kwargs() if isinstance(options, IdentifyOptions) else dict(options or {})
    model = identify(train - train.mean(axis=0), fs, **keywords).model
    plant = JumpPlant.from_model(model, chain)
    candidates = {name: controller for name, (controller, _, _) in jump_designs(model, plant).items()}
    predicted: dict[str, NDArray | None] = {}
    for name, controller in candidates.items():
        try:
            predicted[name] = jump_variance(plant, controller)
        except UnstableClosedLoopError:
            predicted[name] = None
    stable = {name: c for name, c in candidates.items() if predicted[name] is not None}
    runs, used = replay_markov_delay(test - train.mean(axis=0), stable, chain, test_modes, seed=seed)
    rms = {name: np.sqrt(np.mean(run.residuals[SETTLE_FRAMES:] ** 2, axis=0)) for name, run in runs.items()}
    winner = min(rms, key=lambda name: float(np.sum(rms[name] ** 2)))
    scores = {
        "rms": {name: value.tolist() for name, value in rms.items()},
        "predicted": {name: None if value is None else value.tolist() for name, value in predicted.items()},
        "n_train": n_train,
        "n_test": int(test.shape[0]),
        "modes_recorded": modes is not None,
        "mode_shares_replayed": (np.bincount(used, minlength=chain.n_modes) / used.size).tolist(),
        "axis_names": [axis.name for axis in model.axes],
    }
    return DelayModesTuning(winner, candidates[winner], model, chain, scores)
