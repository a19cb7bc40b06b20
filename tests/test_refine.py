"""Time-domain refinement and the data-driven predictor: their defining equations."""

from __future__ import annotations

import numpy as np
import pytest

import ttlqg as tt
from ttlqg.disturbance import Atmosphere, AxisModel, Vibration
from ttlqg.identification import axis_innovation_filter, refine_axis
from ttlqg.innovations_model import filter_riccati as _filter_riccati

FS = 1000.0


def _axis() -> AxisModel:
    return AxisModel(
        Atmosphere((1.7, -0.72), 0.02),
        (Vibration(40.0, 0.01, 0.01), Vibration(130.0, 0.002, 0.006)),
        0.03,
        name="tip",
    )


def _series(axis: AxisModel, n: int, seed: int) -> np.ndarray:
    model = tt.DisturbanceModel(axes=(axis,), fs=FS)
    return tt.simulate(model.to_statespace(delay=1), {"ol": tt.OpenLoop(1)}, n, seed=seed)["ol"].residuals[:, 0]


def test_doubling_riccati_matches_the_verified_solver():
    plant = tt.DisturbanceModel(axes=(_axis(),), fs=FS).to_statespace()
    reference = tt.solve_dare(plant.A.T, plant.C.T, plant.W, plant.V).P
    doubled = _filter_riccati(plant.A, plant.C[0], plant.W, float(plant.V[0, 0]))
    assert np.max(np.abs(doubled - reference)) <= 1e-9 * np.max(np.abs(reference))


def test_innovation_filter_equals_the_kalman_recursion_and_is_white():
    axis = _axis()
    plant = tt.DisturbanceModel(axes=(axis,), fs=FS).to_statespace()
    P = tt.solve_dare(plant.A.T, plant.C.T, plant.W, plant.V).P
    C = plant.C[0]
    s = C @ P @ C + plant.V[0, 0]
    gain = plant.A @ P @ C / s
    y = _series(axis, 20_000, seed=1)
    state = np.zeros(plant.n_states)
    innovations = np.empty(y.size)
    for k, value in enumerate(y):
        innovations[k] = value - C @ state
        state = plant.A @ state + gain * innovations[k]
    innovation_filter = axis_innovation_filter(axis, FS, max_delay=3)
    np.testing.assert_allclose(innovation_filter.errors(y), innovations, atol=1e-10 * np.std(y))
    assert innovation_filter.variance == pytest.approx(s, rel=1e-9)
    # Under the true model the innovations are white with the predicted variance (20 000 samples: 2% and 0.03).
    settled = innovations[innovation_filter.burn_in(y.size) :]
    assert np.var(settled) == pytest.approx(s, rel=0.03)
    lag1 = np.corrcoef(settled[1:], settled[:-1])[0, 1]
    assert abs(lag1) < 0.03
    # The d-step error of the filter equals the state-space d-step prediction error.
    two_step = innovation_filter.errors(y, 2)
    np.testing.assert_allclose(two_step[2:], _two_step_reference(plant.A, C, gain, y)[2:], atol=1e-9 * np.std(y))


def _two_step_reference(A: np.ndarray, C: np.ndarray, gain: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``y_k - C A xhat_{k-1|k-2}``: the prediction of y_k from samples up to k-2."""
    state = np.zeros(A.shape[0])  # xhat_{k|k-1}
    previous = np.zeros(A.shape[0])  # xhat_{k-1|k-2}
    errors = np.empty(y.size)
    for k, value in enumerate(y):
        errors[k] = value - C @ A @ previous
        previous = state
        state = A @ state + gain * (value - C @ state)
    return errors


def test_refinement_never_worsens_and_recovers_a_bad_start():
    truth = _axis()
    y = _series(truth, 50_000, seed=2)
    bad = AxisModel(Atmosphere((1.2, -0.3), 1e-15), truth.vibrations, 0.05, name="tip")  # a collapsed atmosphere
    refined = refine_axis(bad, y, FS)
    assert refined.prediction_error_variance <= refined.start_error_variance
    atmosphere = refined.axis.atmosphere
    assert atmosphere.sigma == pytest.approx(0.02, rel=0.25)
    assert refined.axis.noise_sigma == pytest.approx(0.03, rel=0.1)
    # As good a predictor as the truth, to the statistical scatter of 50 000 samples.
    truth_filter = axis_innovation_filter(truth, FS)
    truth_error = np.mean(truth_filter.errors(y - y.mean())[truth_filter.burn_in(y.size) :] ** 2)
    assert refined.prediction_error_variance <= 1.002 * truth_error
    assert refined.axis.atmosphere.sigma_stderr is not None


def test_ar_predictor_chooses_the_order_and_scores_out_of_sample():
    rng = np.random.default_rng(4)
    n = 40_000
    e = rng.standard_normal(n)
    x = np.zeros(n)
    for k in range(3, n):
        x[k] = 0.5 * x[k - 1] - 0.3 * x[k - 2] + 0.2 * x[k - 3] + e[k]
    predictor = tt.fit_ar_predictor(x[: n // 2], 1)
    assert predictor.order in (3, 4, 5)
    np.testing.assert_allclose(predictor.coefficients[:3, 0], [0.5, -0.3, 0.2], atol=0.03)
    held_out = predictor.error_variance(x[n // 2 :])
    assert held_out == pytest.approx(1.0, rel=0.03)
    with pytest.raises(tt.ShapeError, match="train must have at least"):
        tt.fit_ar_predictor(x[:50], 1, order=8)
    with pytest.raises(tt.ParameterError, match="order must be"):
        tt.fit_ar_predictor(x, 1, order="bic")


def test_fit_quality_round_trips_flags_and_adequacy_through_json(tmp_path):
    y = np.column_stack([_series(_axis(), 20_000, seed=5), _series(_axis(), 20_000, seed=6)])
    model = tt.identify(y, FS, n_vibrations=2).model
    again = tt.DisturbanceModel.from_json(model.to_json())
    for before, after in zip(model.axes, again.axes, strict=True):
        assert after.fit.adequacy == pytest.approx(before.fit.adequacy)
        assert set(after.fit.adequacy) == {1, 2}
        assert after.fit.flags == before.fit.flags and after.fit.refined
        # The true model is in the class: the verdict finds it adequate.
        assert max(after.fit.adequacy.values()) <= tt.ADEQUACY_LIMIT
