"""The identification pipeline: :func:`identify` and the steps that choose and check its model."""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import _validation as check
from .._threads import in_own_threads, map_in_own_threads
from ..disturbance import Atmosphere, AxisModel, DisturbanceModel, Residual, default_axis_names
from ..errors import ParameterError, ShapeError
from ..models import _reflection_to_ar
from ..prediction import RIDGE_ORDERS, decoupling_rotation, fit_ar_predictors, fit_ridge_predictor, rotation_matrix
from ..spectra import welch_window_length
from ..telemetry.checks import check_resolvable, check_sampling_frequency
from .components import _levinson_reflection
from .innovations import axis_innovation_filter
from .psd_fit import _identify_axis
from .quality import ADEQUACY_LIMIT, _flags, _line_powers, _quality
from .refine import RefinedAxis, refine_atmosphere, refine_axis
from .result import AxisFit, IdentificationResult
from .spectrum import MIN_SAMPLES, WelchSpectrum, _axis_psd, welch_spectrum

__all__ = ["identify", "MAX_AUTO_AR_ORDER", "DECOUPLING_GAIN", "MAX_RESIDUAL_ORDER"]

logger = logging.getLogger(__name__)


MAX_AUTO_AR_ORDER = 6
"""Largest atmosphere order ``ar_order="auto"`` tries."""
MAX_RESIDUAL_ORDER = 256
"""Most lags a residual (:class:`~ttlqg.Residual`) may have: each is a state of the LQG (two axes
of 256 cost a 2 x 256-state step, tens of microseconds); the crowded generator of the tests
chooses 24-192."""

DECOUPLING_GAIN = 0.01
"""Least relative decrease of the one-step error for which the axes are rotated.

Below 1% a controller's variance changes by less than the verdict resolves, and the
model keeps the sensor's own axes (easier to read against the data)."""


