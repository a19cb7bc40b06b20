r"""The innovation filter of a disturbance model: its one-step (and d-step) prediction errors.

What an LQG's residual depends on is how well its model predicts the next frames, not
how well its PSD follows a Welch estimate on a log scale. Each axis of a
:class:`~ttlqg.DisturbanceModel` is a sum of AR processes (the atmosphere and the
vibrations, see :func:`ttlqg.ar_component`) plus white measurement noise, so its
steady-state Kalman predictor is a fixed linear filter, the **innovation filter**

.. math::

    e_k = y_k - C \hat x_{k|k-1}, \qquad
    H(z) = \frac{\prod_i a_i(z)}{\det(I - z^{-1}(A - K_p C))},

whose zeros are the poles of the components (:math:`a_i` their AR polynomials) and
whose poles are those of the predictor :math:`A - K_p C`, with
:math:`K_p = A P C^T / (C P C^T + \sigma_v^2)` from the filter Riccati equation. It is
run as a cascade of second-order sections (:func:`scipy.signal.sosfilt`), so one pass
over 100 000 samples costs milliseconds; the same innovations come out of the
state-space recursion to rounding (``tests/test_refine.py``).

:mod:`ttlqg.identification.refine` fits a model by these innovations.
"""

from __future__ import annotations

import cmath
import logging
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.signal
from numpy.typing import ArrayLike, NDArray

from .. import _validation as check
from ..disturbance import AxisModel, DisturbanceModel
from ..errors import ParameterError, ShapeError
from ..innovations_model import innovations_form

