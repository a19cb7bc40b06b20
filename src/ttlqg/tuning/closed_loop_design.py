r"""One re-tune of a closed loop: identify from its telemetry, design the candidates, decide (:class:`TuningEvent`).

:func:`design_from_closed_loop` is the pure function :class:`ttlqg.SelfTuning` runs at
each re-tune (in its worker, in real time): from the measurements and the commands the
loop applied it rebuilds the pseudo-open loop, identifies a model on the window's head,
designs the LQG, trains the predictive controller and says whether the better of them is
worth switching to (a :class:`TuningDesign`), with the reason.

The choice is made as ``ttlqg tune`` makes it, on data the design did not see: the
candidates (the LQG on the identified model, and the long-memory predictive controller
trained on the same head, :class:`ttlqg.Predictive`) and the running controller are all
replayed on the window's pseudo-open loop and scored on its held-back tail; the best
candidate is switched in when it beats the running controller by the margin. The
model's adequacy verdict is reported beside the decision, never a veto: a model the
verdict finds wanting can still be far better than the running controller (an
integrator at twice the floor), and where its class misses part of a crowded spectrum
the predictive candidate wins the comparison; a veto would keep the loop at the
integrator. The held-back comparison is what says whether the switch pays.
"""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ..analysis import predicted_variance
from ..controllers import LQG, Controller
from ..disturbance import default_axis_names
from ..errors import ParameterError, TtlqgError, UnstableClosedLoopError
from ..predictive import Predictive
from ..simulate import replay
from ..telemetry.checks import MIN_SAMPLES, check_resolvable
from ..telemetry.pol import pseudo_open_loop

if TYPE_CHECKING:
    from ..identification import IdentifyOptions

__all__ = [
    "TuningDesign",
    "TuningEvent",
    "design_from_closed_loop",
    "MAX_FILLED_GAP",
    "DEFAULT_IMPROVEMENT",
    "MIN_HELD_BACK_FRAMES",
]

logger = logging.getLogger(__name__)

MAX_FILLED_GAP = 2
"""Longest run of dropped frames a re-tune fills by linear interpolation (longer gaps split the window)."""

DEFAULT_IMPROVEMENT = 0.02
"""A design must beat the running controller by this fraction of residual variance to be switched in.

Scored on the window's held-back tail, which neither saw: the margin is hysteresis
against the tail's sampling error (a few hundred frames of a coloured residual), so
that two controllers alike do not take turns. Where the window is too short for a
tail, both are scored on the plant just identified, for which the new design is
optimal by construction (it looks 0.5-1% better on a stationary disturbance, measured
on the paper's models): the margin then also covers that bias."""

MIN_HELD_BACK_FRAMES = 64
"""Fewest frames in the held-back tail the choice is made on, with at least
:data:`ttlqg.telemetry.checks.MIN_SAMPLES` before it to identify from (identify's own
rule for its verdict); a shorter window is judged by the predicted variances."""