@in_own_threads
def identify(
    data: ArrayLike,
    fs: float,
    n_vibrations: int | str = 10,
    ar_order: int | str = 2,
    *,
    band: tuple[float, float] | None = None,
    noise_edge: float | None = None,
    max_vibrations: int = 10,
    units: str = "units",
    axis_names: tuple[str, ...] | None = None,
    refine: bool = True,
    refine_delay: int = 1,
    adequacy_delays: tuple[int, ...] = (1, 2),
    holdout: float = 0.2,
    max_ar_order: int = MAX_AUTO_AR_ORDER,
    decouple: bool = True,
    escalate: bool = True,
) -> IdentificationResult:
    """Identify a disturbance model from open-loop telemetry.

    The PSD fit of :mod:`ttlqg.identification` gives a first model; the time-domain
    refinement (:mod:`ttlqg.identification.refine`) then maximises the series' Gaussian likelihood
    under it. The adequacy verdict (``model.axes[i].fit.adequacy``) is computed
    with a model identified without the last ``holdout`` of the series, scored on that
    tail against a data-driven AR predictor trained on the rest; the returned model
    is then refined once more on the whole series.

    Parameters
    ----------
    data : array_like, shape (n_samples,) or (n_samples, n_axes)
        Open-loop (or pseudo-open-loop) measurements, in units; at least
        :data:`MIN_SAMPLES` samples, all finite.
    fs : float
        Sampling frequency in Hz.
    n_vibrations : int or "auto", optional
        Vibrations per axis (the paper's fixed count, default 10; fewer if fewer
        peaks stand out), or ``"auto"`` to choose by BIC up to ``max_vibrations``.
    ar_order : int or "auto", optional
        Order of the atmospheric AR model (0 for none), or ``"auto"``: the order up
        to ``max_ar_order`` with the lowest BIC of the time-domain likelihood.
        Default 2.
    band : (float, float), optional
        Frequency range (Hz) searched for peaks and used for the power law; default
        ``(fs/120, 0.49 fs)``: the paper stops at ``fs/3``, but lines inside the noise
        band are real too (left out, the noise level absorbs them and the model
        predicts several times worse than the data allow).
    noise_edge : float, optional
        Left edge (Hz) of the band the measurement noise is measured in; default ``fs/3``.
    max_vibrations : int, optional
        Cap for ``n_vibrations="auto"``. Default 10.
    units : str, optional
        Measurement units, recorded in the model.
    axis_names : tuple of str, optional
        Axis names; default ``("tip", "tilt")`` for two axes.
    refine : bool, optional
        Refine the PSD fit in the time domain (default True).
    refine_delay : int, optional
        1 (default): maximum likelihood; ``d > 1``: minimise the ``d``-step
        prediction error instead (for a loop with that delay).
    adequacy_delays : tuple of int, optional
        Delays (frames) the adequacy verdict is computed for; empty to skip it.
    holdout : float, optional
        Share of the series, at its end, held back for the verdict. Default 0.2.
    max_ar_order : int, optional
        Largest order ``ar_order="auto"`` considers. Default :data:`MAX_AUTO_AR_ORDER`.
    decouple : bool, optional
        For two axes: model them in the rotated pair the disturbance is independent in,
        when that gains more than :data:`DECOUPLING_GAIN` (:mod:`ttlqg.identification`; the
        rotation is chosen on the training part). Default True.
    escalate : bool, optional
        With a fixed ``ar_order`` and refinement: an axis whose verdict exceeds
        :data:`ADEQUACY_LIMIT` is identified again with ``ar_order="auto"``, and the
        model that predicts the held-back tail better is kept (:func:`_escalate`).
        Then (with or without refinement) an axis still above the limit is given a
        residual (:class:`~ttlqg.Residual`, an AR model of its innovations chosen by
        validation up to :data:`MAX_RESIDUAL_ORDER` lags), kept only where it predicts the
        held-back tail better (:func:`_add_residuals`): the model class that reaches the
        floor on crowded spectra. Default True; it costs time only where the verdict finds
        the model wanting.

    Returns
    -------
    IdentificationResult
        ``.model``: the :class:`~ttlqg.DisturbanceModel` (fitted values, standard
        errors, flags, adequacy and goodness of fit); ``.spectrum``: the Welch estimate
        it was fitted to; ``.fits``: each axis's time-domain fit with its covariance;
        ``.report()``, ``.plot()``, ``.save(path)``.

    See Also
    --------
    IdentifyOptions : these options as one value, for the workflows that identify.
    ttlqg.replay_experiment : identify on one part of a series, replay controllers on the rest.
    ttlqg.LQG.from_model : the LQG designed from the model.

    Examples
    --------
    >>> import numpy as np, ttlqg as tt
    >>> rng = np.random.default_rng(0)
    >>> t = np.arange(6000) / 100.0
    >>> data = np.column_stack([np.sin(2 * np.pi * 9 * t), np.cos(2 * np.pi * 14 * t)])
    >>> data = data + 0.1 * rng.standard_normal(data.shape)
    >>> result = tt.identify(data, 100.0, n_vibrations=1, refine=False)
    >>> [round(axis.vibrations[0].frequency, 1) for axis in result.model.axes]
    [9.0, 14.0]
    >>> lqg = tt.LQG.from_model(result.model, delay=1)
    """
    fs = check_sampling_frequency(fs)
    series = check.as_series(data, "data", min_length=MIN_SAMPLES)
    n_axes = series.shape[1]
    names = axis_names or default_axis_names(n_axes)
    if len(names) != n_axes:
        raise ShapeError(f"axis_names must have {n_axes} entries, got {len(names)}")
    check_resolvable(series, names)
    automatic_order = isinstance(ar_order, str)
    if automatic_order:
        if ar_order != "auto":
            raise ParameterError(f"ar_order must be a non-negative integer or 'auto', got {ar_order!r}")
        max_ar_order = check.count(max_ar_order, "max_ar_order", minimum=1)
        order = 2
    else:
        order = check.count(ar_order, "ar_order")
    # Each coefficient is fitted to the PSD's bins: more coefficients than bins is no model (and minutes of work).
    bins = welch_window_length(series.shape[0]) // 2
    for name, value in (("ar_order", order), ("max_ar_order", max_ar_order if automatic_order else 0)):
        if value >= bins:
            raise ParameterError(
                f"{name}={value} needs more than the {bins} PSD bins a series of {series.shape[0]} samples gives; "
                f"give at most {bins - 1} (the atmosphere is AR(2) in the paper)"
            )
    max_vibrations = check.count(max_vibrations, "max_vibrations")
    if isinstance(n_vibrations, str):
        if n_vibrations != "auto":
            raise ParameterError(f"n_vibrations must be a non-negative integer or 'auto', got {n_vibrations!r}")
        automatic, count = True, max_vibrations
    else:
        automatic, count = False, check.count(n_vibrations, "n_vibrations")
    low, high = (fs / 120, 0.49 * fs) if band is None else (float(band[0]), float(band[1]))
    if not 0 < low < high <= fs / 2:
        raise ParameterError(f"band must satisfy 0 < low < high <= fs/2 = {fs / 2:g} Hz, got {(low, high)}")
    edge = fs / 3 if noise_edge is None else check.positive(noise_edge, "noise_edge")
    if edge >= fs / 2:
        raise ParameterError(f"noise_edge must be below fs/2 = {fs / 2:g} Hz, got {edge:g}")
    refine_delay = check.frame_count(refine_delay, "refine_delay", minimum=1)
    delays = tuple(check.frame_count(d, "adequacy_delays", minimum=1) for d in adequacy_delays)
    holdout = check.real_scalar(holdout, "holdout")
    if not 0.0 <= holdout <= 0.5:
        raise ParameterError(f"holdout must be in [0, 0.5], got {holdout:g}")
    n_samples = series.shape[0]
    split = n_samples - round(holdout * n_samples)
    if delays and (split < MIN_SAMPLES or n_samples - split < 64):
        logger.info("series too short for a held-back tail (%d samples): no adequacy verdict", n_samples)
        delays, split = (), n_samples
    if not delays:
        split = n_samples
    mixing, angle, gain, measured_names = None, 0.0, 0.0, names
    if decouple and n_axes == 2 and split >= 64:
        angle, gain = decoupling_rotation(series[:split])
        if gain > DECOUPLING_GAIN:
            rotation = rotation_matrix(angle)
            series = series @ rotation  # the model's axes, z = M^T y
            mixing = tuple(tuple(row) for row in rotation)
            measured_names, names = names, tuple(f"{name}'" for name in names)
            logger.info("axes rotated by %.1f deg: each predicted alone, %.1f%% better", np.rad2deg(angle), 100 * gain)
        else:
            angle = 0.0

    def psd_fit(part: NDArray) -> tuple[WelchSpectrum, list[AxisModel]]:
        spectrum = welch_spectrum(part, fs)
        axes = [
            _identify_axis(spectrum, spectrum.psd[:, i], (low, high), edge, order, count, automatic, names[i])
            for i in range(n_axes)
        ]
        return spectrum, axes

    head = series[:split]
    _, axes = psd_fit(head)
    at_bounds: list[tuple[str, ...]] = [() for _ in range(n_axes)]
    likelihoods: list[float | None] = [None] * n_axes
    if refine:
        if automatic_order:
            axes = [_choose_ar_order(axis, head[:, i], fs, max_ar_order) for i, axis in enumerate(axes)]
        refined = _refine_axes(axes, head, fs, refine_delay, multi_start=True)
        axes = [r.axis for r in refined]
    adequacy: list[dict[int, float]] = [{} for _ in range(n_axes)]
    tried_auto = [automatic_order] * n_axes
    with_residual = alone = [False] * n_axes
    if delays:
        reference = _reference_errors(series, split, delays)
        adequacy = _adequacy(axes, series, split, fs, reference)
        if refine and escalate and not automatic_order:
            axes, adequacy, tried_auto = _escalate(
                axes, adequacy, series, split, fs, refine_delay, reference, max_ar_order
            )
        if escalate:
            axes, adequacy, with_residual = _add_residuals(axes, adequacy, series, split, fs, reference)
        alone = [with_residual[i] and not a.vibrations and a.atmosphere is None for i, a in enumerate(axes)]
        axes = [replace(axis, residual=None) for axis in axes]  # refitted below, on the final components
        if refine:  # the same model, now refined on everything (a few steps from the head's optimum)
            refined = _refine_axes(axes, series, fs, refine_delay, multi_start=False, max_iterations=2)
            axes = [r.axis for r in refined]
        else:
            _, axes = psd_fit(series)
    if refine:
        at_bounds = [r.at_bounds for r in refined]
        likelihoods = [r.log_likelihood for r in refined]
    spectrum = welch_spectrum(series, fs)
    final = []
    centred = series - series.mean(axis=0)
    for i, axis in enumerate(axes):
        axis, line_flags = _line_powers(axis, spectrum, spectrum.psd[:, i])
        if with_residual[i]:  # the innovations of the final components, over the whole series
            if alone[i]:  # the residual alone (a PSD fit without refinement would bring components back)
                axis = _residual_alone(axis.name, centred[:, i])
            axis = replace(axis, residual=_fit_residual(axis, centred[:, i], fs))
        total = _axis_psd(axis, spectrum) * axis.residual_colouring(spectrum.freqs, fs)
        flags = line_flags + _flags(axis, spectrum, spectrum.psd[:, i], total, at_bounds[i], adequacy[i], tried_auto[i])
        for flag in flags:
            logger.warning("axis %s: %s", axis.name, flag)
        quality = _quality(spectrum, spectrum.psd[:, i], total, flags, refine, likelihoods[i], adequacy[i])
        final.append(replace(axis, fit=quality))
    config = {
        "n_vibrations": n_vibrations,
        "max_vibrations": max_vibrations,
        "ar_order": ar_order,
        "ar_orders": [0 if a.atmosphere is None else len(a.atmosphere.coefficients) for a in final],
        "residual_orders": [0 if a.residual is None else a.residual.order for a in final],
        "band": [low, high],
        "noise_edge": edge,
        "n_samples": int(n_samples),
        "nperseg": spectrum.nperseg,
        "welch_averages": spectrum.averages,
        "refine": bool(refine),
        "escalate": bool(escalate),
        "escalated_axes": [
            name for name, tried in zip(names, tried_auto, strict=True) if tried and not automatic_order
        ],
        "refine_delay": refine_delay,
        "adequacy_delays": list(delays),
        "holdout": holdout if delays else 0.0,
        "decouple": bool(decouple),
        "decoupling_angle_degrees": float(np.rad2deg(angle)),
        "decoupling_gain": gain,
        "measured_axis_names": list(measured_names),
    }
    model = DisturbanceModel(axes=tuple(final), fs=fs, units=units, config=config, mixing=mixing)
    fits = ()
    if refine:  # the fits of the whole series (the head is the whole series when nothing was held back)
        fits = tuple(
            AxisFit(axis.name, r.parameter_names, r.covariance, r.log_likelihood, r.n_scored, r.at_bounds)
            for axis, r in zip(final, refined, strict=True)
        )
    return IdentificationResult(model, spectrum, fits)


