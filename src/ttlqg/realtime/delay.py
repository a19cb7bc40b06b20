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
from numpy.typing import NDArray

from .. import _validation as check
from ..controllers import ControllerStateSpace
from ..errors import ParameterError, ShapeError
from ..models import split_delay
from ..persistence import Document, as_array
from .telemetry import ExperimentResult

__all__ = ["DelayEstimate", "StepSequence", "estimate_delay"]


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
