r"""Time-domain refinement of a disturbance model by its prediction error.

What an LQG's residual depends on is how well its model predicts the next frames, not
how well its PSD follows a Welch estimate on a log scale. The innovations are those of
the axis's steady-state Kalman predictor (:mod:`ttlqg.identification.innovations`).

Under the model the innovations are white with variance :math:`s = C P C^T +
\sigma_v^2`, and the Gaussian log-likelihood of the series (conditional on the first
``burn_in`` samples, which the zero-state filter needs to settle) is

.. math::

    -2 \ln L = M \ln(2 \pi s) + \sum_k e_k^2 / s .

Scaling every variance of the model by one factor leaves :math:`e_k` unchanged and
scales :math:`s`, so that factor is profiled out: the maximum-likelihood model
minimises the mean square one-step prediction error :math:`\overline{e^2}` over the
remaining parameters (the prediction-error method), and the common scale then makes
:math:`s = \overline{e^2}`. That is a least-squares problem in the innovations, solved
by a bounded Levenberg-Marquardt on the normal equations over stationary
parametrisations (reflection coefficients in (-1, 1), log damping, log sigmas). As an option the
``d``-step prediction error :math:`\sum_{j<d} \psi_j e_{k-j}` (:math:`\psi_0 = 1`,
:math:`\psi_j = C A^{j-1} K_p`) is minimised instead, which is what an LQG with ``d``
frames of delay is judged by when the model cannot be exactly right.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import scipy.optimize
from numpy.typing import ArrayLike, NDArray

from .. import _validation as check
from ..disturbance import Atmosphere, AxisModel
from ..errors import ParameterError, ShapeError
from ..models import _ar_to_reflection, _reflection_to_ar, _vibration_ar2
from ..spectra import ar_psd, welch_window_length
from .innovations import innovation_filter

__all__ = ["RefinedAxis", "refine_axis", "refine_atmosphere", "MIN_DAMPING", "MAX_DAMPING"]

logger = logging.getLogger(__name__)


MIN_DAMPING = 1e-5
MAX_DAMPING = 0.5
_KAPPA_BOUND = 0.9999  # reflection coefficients stay strictly inside (-1, 1)
_SIGMA_BELOW, _SIGMA_ABOVE = 30.0, 5.0  # log sigma within [ln std(y) - 30, ln std(y) + 5], whatever the start



@dataclass(frozen=True)
class RefinedAxis:
    """The outcome of :func:`refine_axis`.

    Attributes
    ----------
    axis : AxisModel
        The refined axis (standard errors from the time-domain fit).
    log_likelihood : float
        Gaussian log-likelihood of the scored samples under the refined axis.
    prediction_error_variance : float
        Mean square ``delay``-step prediction error on the scored samples, units squared.
    start_error_variance : float
        The same for the starting axis.
    at_bounds : tuple of str
        Parameters the fit left on a bound (see the flags of :class:`~ttlqg.FitQuality`).
    n_evaluations : int
        Filter passes the fit used.
    n_scored : int
        Samples the criterion was computed on (after the filter's burn-in).
    parameter_names : tuple of str
        The fit's parameters, in the order of ``covariance``: the atmosphere's
        reflection coefficients and log sigma, each vibration's frequency (Hz), log
        damping and log sigma, then the noise's log sigma (sigmas in units).
    covariance : ndarray or None, shape (n_parameters, n_parameters)
        Their covariance from the Gauss-Newton curvature (None when some parameters
        were held or the fit kept its start).
    """

    axis: AxisModel
    log_likelihood: float
    prediction_error_variance: float
    start_error_variance: float
    at_bounds: tuple[str, ...]
    n_evaluations: int
    n_scored: int
    parameter_names: tuple[str, ...] = ()
    covariance: NDArray | None = None


@dataclass(frozen=True)
class _Layout:
    """Where each parameter of an axis sits in the fit's vector, with its bounds."""

    ar_order: int
    n_vibrations: int
    start: NDArray
    lower: NDArray
    upper: NDArray
    names: tuple[str, ...]


def _layout(axis: AxisModel, fs: float, frequency_reach: float, scale: float) -> _Layout:
    # Sigma bounds from the series' own scale, never from the start: a collapsed start
    # (sigma = 1e-15) must not fence its own refit in.
    low_sigma, high_sigma = np.log(scale) - _SIGMA_BELOW, np.log(scale) + _SIGMA_ABOVE

    values, lower, upper, names = [], [], [], []

    def add(name: str, value: float, low: float, high: float) -> None:
        names.append(name)
        lower.append(low)
        upper.append(high)
        values.append(float(np.clip(value, low + 1e-9 * (high - low), high - 1e-9 * (high - low))))

    order = 0
    if axis.atmosphere is not None:
        reflection = _ar_to_reflection(np.asarray(axis.atmosphere.coefficients, dtype=float))
        order = reflection.size
        for i, kappa in enumerate(reflection):
            add(f"atmosphere kappa{i + 1}", float(np.clip(kappa, -0.999, 0.999)), -_KAPPA_BOUND, _KAPPA_BOUND)
        log_sigma = np.log(max(axis.atmosphere.sigma, 1e-300))
        add("atmosphere sigma", log_sigma, low_sigma, high_sigma)
    for v in axis.vibrations:
        reach = max(frequency_reach, 2.0 * v.damping * v.frequency)
        low, high = max(v.frequency - reach, 1e-3 * fs), min(v.frequency + reach, 0.499 * fs)
        add(f"vibration {v.frequency:.4g} Hz frequency", v.frequency, low, high)
        add(
            f"vibration {v.frequency:.4g} Hz damping",
            np.log(np.clip(v.damping, 2 * MIN_DAMPING, 0.9 * MAX_DAMPING)),
            np.log(MIN_DAMPING),
            np.log(MAX_DAMPING),
        )
        log_sigma = np.log(max(v.sigma, 1e-300))
        add(f"vibration {v.frequency:.4g} Hz sigma", log_sigma, low_sigma, high_sigma)
    log_noise = np.log(max(axis.noise_sigma, 1e-300))
    add("noise sigma", log_noise, low_sigma, high_sigma)
    return _Layout(order, len(axis.vibrations), np.array(values), np.array(lower), np.array(upper), tuple(names))


def _unpack(theta: NDArray, layout: _Layout, fs: float) -> tuple[list[tuple[NDArray, float]], float]:
    """Components ``(coefficients, sigma)`` and the noise sigma of a parameter vector."""
    components = []
    position = 0
    if layout.ar_order:
        kappas = theta[: layout.ar_order]
        components.append((_reflection_to_ar(kappas), float(np.exp(theta[layout.ar_order]))))
        position = layout.ar_order + 1
    for _ in range(layout.n_vibrations):
        frequency, log_damping, log_sigma = theta[position : position + 3]
        # Unchecked: the layout's bounds keep the line below 0.499 fs and its damping in (0, 0.5].
        a1, a2 = _vibration_ar2(float(frequency), float(np.exp(log_damping)), fs)
        components.append((np.array([a1, a2]), float(np.exp(log_sigma))))
        position += 3
    return components, float(np.exp(theta[position]))


def _axis_from(
    theta: NDArray, layout: _Layout, axis: AxisModel, scale: float, stderr: NDArray | None, resolution: float
) -> AxisModel:
    """An :class:`AxisModel` from a parameter vector, all sigmas multiplied by ``scale``.

    A vibration's damping counts as determined when its half-power width spans at least
    the series' resolution ``resolution`` (Hz) and the fit pins its log within 1.
    """

    def error(index: int) -> float | None:
        if stderr is None or not np.isfinite(stderr[index]):
            return None
        return float(stderr[index])

    atmosphere = None
    position = 0
    if layout.ar_order:
        kappas = theta[: layout.ar_order]
        coefficients = _reflection_to_ar(kappas)
        sigma = float(np.exp(theta[layout.ar_order])) * scale
        coefficient_stderr = None
        if stderr is not None and np.all(np.isfinite(stderr[: layout.ar_order])):
            step = 1e-7
            jacobian = np.empty((layout.ar_order, layout.ar_order))
            for j in range(layout.ar_order):
                shifted = kappas.copy()
                shifted[j] += step
                jacobian[:, j] = (_reflection_to_ar(shifted) - coefficients) / step
            # Diagonal propagation: the correlations between reflection coefficients are not kept.
            coefficient_stderr = tuple(float(s) for s in np.sqrt((jacobian**2) @ stderr[: layout.ar_order] ** 2))
        log_error = error(layout.ar_order)
        atmosphere = Atmosphere(
            tuple(float(c) for c in coefficients),
            sigma,
            coefficient_stderr,
            None if log_error is None else sigma * log_error,
        )
        position = layout.ar_order + 1
    vibrations = []
    for original in axis.vibrations:
        frequency, log_damping, log_sigma = theta[position : position + 3]
        damping, sigma = float(np.exp(log_damping)), float(np.exp(log_sigma)) * scale
        damping_error, sigma_error = error(position + 1), error(position + 2)
        vibrations.append(
            replace(
                original,
                frequency=float(frequency),
                damping=damping,
                sigma=sigma,
                frequency_stderr=error(position),
                damping_stderr=None if damping_error is None else damping * damping_error,
                sigma_stderr=None if sigma_error is None else sigma * sigma_error,
                damping_determined=bool(
                    2 * damping * float(frequency) >= resolution and damping_error is not None and damping_error < 1.0
                ),
            )
        )
        position += 3
    noise = float(np.exp(theta[position])) * scale
    noise_error = error(position)
    return replace(
        axis,
        atmosphere=atmosphere,
        vibrations=tuple(vibrations),
        noise_sigma=noise,
        noise_sigma_stderr=None if noise_error is None else noise * noise_error,
    )


def refine_axis(
    axis: AxisModel,
    series: ArrayLike,
    fs: float,
    *,
    delay: int = 1,
    frequency_reach: float | None = None,
    max_iterations: int = 30,
    multi_start: bool = True,
    free: str = "all",
) -> RefinedAxis:
    """Refine one axis by its prediction error on a series (module docstring).

    Parameters
    ----------
    axis : AxisModel
        Starting model (the PSD fit).
    series : array_like, shape (n_samples,)
        The axis's open-loop series, in units (its mean is removed).
    fs : float
        Sampling frequency in Hz.
    delay : int, optional
        1 (default): maximum likelihood (one-step prediction error); ``d > 1``: the
        ``d``-step prediction error.
    frequency_reach : float, optional
        How far (Hz) a vibration's frequency may move from its start; default two
        frequency bins of a 10 s record (``0.2 Hz``) or the peak's half-power width,
        whichever is larger.
    max_iterations : int, optional
        Most Gauss-Newton steps. Default 30.
    multi_start : bool, optional
        Also start the atmosphere from a grid of poles (:func:`_best_start`). Default
        True; False refines from ``axis`` alone (for a model already refined on a
        part of the same series).
    free : {"all", "atmosphere"}, optional
        Which parameters move: all (default), or the atmosphere and the noise with the
        vibrations held.

    Returns
    -------
    RefinedAxis
    """
    y = check.as_finite(series, "series").reshape(-1)
    fs = check.positive(fs, "fs")
    d = check.frame_count(delay, "delay", minimum=1)
    y = y - y.mean()
    reach = 0.2 if frequency_reach is None else check.positive(frequency_reach, "frequency_reach")
    layout = _layout(axis, fs, reach, float(np.std(y)) or 1.0)
    # The criterion's filters skip the Newton polish of the filter Riccati solution
    # (ttlqg.innovations_model.filter_riccati): on a nearly noiseless axis the doubling alone
    # is off by ~1e-4 relative, which moves the criterion by as little and halves its cost.
    start_filter = innovation_filter(*_unpack(layout.start, layout, fs), max_delay=d, polish=False)
    burn_in = start_filter.burn_in(y.size)
    scored = y.size - burn_in
    if scored < 10 * layout.start.size:
        raise ShapeError(f"series must have at least {10 * layout.start.size + burn_in} samples, got {y.size}")
    norm = 1.0 / np.sqrt(scored)
    evaluations = 0

    def residuals(theta: NDArray) -> NDArray:
        nonlocal evaluations
        evaluations += 1
        with np.errstate(all="ignore"):
            trial = innovation_filter(*_unpack(theta, layout, fs), max_delay=d, polish=False)
            errors = trial.errors(y, d)[burn_in:] * norm
        # A trial step into a numerically hopeless model is a bad step, not a crash.
        return errors if np.all(np.isfinite(errors)) else np.full(scored, 1e3 * (np.std(y) + 1.0) * norm)

    if free == "atmosphere":
        moving = _atmosphere_and_noise(layout)
    elif free == "all":
        moving = np.arange(layout.start.size)
    else:
        raise ParameterError(f"free must be 'all' or 'atmosphere', got {free!r}")
    start_cost = float(np.sum(residuals(layout.start) ** 2))
    start = _best_start(residuals, layout, y, fs, scored, start_cost, max_iterations) if multi_start else layout.start
    theta, cost, sub_jacobian = _fit_subset(residuals, start, moving, layout, scored, max_iterations)
    jacobian = sub_jacobian if moving.size == layout.start.size else None
    if not np.isfinite(cost) or cost > start_cost:
        theta, cost, jacobian = layout.start, start_cost, None  # never hand back a worse model than the start
    fitted_filter = innovation_filter(*_unpack(theta, layout, fs), max_delay=d, polish=False)
    one_step = fitted_filter.errors(y, 1)[burn_in:]
    mean_square = float(np.mean(one_step**2))
    # The common scale the criterion cannot see: it makes the predicted innovation variance the measured one.
    scale = float(np.sqrt(mean_square / fitted_filter.variance))
    covariance = None if jacobian is None else _covariance(jacobian, mean_square * scored, scored, layout)
    stderr = None if covariance is None else _standard_errors(covariance)
    at_bounds = tuple(
        name
        for name, value, low, high in zip(layout.names, theta, layout.lower, layout.upper, strict=True)
        if min(value - low, high - value) <= 1e-6 * (high - low)
    )
    # The PSD's resolution, as the PSD fit judges determinacy (the flag means the same either way).
    refined = _axis_from(theta, layout, axis, scale, stderr, fs / welch_window_length(y.size))
    log_likelihood = -0.5 * scored * (np.log(2 * np.pi * mean_square) + 1.0)
    return RefinedAxis(
        refined, float(log_likelihood), cost, start_cost, at_bounds, evaluations, scored, layout.names, covariance
    )


def refine_atmosphere(axis: AxisModel, series: ArrayLike, fs: float, *, max_iterations: int = 20) -> RefinedAxis:
    """:func:`refine_axis` over the atmosphere and the noise alone, the vibrations held.

    Cheap (a handful of parameters): what ``ar_order="auto"`` compares orders with.

    Parameters
    ----------
    axis : AxisModel
        Starting model.
    series : array_like, shape (n_samples,)
        The axis's series, in units.
    fs : float
        Sampling frequency in Hz.
    max_iterations : int, optional
        Most Gauss-Newton steps. Default 20.

    Returns
    -------
    RefinedAxis
    """
    return refine_axis(axis, series, fs, max_iterations=max_iterations, multi_start=True, free="atmosphere")


ATMOSPHERE_POLE_GRID = (0.5, 0.8, 0.9, 0.95, 0.98, 0.99, 0.995, 0.999)
"""Real pole radii combined (two at a time) into the atmosphere's extra starting points."""


def _atmosphere_and_noise(layout: _Layout) -> NDArray:
    """Indices of the atmosphere's parameters and the noise sigma in the fit's vector."""
    return np.r_[np.arange(layout.ar_order + 1 if layout.ar_order else 0), layout.start.size - 1]


def _fit_subset(
    residuals: Callable[[NDArray], NDArray],
    base: NDArray,
    moving: NDArray,
    layout: _Layout,
    scored: int,
    max_iterations: int,
) -> tuple[NDArray, float, NDArray | None]:
    """:func:`_levenberg_marquardt` over the parameters ``moving``, the others held at ``base``.

    Returns the whole parameter vector, its cost and the Jacobian over ``moving``.
    """

    def moved(phi: NDArray) -> NDArray:
        theta = base.copy()
        theta[moving] = phi
        return theta

    phi, cost, jacobian = _levenberg_marquardt(
        lambda phi: residuals(moved(phi)),
        base[moving],
        layout.lower[moving],
        layout.upper[moving],
        scored,
        max_iterations,
    )
    return moved(phi), cost, jacobian


def _best_start(
    residuals: Callable[[NDArray], NDArray],
    layout: _Layout,
    y: NDArray,
    fs: float,
    scored: int,
    start_cost: float,
    max_iterations: int,
) -> NDArray:
    """The starting point of the full fit: the PSD fit's, or a better atmosphere found from others.

    The split of the smooth part of the spectrum between the atmosphere and the noise
    has local optima (a whiter AR with no noise against a redder one with noise); a
    PSD fit can land in the wrong one, or collapse its sigma to nothing. So the
    atmosphere is also started from every pair of real poles of
    :data:`ATMOSPHERE_POLE_GRID` (extra coefficients zero), its sigma matched to the
    series' own low-frequency PSD above the noise; the two best starts (the PSD
    fit's and the best other) are refined over the atmosphere and the noise alone,
    the vibrations held, and the best one starts the full fit.
    """
    order = layout.ar_order
    if order == 0:
        return layout.start
    noise_index = layout.start.size - 1
    noise_level = 2.0 * np.exp(2 * layout.start[noise_index]) / fs
    nperseg = int(min(y.size, max(256, 2 ** int(np.log2(y.size / 8)))))
    freqs, psd = scipy.signal.welch(y, fs=fs, nperseg=nperseg)
    low = psd[1:4]  # the lowest bins, where an atmosphere holds its power
    candidates = [layout.start]
    radii = ATMOSPHERE_POLE_GRID if order >= 2 else ()
    pairs = [(r1, r2) for i, r1 in enumerate(ATMOSPHERE_POLE_GRID) for r2 in radii[: i + 1]] or [
        (r, None) for r in ATMOSPHERE_POLE_GRID
    ]
    for r1, r2 in pairs:
        poly = np.poly([r1] if r2 is None else [r1, r2])
        coefficients = np.zeros(order)
        coefficients[: poly.size - 1] = -poly[1:]
        unit = ar_psd(coefficients, 1.0, freqs[1:4], fs)
        excess = float(np.median((low - noise_level) / unit))
        if excess <= 0:
            continue
        theta = layout.start.copy()
        theta[:order] = np.clip(_ar_to_reflection(coefficients), -0.999, 0.999)
        theta[order] = np.clip(0.5 * np.log(excess), layout.lower[order], layout.upper[order])
        candidates.append(theta)
    costs = [start_cost] + [float(np.sum(residuals(theta) ** 2)) for theta in candidates[1:]]
    ranked = [0, *[i for i in np.argsort(costs) if i != 0][:1]]
    moving = _atmosphere_and_noise(layout)
    best, best_cost = layout.start, np.inf
    for index in ranked:
        theta, cost, _ = _fit_subset(residuals, candidates[index], moving, layout, scored, min(max_iterations, 8))
        if cost < best_cost:
            best, best_cost = theta, cost
    return best


def _levenberg_marquardt(
    residuals: Callable[[NDArray], NDArray],
    start: NDArray,
    lower: NDArray,
    upper: NDArray,
    scored: int,
    max_iterations: int,
) -> tuple[NDArray, float, NDArray | None]:
    """Bounded Levenberg-Marquardt on the normal equations.

    The residual vector is long (one innovation per sample) and the parameters few, so
    the steps are solved on ``J^T J`` (n x n) rather than by an SVD of ``J`` as
    :func:`scipy.optimize.least_squares` does; bounds are kept by projecting each
    trial point. It stops when an accepted step gains less than 0.05 in the
    log-likelihood (``M/2`` times the relative decrease of the mean square error), or
    less than a 2e-5 relative decrease of that error, far below what a controller notices.
    Returns the parameters, their cost and the Jacobian at them (for standard errors).
    """
    theta = start.copy()
    span = upper - lower
    r = residuals(theta)
    cost = float(r @ r)
    damping = 1e-3
    jacobian = None
    for _ in range(max_iterations):
        jacobian = _forward_jacobian(residuals, theta, r, upper)
        gradient = jacobian.T @ r
        information = jacobian.T @ jacobian
        diagonal = np.maximum(np.diag(information), 1e-12 * max(np.diag(information).max(), 1e-300))
        improved = False
        for _ in range(12):
            step = np.linalg.solve(information + damping * np.diag(diagonal), -gradient)
            trial = np.clip(theta + step, lower + 1e-9 * span, upper - 1e-9 * span)
            r_trial = residuals(trial)
            trial_cost = float(r_trial @ r_trial)
            if trial_cost < cost:
                improved = True
                break
            damping *= 4.0
        if not improved:
            break
        gain = 0.5 * scored * (cost - trial_cost) / cost
        theta, r, cost = trial, r_trial, trial_cost
        damping = max(damping / 3.0, 1e-7)
        if gain < max(0.05, 1e-5 * scored):
            break
    return theta, cost, jacobian


def _forward_jacobian(residuals: Callable[[NDArray], NDArray], theta: NDArray, r: NDArray, upper: NDArray) -> NDArray:
    """Forward differences, each step inside the bounds (backward where a bound is near)."""
    jacobian = np.empty((r.size, theta.size), order="F")  # written a column at a time
    for j in range(theta.size):
        step = 1e-6 * max(abs(theta[j]), 1.0)
        if theta[j] + step > upper[j]:
            step = -step
        shifted = theta.copy()
        shifted[j] += step
        jacobian[:, j] = (residuals(shifted) - r) / step
    return jacobian


def _covariance(jacobian: NDArray, sum_of_squares: float, scored: int, layout: _Layout) -> NDArray:
    """Covariance of the parameters from the Gauss-Newton curvature of the concentrated likelihood.

    ``jacobian`` is that of ``e / sqrt(M)``; the common scale of the sigmas, which the
    criterion does not see, adds its own variance ``1 / (2 M)`` to every log sigma
    (and the same covariance between any two of them).
    """
    J = np.asarray(jacobian) * np.sqrt(scored)
    information = J.T @ J
    covariance = (sum_of_squares / scored) * np.linalg.pinv(information, rcond=1e-10)
    covariance = 0.5 * (covariance + covariance.T)  # pinv is symmetric only to rounding
    sigmas = np.array([name.endswith("sigma") for name in layout.names])
    covariance[np.ix_(sigmas, sigmas)] += 1.0 / (2.0 * scored)
    return covariance


def _standard_errors(covariance: NDArray) -> NDArray:
    """One-sigma errors: the square roots of the covariance's diagonal (NaN where not positive)."""
    variance = np.diag(covariance)
    with np.errstate(invalid="ignore"):
        return np.where(variance > 0, np.sqrt(np.abs(variance)), np.nan)