def _refine_axes(
    axes: list[AxisModel], series: NDArray, fs: float, delay: int, *, multi_start: bool, max_iterations: int = 30
) -> list[RefinedAxis]:
    """:func:`ttlqg.identification.refine.refine_axis` on every axis, the axes in parallel threads.

    The filter passes (scipy's ``sosfilt``, LAPACK) release the GIL, so two axes take
    about the time of one on two cores; BLAS runs one thread in each
    (:func:`ttlqg._threads.own_threads`), so the two do not oversubscribe the cores.
    """

    def one(index: int) -> RefinedAxis:
        return refine_axis(
            axes[index], series[:, index], fs, delay=delay, multi_start=multi_start, max_iterations=max_iterations
        )

    return map_in_own_threads(one, range(len(axes)))


def _choose_ar_order(axis: AxisModel, series: NDArray, fs: float, max_order: int) -> AxisModel:
    """The atmosphere order with the lowest BIC of the time-domain likelihood, vibrations held.

    Every order from 0 to ``max_order`` starts from the PSD fit's noise and from a
    Yule-Walker fit of the order to the series itself, and is refined over the
    atmosphere and the noise alone (:func:`ttlqg.identification.refine.refine_atmosphere`).
    """
    y = series - series.mean()
    results = []
    for order in range(0, max_order + 1):
        candidate = replace(axis, atmosphere=None if order == 0 else _yule_walker_atmosphere(y, order))
        fitted = refine_atmosphere(candidate, y, fs)
        # Per-sample likelihoods on a common count: each fit leaves out its own burn-in.
        results.append((_bic(fitted, order, axis, y.size), order, fitted.axis))
    _, order, chosen = min(results, key=lambda item: item[0])
    logger.info("axis %s: BIC chose an AR(%d) atmosphere", axis.name, order)
    return chosen