@dataclass(frozen=True)
class TuningDesign:
    """What one re-tune found (:func:`design_from_closed_loop`).

    Attributes
    ----------
    accepted : bool
        True when the design should replace the running controller.
    reason : str
        Why, in words.
    controller : LQG or Predictive or None
        The best design (None when none could be made): the LQG, or the predictive
        controller where it did better on the held-back tail.
    predicted_new, predicted_running : tuple of float or None
        Predicted residual variance per axis of the design and of the running controller, on
        the identified plant (units squared; ``inf`` for an unstable loop).
    adequacy : tuple of float or None
        Each axis's adequacy verdict at the loop's delay (1: as good as any linear predictor),
        reported: it is not what decides.
    held_back_new, held_back_running : tuple of float or None
        Mean square residual per axis of the design and of the running controller, both
        replayed on the window's pseudo-open loop and scored on its held-back tail (units
        squared; ``inf`` where the running controller cannot close this loop; None where
        the window has no tail). What the decision compares.
    held_back_designs : dict of str to tuple of float, or None
        The same for every candidate design, by its name (the LQG's and the predictive
        controller's); ``held_back_new`` is the best one's. None where the window has no tail.
    model : dict or None
        The identified model (:meth:`ttlqg.DisturbanceModel.to_dict`).
    frames_used : int
        Pseudo-open-loop frames of the window: the head the model is identified from and
        the held-back tail the choice is made on.
    frames_filled : int
        Dropped frames among them, bridged by linear interpolation (runs of at most
        :data:`MAX_FILLED_GAP`).
    seconds : float
        Time the re-tune took.
    """

    accepted: bool
    reason: str
    controller: LQG | Predictive | None = None
    predicted_new: tuple[float, ...] | None = None
    predicted_running: tuple[float, ...] | None = None
    adequacy: tuple[float, ...] | None = None
    model: dict[str, Any] | None = None
    frames_used: int = 0
    frames_filled: int = 0
    seconds: float = 0.0
    held_back_new: tuple[float, ...] | None = None
    held_back_running: tuple[float, ...] | None = None
    held_back_designs: dict[str, tuple[float, ...]] | None = None