__all__ = ["InnovationFilter", "innovation_filter", "axis_innovation_filter", "prediction_errors"]

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class InnovationFilter:
    """The steady-state Kalman predictor of one axis as a linear filter.

    Attributes
    ----------
    sos : ndarray, shape (n_sections, 6)
        Second-order sections of :math:`H(z)` (``y`` in, one-step innovations out).
    variance : float
        Innovation variance :math:`s = C P C^T + \\sigma_v^2` the model predicts, units squared.
    impulse : ndarray, shape (max_delay,)
        :math:`\\psi_0 = 1, \\psi_1, \\dots`: the d-step error is :math:`\\sum_{j<d} \\psi_j e_{k-j}`.
    radius : float
        Largest pole modulus of the predictor (how slowly it forgets its start).
    whitening : ndarray, shape (p + 1,)
        ``[1, -b_1, ..., -b_p]``, the residual's whitening filter applied after the
        sections (:class:`ttlqg.Residual`); ``[1]`` for an axis without one.
    """

    sos: NDArray
    variance: float
    impulse: NDArray
    radius: float
    whitening: NDArray = field(default_factory=lambda: np.ones(1))

    def errors(self, series: NDArray, delay: int = 1) -> NDArray:
        """``delay``-step prediction errors of a centred 1-D series, from a zero state.

        Parameters
        ----------
        series : ndarray, shape (n_samples,)
            Zero-mean series, in units.
        delay : int, optional
            Prediction horizon in frames, ``1 <= delay <= impulse.size``.

        Returns
        -------
        ndarray, shape (n_samples,)
            In units; the first samples carry the filter's start-up transient.
        """
        innovations = scipy.signal.sosfilt(self.sos, series)
        if self.whitening.size > 1:
            innovations = scipy.signal.lfilter(self.whitening, [1.0], innovations)
        if delay == 1:
            return innovations
        if delay > self.impulse.size:
            raise ParameterError(f"delay must be <= {self.impulse.size} for this filter, got {delay}")
        return scipy.signal.lfilter(self.impulse[:delay], [1.0], innovations)

    def burn_in(self, n_samples: int) -> int:
        """Samples to leave out of a criterion while the zero-state filter settles (at most a tenth)."""
        settle = 3.0 / max(1.0 - self.radius, 1e-12) + self.whitening.size - 1
        return int(min(n_samples // 10, np.ceil(settle)))


def _ar_sections(coefficients: NDArray) -> list[NDArray]:
    """Second-order sections (numerator rows ``[1, b1, b2]``) of ``1 - sum a_j z^-j``."""
    if coefficients.size == 2:
        return [np.array([1.0, -coefficients[0], -coefficients[1]])]
    if coefficients.size == 1:
        return [np.array([1.0, -coefficients[0], 0.0])]
    return _root_sections(np.roots(np.concatenate([[1.0], -coefficients])))


def _root_sections(roots: NDArray) -> list[NDArray]:
    """Monic sections of ``prod (1 - r z^-1)``: conjugate pairs together, real roots two at a time."""
    upper = roots[roots.imag > 0]
    real = np.sort(roots[roots.imag == 0].real)
    sections = [np.array([1.0, -2.0 * r.real, abs(r) ** 2]) for r in upper]
    for i in range(0, real.size - 1, 2):
        sections.append(np.array([1.0, -(real[i] + real[i + 1]), real[i] * real[i + 1]]))
    if real.size % 2:
        sections.append(np.array([1.0, -real[-1], 0.0]))
    return sections


def _section_root(section: NDArray) -> complex:
    """One root of a monic section (the upper one of a pair), for pairing zeros with poles."""
    b1, b2 = float(section[1]), float(section[2])
    if b2 == 0.0:
        return complex(-b1)
    return (-b1 + cmath.sqrt(b1 * b1 - 4.0 * b2)) / 2.0


def innovation_filter(
    components: Sequence[tuple[NDArray, float]], noise_sigma: float, *, max_delay: int = 1, polish: bool = True
) -> InnovationFilter:
    """Innovation filter of a sum of AR components plus white noise (module docstring).

    Parameters
    ----------
    components : sequence of (ndarray, float)
        ``(coefficients, sigma)`` of each AR component (``x_k = sum a_j x_{k-j} + sigma e_k``).
    noise_sigma : float
        Measurement noise standard deviation, units.
    max_delay : int, optional
        Longest prediction horizon the filter will be asked for. Default 1.
    polish : bool, optional
        Polish the filter Riccati solution to :data:`ttlqg.innovations_model.FILTER_RTOL`
        (default); False: the doubling alone, for a criterion evaluated thousands of times.

    Returns
    -------
    InnovationFilter
    """
    form = innovations_form(components, noise_sigma, polish=polish)
    poles = np.linalg.eigvals(form.A - np.outer(form.K, form.C))
    components = components or [(np.zeros(1), 0.0)]
    numerators = [section for a, _ in components for section in _ar_sections(np.asarray(a, dtype=float))]
    denominators = _root_sections(poles)
    # Each zero section with its nearest pole section: the cascade's intermediate signals stay small.
    cost = np.abs(np.subtract.outer([_section_root(s) for s in numerators], [_section_root(s) for s in denominators]))
    rows, columns = scipy.optimize.linear_sum_assignment(cost)
    sos = np.array([np.concatenate([numerators[i], denominators[j]]) for i, j in zip(rows, columns, strict=True)])
    radius = float(np.max(np.abs(poles), initial=0.0))
    return InnovationFilter(sos, form.variance, form.impulse(max_delay), radius)


def axis_innovation_filter(axis: AxisModel, fs: float, *, max_delay: int = 1) -> InnovationFilter:
    """:func:`innovation_filter` of one axis of a model, its residual's whitening after it where it has one.

    Parameters
    ----------
    axis : AxisModel
        The axis.
    fs : float
        Sampling frequency in Hz.
    max_delay : int, optional
        Longest prediction horizon needed. Default 1.

    Returns
    -------
    InnovationFilter
    """
    physical = innovation_filter(axis.ar_components(fs), axis.noise_sigma, max_delay=max_delay)
    if axis.residual is None:
        return physical
    residual = axis.residual
    return replace(
        physical,
        variance=residual.sigma**2,
        impulse=axis.innovations(fs).impulse(max_delay),
        whitening=np.concatenate([[1.0], -np.asarray(residual.coefficients, dtype=float)]),
    )


def prediction_errors(model: DisturbanceModel, data: ArrayLike, delay: int = 1) -> NDArray:
    """The model's ``delay``-step Kalman prediction errors on a series, per measured axis.

    The filter starts from a zero state on the centred series; leave out the first
    samples (:meth:`InnovationFilter.burn_in`) when scoring.

    Parameters
    ----------
    model : DisturbanceModel
        The model.
    data : array_like, shape (n_samples, n_axes)
        Open-loop series, in the model's units (the series mean is removed).
    delay : int, optional
        Prediction horizon in frames. Default 1.

    Returns
    -------
    ndarray, shape (n_samples, n_axes)
        Prediction errors in units, on the measured axes (with a mixing, the model's
        predictions of its own axes turned into the measured ones).
    """
    series = check.as_series(data, "data", min_length=1)
    d = check.frame_count(delay, "delay", minimum=1)
    if series.shape[1] != model.n_axes:
        raise ShapeError(f"data must have {model.n_axes} column(s) to match the model, got {series.shape[1]}")
    own = model.to_model_axes(series)
    centred = own - own.mean(axis=0)
    errors = np.column_stack(
        [
            axis_innovation_filter(axis, model.fs, max_delay=d).errors(centred[:, i], d)
            for i, axis in enumerate(model.axes)
        ]
    )
    # The model's axes are independent: its prediction of the measured axes is M times theirs.
    return errors if model.mixing is None else errors @ model.mixing_matrix.T