def _extend_ar_order(axis: AxisModel, series: NDArray, fs: float, max_order: int) -> AxisModel:
    """A refined axis with a higher atmosphere order, if BIC prefers one; else the axis itself.

    Each order above the axis's own starts twice, from its atmosphere with zero
    coefficients appended (the same model, so no worse) and from a Yule-Walker fit of
    the series (a different optimum, often the better one for a coloured floor), and is
    refined over the atmosphere and the noise: two starts instead of the pole grid of
    :func:`_choose_ar_order`, a fraction of its cost. The starts are independent fits,
    run in threads of our own (their filter passes release the GIL).
    """
    y = series - series.mean()
    current = 0 if axis.atmosphere is None else len(axis.atmosphere.coefficients)
    if current == 0 or current >= max_order:
        return axis
    assert axis.atmosphere is not None
    base = replace(axis, fit=None)
    starts: list[tuple[int, Atmosphere]] = []
    for order in range(current + 1, max_order + 1):
        padded = (*axis.atmosphere.coefficients, *([0.0] * (order - current)))
        starts.append((order, replace(axis.atmosphere, coefficients=padded)))  # the axis's own model: never worse
        starts.append((order, _yule_walker_atmosphere(y, order)))  # the series' own AR, its own sigma

    def fit(start: tuple[int, Atmosphere]) -> tuple[float, int, AxisModel]:
        order, atmosphere = start
        fitted = refine_axis(
            replace(axis, atmosphere=atmosphere), y, fs, multi_start=False, free="atmosphere", max_iterations=20
        )
        return _bic(fitted, order, axis, y.size), order, fitted.axis

    start = refine_axis(base, y, fs, multi_start=False, free="atmosphere", max_iterations=1)
    results = [(_bic(start, current, axis, y.size), current, axis), *map_in_own_threads(fit, starts)]
    _, order, chosen = min(results, key=lambda item: item[0])
    logger.info("axis %s: BIC chose an AR(%d) atmosphere", axis.name, order)
    return chosen