@dataclass(frozen=True)
class TuningEvent:
    """One re-tune of a :class:`SelfTuning` loop, as logged.

    Attributes
    ----------
    requested : int
        The last frame of the telemetry the re-tune used.
    frame : int
        The frame the decision took effect at: the new controller's first command when
        accepted, the frame the refusal was known at otherwise.
    accepted : bool
    reason : str
    controller : str
        The controller running after the decision.
    predicted_new, predicted_running, adequacy, model, frames_used, frames_filled, seconds
        As in :class:`TuningDesign`.
    held_back_new, held_back_running, held_back_designs
        As in :class:`TuningDesign`.
    """

    requested: int
    frame: int
    accepted: bool
    reason: str
    controller: str
    predicted_new: tuple[float, ...] | None = None
    predicted_running: tuple[float, ...] | None = None
    adequacy: tuple[float, ...] | None = None
    model: dict[str, Any] | None = field(default=None, repr=False)
    frames_used: int = 0
    frames_filled: int = 0
    seconds: float = 0.0
    held_back_new: tuple[float, ...] | None = None
    held_back_running: tuple[float, ...] | None = None
    held_back_designs: dict[str, tuple[float, ...]] | None = None

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TuningEvent:
        """Build from :meth:`to_dict` output (as saved in a run's metadata; None back to infinity)."""

        def numbers(values: list[float | None] | None) -> tuple[float, ...] | None:
            return None if values is None else tuple(float("inf") if v is None else float(v) for v in values)

        return cls(int(data["requested"]), int(data["frame"]), bool(data["accepted"]), str(data["reason"]),
                   str(data["controller"]), numbers(data.get("predicted_new")),
                   numbers(data.get("predicted_running")), numbers(data.get("adequacy")), data.get("model"),
                   int(data.get("frames_used", 0)), int(data.get("frames_filled", 0)),
                   float(data.get("seconds", 0.0)), numbers(data.get("held_back_new")),
                   numbers(data.get("held_back_running")),
                   None if data.get("held_back_designs") is None else
                   {str(name): numbers(values) for name, values in data["held_back_designs"].items()})  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (infinite variances and verdicts not computed as None)."""

        def numbers(values: tuple[float, ...] | None) -> list[float | None] | None:
            return None if values is None else [v if np.isfinite(v) else None for v in values]

        return {
            "requested": int(self.requested),
            "frame": int(self.frame),
            "accepted": bool(self.accepted),
            "reason": self.reason,
            "controller": self.controller,
            "predicted_new": numbers(self.predicted_new),
            "predicted_running": numbers(self.predicted_running),
            "adequacy": numbers(self.adequacy),
            "model": self.model,
            "frames_used": int(self.frames_used),
            "frames_filled": int(self.frames_filled),
            "seconds": float(self.seconds),
            "held_back_new": numbers(self.held_back_new),
            "held_back_running": numbers(self.held_back_running),
            "held_back_designs": None if self.held_back_designs is None else
            {name: numbers(values) for name, values in self.held_back_designs.items()},
        }


def _fill_short_gaps(rows: NDArray, longest: int = MAX_FILLED_GAP) -> tuple[NDArray, int]:
    """Rows with runs of at most ``longest`` NaN rows between measured ones filled linearly; how many were."""
    missing = ~np.all(np.isfinite(rows), axis=1)
    if not missing.any():
        return rows, 0
    filled = rows.copy()
    count = 0
    index = np.flatnonzero(missing)
    starts = index[np.r_[True, np.diff(index) > 1]]
    ends = index[np.r_[np.diff(index) > 1, True]]
    for start, end in zip(starts, ends, strict=True):
        if end - start + 1 > longest or start == 0 or end == rows.shape[0] - 1:
            continue  # a long gap, or one at an edge: left for the stretch to avoid
        weights = (np.arange(start, end + 1) - (start - 1)) / (end - start + 2)
        filled[start : end + 1] = (1 - weights)[:, None] * rows[start - 1] + weights[:, None] * rows[end + 1]
        count += end - start + 1
    return filled, int(count)


def _longest_finite_stretch(rows: NDArray) -> slice:
    """The longest run of consecutive rows without a NaN."""
    finite = np.all(np.isfinite(rows), axis=1)
    best, start, best_slice = 0, None, slice(0, 0)
    for index, ok in enumerate(np.append(finite, False)):
        if ok and start is None:
            start = index
        elif not ok and start is not None:
            if index - start > best:
                best, best_slice = index - start, slice(start, index)
            start = None
    return best_slice


def design_from_closed_loop(
    residuals: NDArray,
    commands: NDArray,
    fs: float,
    delay: float,
    running: Controller,
    *,
    improvement: float = DEFAULT_IMPROVEMENT,
    identify_options: IdentifyOptions | Mapping[str, Any] | None = None,
) -> TuningDesign:
    """Identify from closed-loop telemetry, design the candidates, and decide whether the best should take over.

    The window's pseudo-open loop is cut as :func:`ttlqg.identify` cuts it for its verdict
    (the last ``holdout`` of it held back). On the head, the model is identified and the
    LQG designed, and the predictive controller is trained
    (:meth:`ttlqg.Predictive.from_training`: history and ridge validated up to 512 lags).
    The candidates and the running controller are then all replayed on the whole window;
    the candidate with the lowest residual variance on the tail (summed over axes) is
    switched in when it beats the running controller's by ``improvement`` (the LQG is
    kept over the predictive controller unless that beats it by ``improvement`` too). Either
    candidate may be missing (a failed identification leaves the predictive one; a window
    without a tail, the LQG alone, judged by prediction). The model's adequacy verdict
    is reported in the reason, not used to refuse.

    Parameters
    ----------
    residuals : ndarray, shape (n_frames, n_axes)
        The loop's measurements :math:`y_k` (NaN for frames without one).
    commands : ndarray, shape (n_frames, n_axes)
        The commands :math:`u_k` it issued at the same frames (corrector positions, which add).
    fs : float
        Frame rate in Hz.
    delay : float
        Loop delay in frames, ``>= 1``, whole or fractional (a command issued at frame ``k``
        first shows in ``y_{k+delay}``; :func:`ttlqg.pseudo_open_loop`).
    running : Controller
        The controller in the loop now, replayed (a copy: the loop's own is not touched) and
        scored on the identified plant.
    improvement : float, optional
        Fraction by which the design's residual variance on the held-back tail (summed over
        axes) must beat the running controller's; where the window is too short for a tail
        (:data:`MIN_HELD_BACK_FRAMES`), their predicted variances on the identified plant.
    identify_options : IdentifyOptions or mapping, optional
        How to identify (:func:`ttlqg.identify`; its adequacy is always scored at ``delay``,
        and its ``holdout`` is the tail held back for the choice).

    Returns
    -------
    TuningDesign
        Never raises for what the data do: a failed identification or design is a refusal
        with its reason.
    """
    # Deferred, not for a cycle: the real-time processes import this module (through
    # SelfTuning) and must not load the identification when they start; the design worker loads it.
    from ..identification import ADEQUACY_LIMIT, IdentifyOptions, identify

    started = time.perf_counter()
    given = identify_options if identify_options is not None else IdentifyOptions()
    options = given if isinstance(given, IdentifyOptions) else IdentifyOptions(**given)
    whole = max(1, round(delay))  # the adequacy verdict is scored at whole frames
    options = options.replace(adequacy_delays=(whole,))

    def refuse(reason: str, **known: Any) -> TuningDesign:
        return TuningDesign(False, reason, seconds=time.perf_counter() - started, **known)

    # Dropped frames have no measurement: short gaps are bridged (and counted in the reason),
    # and the longest stretch without a longer one is identified.
    residuals, filled = _fill_short_gaps(np.asarray(residuals, dtype=float))
    stretch = _longest_finite_stretch(residuals)
    if stretch.stop - stretch.start <= delay:
        return refuse("no stretch of measured frames longer than the delay in the window")
    pol = pseudo_open_loop(residuals[stretch], commands[stretch], delay, commands_add=True)
    n_frames = pol.shape[0]
    split = n_frames - round(options.holdout * n_frames)
    if split < MIN_SAMPLES or n_frames - split < MIN_HELD_BACK_FRAMES:
        split = n_frames  # too short to hold a tail back: identified on all of it, judged by prediction
    designs: dict[str, LQG | Predictive] = {}
    model = plant = None
    failure = ""
    try:
        model = identify(pol[:split], fs, **options.kwargs()).model
        plant = model.to_statespace(delay)
        designs["LQG"] = LQG(plant, name="LQG (self-tuned)", model=model)
    except TtlqgError as error:
        failure = f"no LQG: {error}"
    if split < n_frames:
        # The model-free candidate, on the same head: where the model's class misses part of
        # the spectrum (a crowded one), the validated long predictor can still reach the floor.
        try:
            # identify's refusals of data no fit can describe (a dead axis, one below float64's
            # resolution, outliers) hold for the model-free fit too: it is not fitted silently.
            check_resolvable(pol[:split], default_axis_names(pol.shape[1]))
            designs["predictive"] = Predictive.from_training(pol[:split], delay)
            designs["predictive"].name = "predictive (self-tuned)"
        except TtlqgError as error:
            failure += f"{'; ' if failure else ''}no predictive controller: {error}"
    if not designs:
        return refuse(f"no design from {split} frames: {failure}", frames_used=n_frames, frames_filled=filled)
    lqg = designs.get("LQG")
    new: tuple[float, ...] | None = None
    old: tuple[float, ...] | None = None
    adequacy: tuple[float, ...] | None = None
    if lqg is not None and plant is not None and model is not None:
        new = tuple(float(v) for v in predicted_variance(plant, lqg))
        try:
            old = tuple(float(v) for v in predicted_variance(plant, running))
        except (UnstableClosedLoopError, ParameterError):
            old = tuple(float("inf") for _ in new)
        adequacy = tuple(float(axis.fit.adequacy.get(whole, np.nan)) if axis.fit else np.nan for axis in model.axes)
    known: dict[str, Any] = dict(
        frames_filled=filled,
        predicted_new=new,
        predicted_running=old,
        adequacy=adequacy,
        model=None if model is None else model.to_dict(),
        frames_used=n_frames,
    )
    totals: dict[str, float] = {}  # each candidate's held-back variance, summed over the axes
    if split < n_frames:
        try:
            held = {name: _held_back_variance(pol, split, delay, design) for name, design in designs.items()}
            held_running = _held_back_variance(pol, split, delay, running)
        except TtlqgError as error:
            return refuse(f"the designs could not be replayed on the window: {error}", controller=designs.get("LQG"),
                          **known)  # fmt: skip
        totals = {name: sum(variances) for name, variances in held.items()}
        # The model's design unless the model-free one beats it by the same margin: the
        # margin is the tail's sampling error, and on a tie the LQG keeps the physics (its
        # model, its report) and a step that does not grow with the history.
        best = min(totals, key=totals.__getitem__)
        if "LQG" in totals and totals[best] >= totals["LQG"] * (1.0 - improvement):
            best = "LQG"
        known.update(held_back_new=held[best], held_back_running=held_running, held_back_designs=held)
        if not np.isfinite(totals[best]):
            return refuse(f"no design could close the loop on the window's last {n_frames - split} frames",
                          controller=designs[best], **known)  # fmt: skip
        total_new, total_old = totals[best], sum(held_running)
        judged = f"on the held-back last {n_frames - split} frames"
    else:
        best = "LQG"
        total_new, total_old = sum(new), sum(old)
        judged = f"as predicted ({n_frames} frames hold no held-back tail)"
    controller = designs[best]
    if not total_new < total_old * (1.0 - improvement):
        return refuse(
            f"no design is better than the running {running.name} {judged}: the {best}'s variance {total_new:.4g} "
            f"against {total_old:.4g} (needs {improvement:.1%} less)",
            controller=controller,
            **known,
        )
    gain = "the running one cannot close this loop" if not np.isfinite(total_old) else (
        f"{1 - total_new / total_old:.1%} less variance than the running {running.name}")  # fmt: skip
    notes = ""
    if isinstance(controller, Predictive):
        # Chosen on the tail; what runs is trained on the whole window, as ``ttlqg tune``
        # retrains its winner: on a crowded spectrum a fifth more record is worth having
        # (lines narrower than a bin are resolved by the record's length).
        try:
            retrained = Predictive.from_training(pol, delay)
            retrained.name = controller.name
            controller = retrained
            notes += f" (trained again on all {n_frames} frames)"
        except TtlqgError as error:
            notes += f" (kept as trained on the head: {error})"
    for name, total in totals.items():
        if name != best and np.isfinite(total):
            notes += f" (the {name}'s variance there: {total:.4g} against {total_new:.4g})"
    worst = max((a for a in adequacy or () if np.isfinite(a)), default=np.nan)
    if np.isfinite(worst) and worst > ADEQUACY_LIMIT:
        # Reported, not a veto: the held-back tail has just shown the switch pays.
        notes += (f" (the model predicts {worst:.3f}x as badly as the best linear predictor, above "
                  f"{ADEQUACY_LIMIT:g}: its class misses part of this spectrum)")  # fmt: skip
    if failure:
        notes += f" ({failure})"
    if filled:
        notes += f" ({filled} dropped frames bridged)"
    return TuningDesign(
        True,
        f"the {best}: {gain} {judged}{notes}",
        controller,
        seconds=time.perf_counter() - started,
        **known,
    )


def _held_back_variance(pol: NDArray, split: int, delay: float, controller: Controller) -> tuple[float, ...]:
    """Mean square residual per axis on ``pol[split:]`` of ``controller`` replayed on the whole of ``pol``.

    It runs from the window's first frame (the head is its warm-up) on a copy, so neither
    the loop's controller nor a design's state is touched. A controller that cannot close
    this loop (refused by :func:`ttlqg.replay`'s check, or diverging on it) scores ``inf``.
    """
    try:
        runs = replay(pol, {"scored": copy.deepcopy(controller)}, delay)
    except (UnstableClosedLoopError, ParameterError):
        return tuple(float("inf") for _ in range(pol.shape[1]))
    with np.errstate(over="ignore", invalid="ignore"):
        variance = np.mean(runs["scored"].residuals[split:] ** 2, axis=0)
    return tuple(float(v) if np.isfinite(v) else float("inf") for v in variance)
