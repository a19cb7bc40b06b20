"""The loop delay of a bench, measured: a random step sequence on the correction channel.

A scripted "controller" (:class:`StepSequence`) ignores the measurement and puts a
random sequence of tip/tilt steps on the mirror; :func:`estimate_delay` regresses each
axis's measurement on the commands of the frames before it,

.. math::

    y_k = c + \\sum_{j=0}^{J} h_j u_{k-j} + e_k,

(``u_k`` is the command computed after frame ``k``, the convention of
:mod:`ttlqg.models`), and reads the delay as the centre of the response,
:math:`\\tau = \\sum_j j h_j / \\sum_j h_j`, in frames. A command that always lands
before the next exposure and a mirror that settles at once give ``h_1 = 1`` and
``tau = 1``; a mirror still moving during the exposure puts a share ``alpha`` of the
response one frame later, ``tau = 1 + alpha``: the fractional delay that
:meth:`ttlqg.StateSpace.with_delay` models.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import _validation as check
from ..controllers import ControllerStateSpace
from ..errors import ParameterError, ShapeError
from ..markov_delay import MarkovDelay
from ..models import split_delay
from ..persistence import Document, as_array
from .telemetry import ExperimentResult

__all__ = ["DelayEstimate", "StepSequence", "estimate_delay", "estimate_delay_modes", "transport_delays"]


class StepSequence:
    """Random tip/tilt steps, whatever is measured: the test signal of a delay measurement.

    Each axis switches sign with probability ``switch`` at each frame, at ``+-amplitude``
    (independently per axis, seeded), so the steps come at all spacings.

    Parameters
    ----------
    n_frames : int
        Length of the sequence (after it, the command stays at its last value).
    amplitude : float
        Step amplitude, command units (keep it inside the sensor's linear range).
    switch : float, optional
        Probability of a sign change per frame. Default 0.25.
    seed : int, optional
        Seed of the sequence.
    """

    def __init__(self, n_frames: int, amplitude: float, *, switch: float = 0.25, seed: int = 0):
        n = check.frame_count(n_frames, "n_frames", minimum=2)
        amplitude = check.positive(amplitude, "amplitude")
        switch = check.positive(switch, "switch")
        if switch >= 1.0:
            raise ParameterError(f"switch must be a probability in (0, 1), got {switch}")
        rng = np.random.default_rng(seed)
        flips = rng.random((n, 2)) < switch
        signs = np.where(np.cumsum(flips, axis=0) % 2 == 0, 1.0, -1.0)
        self.commands = check.freeze(amplitude * signs)
        self.name = "step sequence"
        self._k = 0
        self._out = np.zeros(2)
        self._view = self._out.view()
        self._view.setflags(write=False)

    @property
    def n_inputs(self) -> int:
        """Two commands, tip and tilt."""
        return 2

    @property
    def n_measurements(self) -> int:
        """Two measurements (ignored)."""
        return 2

    def reset(self) -> None:
        """Back to the first step."""
        self._k = 0

    def step(self, y: NDArray) -> NDArray:
        """The next command of the sequence (``y`` is ignored)."""
        self._out[:] = self.commands[min(self._k, self.commands.shape[0] - 1)]
        self._k += 1
        return self._view

    __call__ = step

    def predict(self) -> NDArray:
        """A frame without measurement: the sequence goes on."""
        return self.step(self._out)

    def state_space(self) -> ControllerStateSpace:
        """Not a linear function of the measurement: no realisation."""
        raise ParameterError("a step sequence is a test signal, not a linear controller")


@dataclass(frozen=True)
class DelayEstimate(Document):
    """A measured loop delay.

    Attributes
    ----------
    frames : float
        Centre of the command-to-measurement response, in frames, both axes together.
    per_axis : ndarray, shape (2,)
        The same for tip and for tilt.
    stderr : float
        Standard error of ``frames`` (regression noise, delta method).
    response : ndarray, shape (n_lags + 1, 2)
        Fitted ``h_j`` for ``j = 0 .. n_lags``, per axis (measurement per command unit).
    response_stderr : ndarray, shape (n_lags + 1, 2)
        Their standard errors.
    n_frames : int
        Frames used in the fit.
    """

    SCHEMA = "ttlqg.delay_estimate"
    WHAT = "delay estimate"

    frames: float
    per_axis: NDArray
    stderr: float
    response: NDArray
    response_stderr: NDArray
    n_frames: int

    @property
    def integer(self) -> int:
        """Whole frames of delay (``floor``)."""
        return split_delay(self.frames)[0]

    @property
    def fraction(self) -> float:
        """The fractional part, ``frames - integer``."""
        return self.frames - self.integer

    @property
    def gain(self) -> NDArray:
        """Sum of the response per axis: the loop's static gain (1 for a calibrated sensor)."""
        return self.response.sum(axis=0)

    @classmethod
    def from_dict(cls, data: dict) -> DelayEstimate:
        """Build from :meth:`to_dict` output (or a file's; ``gain`` is derived, not read)."""
        cls.check(data)
        return cls(float(data["frames"]), as_array(data["per_axis"], "per_axis", ndim=1), float(data["stderr"]),
                   as_array(data["response"], "response", ndim=2),
                   as_array(data["response_stderr"], "response_stderr", ndim=2), int(data["n_frames"]))  # fmt: skip

    def to_dict(self) -> dict:
        """Header and every field, JSON-ready, with the static gain."""
        return {
            **self.header(),
            "frames": self.frames,
            "per_axis": self.per_axis.tolist(),
            "stderr": self.stderr,
            "response": self.response.tolist(),
            "response_stderr": self.response_stderr.tolist(),
            "gain": self.gain.tolist(),
            "n_frames": self.n_frames,
        }


def estimate_delay(result: ExperimentResult, *, n_lags: int = 4) -> DelayEstimate:
    """Estimate the loop delay from a run whose commands excite the loop (module docstring).

    Parameters
    ----------
    result : ExperimentResult
        A run with :class:`StepSequence` (or any command with steps) and no disturbance.
    n_lags : int, optional
        Largest lag ``J`` of the response, frames. Default 4.

    Returns
    -------
    DelayEstimate

    Raises
    ------
    ShapeError
        If too few frames were measured for the fit.
    ParameterError
        If the commands did not move, or the response has no positive gain.
    """
    J = check.count(n_lags, "n_lags", minimum=1)
    y = result.residuals
    u = result.arrays["command"]
    kept = result.kept
    rows = np.flatnonzero(kept[J:]) + J
    if rows.size < 10 * (J + 2):
        raise ShapeError(f"a delay fit with n_lags={J} needs at least {10 * (J + 2)} measured frames, got {rows.size}")
    if np.all(np.ptp(u, axis=0) == 0):
        raise ParameterError("the commands never moved: nothing to measure the delay from")
    response = np.empty((J + 1, 2))
    response_stderr = np.empty((J + 1, 2))
    per_axis = np.empty(2)
    variances = np.empty(2)
    lags = np.arange(J + 1)
    for axis in range(2):
        design = np.column_stack([np.ones(rows.size)] + [u[rows - j, axis] for j in lags])
        coefficients, *_ = np.linalg.lstsq(design, y[rows, axis], rcond=None)
        residual = y[rows, axis] - design @ coefficients
        sigma2 = residual @ residual / max(rows.size - design.shape[1], 1)
        covariance = sigma2 * np.linalg.pinv(design.T @ design)[1:, 1:]
        h = coefficients[1:]
        total = h.sum()
        if total <= 0:
            raise ParameterError(f"axis {axis}: the measured response to the commands has no positive gain")
        response[:, axis] = h
        response_stderr[:, axis] = np.sqrt(np.diag(covariance))
        per_axis[axis] = lags @ h / total
        gradient = (lags - per_axis[axis]) / total  # d tau / d h_j
        variances[axis] = gradient @ covariance @ gradient
    weights = 1.0 / np.maximum(variances, 1e-30)
    frames = float(weights @ per_axis / weights.sum())
    return DelayEstimate(
        frames=frames,
        per_axis=per_axis,
        stderr=float(np.sqrt(1.0 / weights.sum())),
        response=response,
        response_stderr=response_stderr,
        n_frames=int(rows.size),
    )


def transport_delays(exposure_start_ns: ArrayLike, command_ns: ArrayLike, *, max_frames: int = 8) -> NDArray:
    """For each exposure, how many frames old the newest command that had landed when it started was.

    Exposure ``k`` sees :math:`u_j` for the newest ``j`` whose command was written before
    the exposure began (``0 < command_ns[j] <= exposure_start_ns[k]``): its transport
    delay is ``k - j`` frames (1 when every command lands before the next exposure; 2 for
    an exposure whose frame before had no command in time, late or dropped).

    Parameters
    ----------
    exposure_start_ns, command_ns : array_like of int, shape (n_frames,)
        The telemetry's columns (``command_ns`` 0 where a frame had no command).
    max_frames : int, optional
        Older than this, or before any command: no delay (``-1``, a stall or the start).

    Returns
    -------
    ndarray of int, shape (n_frames,)
    """
    starts = np.asarray(exposure_start_ns, dtype=np.int64)
    commands = np.asarray(command_ns, dtype=np.int64)
    if starts.ndim != 1 or commands.shape != starts.shape:
        raise ShapeError(f"exposure_start_ns and command_ns must be 1-D of one length, got {starts.shape} and "
                         f"{commands.shape}")  # fmt: skip
    limit = check.count(max_frames, "max_frames", minimum=1)
    written = np.flatnonzero(commands > 0)
    # Commands are written in frame order (one loop), so their times are sorted: the newest
    # landed before exposure k is the last one at or before its start.
    landed = np.maximum.accumulate(commands[written]) if written.size else commands[written]
    newest = np.searchsorted(landed, starts, side="right") - 1
    delays = np.full(starts.shape, -1, dtype=np.int64)
    valid = newest >= 0
    frames = np.arange(starts.size)
    delays[valid] = frames[valid] - written[newest[valid]]
    delays[(delays < 1) | (delays > limit) | (starts <= 0)] = -1
    return delays


def estimate_delay_modes(
    result: ExperimentResult,
    *,
    base_delay: float | None = None,
    min_share: float = 0.001,
    max_frames: int = 8,
) -> MarkovDelay:
    """The loop's delay modes and their Markov chain, from a run's timestamps (:func:`transport_delays`).

    Each distinct transport delay seen in at least ``min_share`` of the frames is a mode;
    rarer ones join the nearest mode (their count is in ``config["merged_frames"]``). The
    chain is the maximum-likelihood estimate from the frame-to-frame transitions, with
    their counts (``standard_errors``).

    Parameters
    ----------
    result : ExperimentResult
        Any run (its ``exposure_start_ns`` and ``command_ns``).
    base_delay : float, optional
        The delay of the most frequent mode, frames (for example the fractional delay
        :func:`estimate_delay` measured, which includes the mirror's lag); the others are
        offset from it by their whole frames. Default: the transport delays themselves.
    min_share : float, optional
        Smallest share of the frames a mode must hold. Default 0.001.
    max_frames : int, optional
        Transport delays above this are not a mode (stalls): those frames count as
        without a mode.

    Returns
    -------
    MarkovDelay
        With ``fs`` the run's rate and ``config`` saying how it was estimated.

    Raises
    ------
    ParameterError
        If fewer than two consecutive frames have a delay, or a mode is never left.
    """
    share = check.positive(min_share, "min_share")
    if share >= 0.5:
        raise ParameterError(f"min_share must be below 0.5, got {share}")
    arrays = result.arrays
    transport = transport_delays(arrays["exposure_start_ns"], arrays["command_ns"], max_frames=max_frames)
    seen = transport[transport > 0]
    if seen.size < 2:
        raise ParameterError("the run has fewer than two frames whose command timing is known")
    values, counts = np.unique(seen, return_counts=True)
    levels = values[counts >= share * seen.size]
    if levels.size == 0:
        levels = values[[int(np.argmax(counts))]]
    nearest = np.abs(transport[:, None] - levels[None, :]).argmin(axis=1)
    modes = np.where(transport > 0, nearest, -1)
    merged = int(np.count_nonzero((transport > 0) & ~np.isin(transport, levels)))
    dominant = int(levels[np.argmax(counts[np.isin(values, levels)])])
    offset = 0.0 if base_delay is None else check.positive(base_delay, "base_delay") - dominant
    delays = tuple(float(level) + offset for level in levels)
    config = {
        "from": "telemetry timestamps",
        "transport_delays": [int(v) for v in levels],
        "base_delay": base_delay,
        "frames_with_mode": int(np.count_nonzero(modes >= 0)),
        "frames_without_mode": int(np.count_nonzero(modes < 0)),
        "merged_frames": merged,
        "min_share": share,
    }
    if len(delays) == 1:
        stays = int(np.count_nonzero((modes[:-1] >= 0) & (modes[1:] >= 0)))
        return MarkovDelay(delays, np.ones((1, 1)), counts=[[stays]], fs=result.fs, config=config)
    return MarkovDelay.from_modes(modes, delays, fs=result.fs, config=config)