def _bic(fitted: RefinedAxis, order: int, axis: AxisModel, n: int) -> float:
    """BIC of a refined axis with an AR(order) atmosphere (per-sample likelihood on ``n`` samples)."""
    parameters = (order + 1 if order else 0) + 3 * len(axis.vibrations) + 1
    return float(n * np.log(fitted.prediction_error_variance) + parameters * np.log(n))


def _yule_walker_atmosphere(y: NDArray, order: int) -> Atmosphere:
    """AR(order) of the series itself by Yule-Walker (Levinson-Durbin), as a starting point."""
    n = y.size
    spectrum = np.fft.rfft(y, 2 * n)
    autocovariance = np.fft.irfft(np.abs(spectrum) ** 2)[: order + 1] / n
    reflection = _levinson_reflection(autocovariance, order)
    coefficients = _reflection_to_ar(reflection)
    variance = autocovariance[0] * np.prod(1 - reflection**2)
    return Atmosphere(tuple(float(c) for c in coefficients), float(np.sqrt(max(variance, 1e-300))))


def _escalate(
    axes: list[AxisModel],
    adequacy: list[dict[int, float]],
    series: NDArray,
    split: int,
    fs: float,
    delay: int,
    reference: dict[int, NDArray],
    max_order: int,
) -> tuple[list[AxisModel], list[dict[int, float]], list[bool]]:
    """Axes the verdict finds wanting, identified again with the BIC-chosen atmosphere order.

    The paper's AR(2) atmosphere cannot follow every smooth spectrum (a coloured noise
    floor, a bend the power law misses). Where an axis's verdict exceeds
    :data:`ADEQUACY_LIMIT`, its atmosphere order is chosen by BIC on the training part
    (:func:`_choose_ar_order`, from the refined vibrations), the axis refined again, and
    the new model kept only if it predicts the held-back tail better: the tail decides,
    not the training fit. Returns the axes, their verdicts and which axes were tried.
    """
    poor = [i for i, verdict in enumerate(adequacy) if max(verdict.values(), default=0.0) > ADEQUACY_LIMIT]
    tried = [i in poor for i in range(len(axes))]
    if not poor:
        return axes, adequacy, tried
    head = series[:split]
    extended = {i: _extend_ar_order(axes[i], head[:, i], fs, max_order) for i in poor}
    changed = [i for i in poor if extended[i] is not axes[i]]
    if not changed:  # BIC kept every order: nothing new to score
        return axes, adequacy, tried
    # From the extended atmosphere, every parameter again (a few steps: the rest is refined already).
    refined = _refine_axes([extended[i] for i in changed], head[:, changed], fs, delay, multi_start=False)
    candidates = list(axes)
    for i, result in zip(changed, refined, strict=True):
        candidates[i] = result.axis
    # The verdict's predictor is coupled across all axes: score every axis, keep per axis.
    verdicts = _adequacy(candidates, series, split, fs, reference)
    kept, kept_verdicts = list(axes), list(adequacy)
    for i in changed:
        if max(verdicts[i].values()) < max(adequacy[i].values()):
            kept[i], kept_verdicts[i] = candidates[i], verdicts[i]
            order = 0 if candidates[i].atmosphere is None else len(candidates[i].atmosphere.coefficients)
            logger.info(
                "axis %s: an AR(%d) atmosphere predicts the held-back tail better (%.3g against %.3g)",
                axes[i].name,
                order,
                max(verdicts[i].values()),
                max(adequacy[i].values()),
            )
    return kept, kept_verdicts, tried


