"""The honest floor (issue 26): the validated predictor's algebra, its choices, and how it compares on crowded spectra.

The floor is only as honest as the predictor behind it. These tests check the shortcuts
that make a several-hundred-lag validation cheap (the Gram matrix without the lagged
matrix, errors by FFT) against the plain products, the choices it makes on processes
whose best predictor is known, and, on the crowded generator, that it is at least as
strong as an independent plain least-squares yardstick (order 4 to 256 chosen on a
held-back quarter) and stronger than the old AIC-64 floor.
"""

from __future__ import annotations

import numpy as np
import pytest
from tests.adversarial import crowded_spectrum
from tests.yardsticks import strong_floor

import ttlqg as tt
from ttlqg import prediction


def _explicit_gram(centred: np.ndarray, n_columns: int, lead: int, first: int, stop: int) -> np.ndarray:
    """``X^T X`` of the lagged columns, the lagged matrix built: what _lag_gram must equal."""
    rows = np.arange(first, stop)
    lagged = np.hstack([centred[rows + lead - c] for c in range(n_columns)])  # lag-major, as lagged_regression
    return lagged.T @ lagged


@pytest.mark.parametrize(
    ("n_axes", "n_columns", "lead", "first", "stop"),
    [(1, 7, 1, 6, 300), (2, 12, 2, 20, 517), (3, 5, 0, 4, 90), (2, 40, 2, 45, 47)],  # the last: rows built
)
def test_the_gram_matrix_without_the_lagged_matrix_equals_the_products(rng, n_axes, n_columns, lead, first, stop):
    centred = rng.standard_normal((stop + lead + 3, n_axes)) @ rng.standard_normal((n_axes, n_axes))
    gram = prediction._lag_gram(centred, n_columns, lead, first, stop)
    expected = _explicit_gram(centred, n_columns, lead, first, stop)
    np.testing.assert_allclose(gram, expected, atol=1e-9 * np.abs(expected).max())
    with pytest.raises(tt.ShapeError, match="outside the series"):
        prediction._lag_gram(centred, n_columns, lead, n_columns - 2 - lead, stop)


@pytest.mark.parametrize("order", [5, 100])  # direct convolution below 65 lags, FFT above
def test_prediction_errors_equal_the_regression_residuals(rng, order):
    data = rng.standard_normal((3000, 2))
    coefficients = 0.01 * rng.standard_normal((order * 2, 2))
    lagged, target = tt.prediction.lagged_regression(data, order, 2)
    np.testing.assert_allclose(
        prediction._prediction_errors(data, coefficients, order, 2), target - lagged @ coefficients, atol=1e-10
    )


def _ar2(rng: np.random.Generator, n: int, a: tuple[float, float] = (1.6, -0.8)) -> np.ndarray:
    x = np.zeros(n + 200)
    e = rng.standard_normal(n + 200)
    for k in range(2, n + 200):
        x[k] = a[0] * x[k - 1] + a[1] * x[k - 2] + e[k]
    return x[200:]


def test_on_an_ar2_process_the_validated_error_is_the_innovation_variance(rng):
    """The best 1-step predictor of AR(2) with unit innovations errs by exactly 1; 2 steps by 1 + a1^2."""
    series = _ar2(rng, 40_000)
    for delay, theory in ((1, 1.0), (2, 1.0 + 1.6**2)):
        predictor = tt.fit_ar_predictor(series[:20_000], delay)
        achieved = float(predictor.error_variance(series[20_000:])[0])
        assert achieved == pytest.approx(theory, rel=0.03)  # ~1% standard error at 20 000 rows
        # The cross-validated error it reports estimates the same thing (rows it never fitted).
        assert float(predictor.training_variance[0]) == pytest.approx(theory, rel=0.05)


def test_a_fixed_order_with_a_fractional_horizon_is_least_squares_on_the_blended_window(rng):
    series = _ar2(rng, 4000)[:, None]
    order, delay, alpha = 8, 2, 0.3
    fitted = tt.fit_ridge_predictor(series, delay + alpha, orders=(order,), strengths=(0.0,))
    centred = series - series.mean(axis=0)
    lagged, target = tt.prediction.lagged_regression(centred, order + 1, delay)
    blended = (1 - alpha) * lagged[:, :order] + alpha * lagged[:, 1:]
    expected = np.linalg.lstsq(blended, target, rcond=None)[0]
    np.testing.assert_allclose(fitted.coefficients, expected, rtol=1e-8, atol=1e-10)


