r"""One re-tune of a closed loop: identify from its telemetry, design an LQG, decide (:class:`TuningEvent`).

:func:`design_from_closed_loop` is the pure function :class:`ttlqg.SelfTuning` runs at
each re-tune (in its worker, in real time): from the measurements and the commands the
loop applied it rebuilds the pseudo-open loop, identifies a model on the window's head,
designs the LQG and says whether it is worth switching to (a :class:`TuningDesign`),
with the reason.

The choice is made as ``ttlqg tune`` makes it, on data the design did not see: the
design and the running controller are both replayed on the window's pseudo-open loop
and scored on its held-back tail. The model's adequacy verdict is reported beside the
decision, never a veto: a model the verdict finds wanting can still be far better than
the running controller (an integrator at twice the floor), and a veto would keep the
loop there; the held-back comparison is what says whether the switch pays.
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
from ..errors import ParameterError, TtlqgError, UnstableClosedLoopError
from ..simulate import replay
from ..telemetry.checks import MIN_SAMPLES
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
    controller : LQG or None
        The new design (None when none could be made).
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
    controller: LQG | None = None
    predicted_new: tuple[float, ...] | None = None
    predicted_running: tuple[float, ...] | None = None
    adequacy: tuple[float, ...] | None = None
    model: dict[str, Any] | None = None
    frames_used: int = 0
    frames_filled: int = 0
    seconds: float = 0.0
    held_back_new: tuple[float, ...] | None = None
    held_back_running: tuple[float, ...] | None = None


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
    held_back_new, held_back_running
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
                   numbers(data.get("held_back_running")))  # fmt: skip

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
    """Identify from closed-loop telemetry, design an LQG, and decide whether it should take over.

    The window's pseudo-open loop is cut as :func:`ttlqg.identify` cuts it for its verdict
    (the last ``holdout`` of it held back): the model is identified and the LQG designed
    on the head; the design and the running controller are then both replayed on the
    whole window and the design is switched in when its residual variance on the tail
    (summed over axes) beats the running controller's by ``improvement``. The model's
    adequacy verdict is reported in the reason, not used to refuse.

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
    # SelfTuning) and must not load lmfit when they start; the design worker loads it.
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
    try:
        model = identify(pol[:split], fs, **options.kwargs()).model
        plant = model.to_statespace(delay)
        controller = LQG(plant, name="LQG (self-tuned)", model=model)
    except TtlqgError as error:
        return refuse(f"no design from {split} frames: {error}", frames_used=n_frames, frames_filled=filled)
    new = tuple(float(v) for v in predicted_variance(plant, controller))
    try:
        old = tuple(float(v) for v in predicted_variance(plant, running))
    except (UnstableClosedLoopError, ParameterError):
        old = tuple(float("inf") for _ in new)
    adequacy = tuple(float(axis.fit.adequacy.get(whole, np.nan)) if axis.fit else np.nan for axis in model.axes)
    held_new: tuple[float, ...] | None = None
    held_running: tuple[float, ...] | None = None
    if split < n_frames:
        try:
            held_new, held_running = _held_back_variances(pol, split, delay, controller, running)
        except TtlqgError as error:
            return refuse(f"the design could not be replayed on the window: {error}", controller=controller,
                          frames_used=n_frames, frames_filled=filled)  # fmt: skip
    known = dict(
        frames_filled=filled,
        predicted_new=new,
        predicted_running=old,
        adequacy=adequacy,
        model=model.to_dict(),
        frames_used=n_frames,
        held_back_new=held_new,
        held_back_running=held_running,
    )
    if held_new is not None and held_running is not None:  # both or neither
        total_new, total_old = sum(held_new), sum(held_running)
        judged = f"on the held-back last {n_frames - split} frames"
    else:
        total_new, total_old, judged = sum(new), sum(old), f"as predicted ({n_frames} frames hold no held-back tail)"
    if not total_new < total_old * (1.0 - improvement):
        return refuse(
            f"the design is no better than the running {running.name} {judged}: variance {total_new:.4g} "
            f"against {total_old:.4g} (needs {improvement:.1%} less)",
            controller=controller,
            **known,
        )
    gain = "the running one cannot close this loop" if not np.isfinite(total_old) else (
        f"{1 - total_new / total_old:.1%} less variance than the running {running.name}")  # fmt: skip
    notes = ""
    worst = max((a for a in adequacy if np.isfinite(a)), default=np.nan)
    if np.isfinite(worst) and worst > ADEQUACY_LIMIT:
        # Reported, not a veto: the held-back tail has just shown the switch pays.
        notes += (f" (the model predicts {worst:.3f}x as badly as the best linear predictor, above "
                  f"{ADEQUACY_LIMIT:g}: its class misses part of this spectrum)")  # fmt: skip
    if filled:
        notes += f" ({filled} dropped frames bridged)"
    return TuningDesign(
        True,
        f"{gain} {judged}{notes}",
        controller,
        seconds=time.perf_counter() - started,
        **known,
    )


def _held_back_variances(
    pol: NDArray, split: int, delay: float, design: LQG, running: Controller
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Mean square residual per axis on ``pol[split:]`` of the design and the running controller, replayed on ``pol``.

    Both run from the window's first frame (the head is their warm-up) on copies, so
    neither the loop's controller nor the design's state is touched. A running controller
    that cannot close this loop (refused by :func:`ttlqg.replay`'s check) scores ``inf``.
    """
    runs = replay(pol, {"design": copy.deepcopy(design)}, delay)
    held_new = tuple(float(v) for v in np.mean(runs["design"].residuals[split:] ** 2, axis=0))
    try:
        runs = replay(pol, {"running": copy.deepcopy(running)}, delay)
    except (UnstableClosedLoopError, ParameterError):
        return held_new, tuple(float("inf") for _ in held_new)
    return held_new, tuple(float(v) for v in np.mean(runs["running"].residuals[split:] ** 2, axis=0))