def _fit_residual(axis: AxisModel, series: NDArray, fs: float) -> Residual | None:
    """An AR model of the axis's one-step innovations on a centred series, or None where none is stationary.

    The validated predictor of :mod:`ttlqg.prediction` (history and ridge by blocked
    cross-validation) fitted to the innovations of the axis's components: its one-step
    coefficients are the residual's, its held-back error the residual's variance.
    """
    innovation = axis_innovation_filter(replace(axis, residual=None), fs)
    errors = innovation.errors(series, 1)[innovation.burn_in(series.size) :]
    try:
        orders = tuple(p for p in RIDGE_ORDERS if p <= MAX_RESIDUAL_ORDER)
        predictor = fit_ridge_predictor(errors[:, None], 1, orders=orders)
    except ShapeError:  # too short for even the shortest history
        return None
    b = predictor.coefficients[:, 0]
    # The residual is the innovations' own model: it must be stationary (a root inside the unit circle).
    if np.max(np.abs(np.roots(np.concatenate([[1.0], -b]))), initial=0.0) >= 1.0 - 1e-9:
        logger.info("axis %s: the residual AR(%d) is not stationary; none kept", axis.name, b.size)
        return None
    return Residual(tuple(float(v) for v in b), float(np.sqrt(predictor.training_variance[0])))


def _residual_alone(name: str, column: NDArray) -> AxisModel:
    """The residual-alone candidate's base: no components, white noise of the column's variance."""
    return AxisModel(None, (), float(np.std(column)), name=name)