def test_an_axis_driven_by_the_other_is_predicted_from_both_and_independent_axes_each_from_its_own(rng):
    driver = _ar2(rng, 12_000)
    follower = np.roll(driver, 3) * 0.8 + 0.3 * _ar2(rng, 12_000, (0.5, 0.2))
    predictor = tt.fit_ar_predictor(np.column_stack([driver, follower])[:8000], 1)
    taps = predictor.coefficients.reshape(predictor.order, 2, 2)  # [lag, from axis, to axis]
    assert np.abs(taps[:, 0, 1]).max() > 0.3  # the follower's prediction leans on the driver's lags
    coupled = predictor.error_variance(np.column_stack([driver, follower])[8000:])[1]
    alone = tt.fit_ar_predictor(follower[:8000], 1).error_variance(follower[8000:])[0]
    assert coupled < 0.5 * alone
    independent = np.column_stack([_ar2(rng, 8000), _ar2(rng, 8000, (1.2, -0.5))])
    taps = tt.fit_ar_predictor(independent, 1).coefficients.reshape(-1, 2, 2)
    # Each axis alone predicts at least as well on held-back blocks with half the coefficients;
    # where the coupled fit still won, its cross terms are small.
    assert np.abs(taps[:, 1, 0]).max() < 0.05 and np.abs(taps[:, 0, 1]).max() < 0.05


def test_a_series_too_short_or_without_noise_is_refused_or_fitted_finite(rng):
    with pytest.raises(tt.ShapeError, match=r"train must have at least \d+ samples"):
        tt.fit_ar_predictor(rng.standard_normal((60, 2)), 2)
    t = np.arange(3000) / 1000.0
    line = np.column_stack([np.sin(2 * np.pi * 37.0 * t), np.cos(2 * np.pi * 151.0 * t)])
    predictor = tt.fit_ar_predictor(line[:2000], 2)
    error = predictor.error_variance(line[2000:])
    assert np.all(np.isfinite(error)) and np.all(error >= 0) and np.all(error < 1e-8)
    assert np.all(np.isfinite(predictor.training_variance)) and np.all(predictor.training_variance >= 0)


def _floor(data: np.ndarray, half: int, delay: int, **options) -> np.ndarray:
    """Replay's floor: fitted on the first half, scored on the second with its lags reaching back."""
    predictor = tt.fit_ar_predictor(data[:half], delay, **options)
    return predictor.error_variance(data[half - predictor.order - delay + 1 :])


@pytest.mark.parametrize("seed", [0, 1])
def test_on_crowded_spectra_the_floor_is_at_least_as_strong_as_plain_least_squares(seed):
    """Validated floor RMS within 2% of the strong yardstick (or below) on each axis, and below the old AIC-64 floor."""
    data, _ = crowded_spectrum(seed)
    half = data.shape[0] // 2
    for delay in (1, 2):
        floor = _floor(data, half, delay)
        old = _floor(data, half, delay, order="aic", max_order=64)
        for axis in range(2):
            strong = strong_floor(data[:half, axis], data[half:, axis], delay)
            assert np.sqrt(floor[axis] / strong) <= 1.02, (seed, delay, axis, floor[axis], strong)
        assert np.all(floor <= old * 1.001), (seed, delay, floor, old)
        assert np.any(floor < 0.97 * old), (seed, delay, floor, old)  # the old yardstick was lenient here


def test_on_crowded_spectra_the_predictive_controller_keeps_a_long_history_and_is_the_floor():
    """Predictive uses the floor's own fit (hundreds of lags on a crowded record); the adaptive one stays short."""
    data, _ = crowded_spectrum(2)
    half = data.shape[0] // 2
    controller = tt.Predictive.from_training(data[:half], 1)
    floor = tt.fit_ar_predictor(data[:half], 1)
    assert controller.order > 32
    np.testing.assert_array_equal(controller.predictor.coefficients, floor.coefficients)
    run = tt.replay(data[half:], {"predictive": controller}, 1)["predictive"]
    start = controller.order + controller.delay - 1
    np.testing.assert_allclose(
        np.mean(run.residuals[start:] ** 2, axis=0), floor.error_variance(data[half:]), rtol=1e-9
    )
    assert tt.AdaptivePredictive.from_training(data[:half], 1).order <= 32