def _add_residuals(
    axes: list[AxisModel],
    adequacy: list[dict[int, float]],
    series: NDArray,
    split: int,
    fs: float,
    reference: dict[int, NDArray],
) -> tuple[list[AxisModel], list[dict[int, float]], list[bool]]:
    """Axes the verdict still finds wanting, with a residual fitted on the head; kept where the tail says so.

    Two candidates per such axis: its components with a residual on their innovations
    (the physics kept), and the residual alone on the series itself (no components: white
    noise of the series' variance, coloured by the residual), for the records where the
    components' notches sit so close to the lines that what they leave is too narrow for a
    residual to follow. Escalation goes as far as the data needs: the components with a
    residual first, kept where they predict the held-back tail better than the axis as it
    was; the residual alone only where that still leaves the axis above
    :data:`ADEQUACY_LIMIT`, kept where it predicts the tail better still. Returns the axes,
    their verdicts and which axes kept a residual.
    """
    poor = [i for i, verdict in enumerate(adequacy) if max(verdict.values(), default=0.0) > ADEQUACY_LIMIT]
    kept, kept_verdicts, with_residual = list(axes), list(adequacy), [False] * len(axes)
    if not poor:
        return kept, kept_verdicts, with_residual
    head = series[:split] - series[:split].mean(axis=0)
    options: list[list[AxisModel]] = [[] for _ in axes]
    for i in poor:
        for base in (axes[i], _residual_alone(axes[i].name, head[:, i])):
            residual = _fit_residual(base, head[:, i], fs)
            if residual is not None:
                options[i].append(replace(base, residual=residual))
    for choice in range(2):  # as far as the data needs: the second only where the first left an axis wanting
        wanting = [i for i in poor if max(kept_verdicts[i].values()) > ADEQUACY_LIMIT and len(options[i]) > choice]
        if not wanting:
            break
        candidates = [options[i][choice] if i in wanting else kept[i] for i in range(len(axes))]
        verdicts = _adequacy(candidates, series, split, fs, reference)  # coupled across axes: all scored
        for i in wanting:
            if max(verdicts[i].values()) < max(kept_verdicts[i].values()):
                kept[i], kept_verdicts[i], with_residual[i] = candidates[i], verdicts[i], True
    for i in poor:
        if with_residual[i]:
            logger.info(
                "axis %s: a residual AR(%d)%s predicts the held-back tail better (%.3g against %.3g)",
                axes[i].name,
                kept[i].residual.order,  # type: ignore[union-attr]
                " on its components' innovations" if kept[i].vibrations or kept[i].atmosphere else " alone",
                max(kept_verdicts[i].values()),
                max(adequacy[i].values()),
            )
    return kept, kept_verdicts, with_residual


def _reference_errors(series: NDArray, split: int, delays: tuple[int, ...]) -> dict[int, NDArray]:
    """Per delay, the tail's mean square error of the best linear predictor of the head (:mod:`ttlqg.prediction`).

    The verdict's yardstick: fitted once per identification, whatever models are scored against it.
    """
    reference = {}
    for d, predictor in zip(delays, fit_ar_predictors(series[:split], delays), strict=True):
        context = split - predictor.order - d + 1
        reference[d] = predictor.error_variance(series[context:])
    return reference


def _adequacy(
    axes: list[AxisModel], series: NDArray, split: int, fs: float, reference: dict[int, NDArray]
) -> list[dict[int, float]]:
    """Per axis and delay: the model's d-step error on the tail over the reference predictor's."""
    centred = series - series[:split].mean(axis=0)
    verdict: list[dict[int, float]] = [{} for _ in axes]
    filters = [axis_innovation_filter(axis, fs, max_delay=max(reference)) for axis in axes]
    for d, errors in reference.items():
        for i, innovation in enumerate(filters):
            model_error = np.mean(innovation.errors(centred[:, i], d)[split:] ** 2)
            verdict[i][d] = float(model_error / errors[i]) if errors[i] > 0 else float("inf")
    return verdict
