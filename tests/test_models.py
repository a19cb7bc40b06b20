"""State-space models: validation, components, composition, delay, python-control export."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import ttlqg as tt
from ttlqg.paper import identity_model, identity_model_undelayed


def _model(**overrides):
    matrices = dict(A=np.eye(8) * 0.5, B=np.zeros((8, 2)), C=np.zeros((2, 8)), D=np.eye(2), W=np.eye(8), V=np.eye(2))
    matrices.update(overrides)
    return tt.StateSpace(**matrices)


def test_valid_model_sizes():
    model = _model()
    assert (model.n_states, model.n_inputs, model.n_outputs) == (8, 2, 2)


def test_shape_error_names_argument_and_shapes():
    with pytest.raises(tt.ShapeError, match=r"C must have shape \(2, 8\), got \(8, 2\)"):
        _model(C=np.zeros((8, 2)))


def test_non_square_A():
    with pytest.raises(tt.ShapeError, match="A must be square"):
        _model(A=np.zeros((8, 7)))


def test_nan_in_W():
    W = np.eye(8)
    W[3, 3] = np.nan
    with pytest.raises(tt.NonFiniteError, match="W must be finite"):
        _model(W=W)


def test_asymmetric_and_indefinite_covariances():
    W = np.eye(8)
    W[0, 1] = 0.3
    with pytest.raises(tt.ParameterError, match="W must be symmetric"):
        _model(W=W)
    with pytest.raises(tt.ParameterError, match="V must be positive semi-definite"):
        _model(V=np.diag([1.0, -1.0]))


def test_model_is_immutable():
    model = _model()
    with pytest.raises(ValueError):
        model.A[0, 0] = 3.0
    with pytest.raises(AttributeError):
        model.A = np.eye(8)


def test_negative_sigma_is_rejected():
    with pytest.raises(tt.ParameterError, match="sigma must be >= 0"):
        tt.ar_component([0.5], -1.0)
    with pytest.raises(tt.ParameterError, match="sigma must be >= 0"):
        tt.vibration_component(10.0, 0.01, -0.1, 100.0)
    with pytest.raises(tt.ParameterError, match="noise_sigma must be >= 0"):
        tt.disturbance_model([[tt.ar_component([0.5], 1.0)]], [-0.1])


def test_ar_component_layout_and_variance():
    a, sigma = 0.8, 0.3
    component = tt.ar_component([a], sigma)
    assert component.n_states == 1
    # AR(1) variance sigma^2 / (1 - a^2)
    np.testing.assert_allclose(component.output_variance(), [sigma**2 / (1 - a**2)], rtol=1e-12)
    third = tt.ar_component([0.5, 0.2, -0.1], 1.0)
    np.testing.assert_array_equal(third.A, [[0.5, 0.2, -0.1], [1, 0, 0], [0, 1, 0]])
    np.testing.assert_array_equal(third.C, [[1, 0, 0]])
    np.testing.assert_array_equal(third.W, np.diag([1.0, 0, 0]))


def test_ar_component_rejects_non_stationary_unless_asked():
    with pytest.raises(tt.ParameterError, match="non-stationary"):
        tt.ar_component([1.0], 1.0)
    assert tt.ar_component([1.0], 1.0, require_stationary=False).n_states == 1


def test_ar2_variance_matches_yule_walker():
    a1, a2, sigma = 1.6, -0.64 * 1.1, 0.1
    gamma0 = (1 - a2) * sigma**2 / ((1 + a2) * ((1 - a2) ** 2 - a1**2))
    np.testing.assert_allclose(tt.ar_component([a1, a2], sigma).output_variance(), [gamma0], rtol=1e-10)


@given(
    frequency=st.floats(1.0, 400.0),
    damping=st.floats(1e-4, 0.5),
)
def test_vibration_poles_are_the_damped_oscillator(frequency, damping):
    fs = 1000.0
    a1, a2 = tt.vibration_coefficients(frequency, damping, fs)
    poles = np.roots([1.0, -a1, -a2])
    x = 2 * np.pi * frequency / fs
    np.testing.assert_allclose(np.abs(poles), np.exp(-damping * x), rtol=1e-9)
    np.testing.assert_allclose(np.sort(np.abs(np.angle(poles))), np.sqrt(1 - damping**2) * x, rtol=1e-9)


def test_vibration_parameter_errors():
    with pytest.raises(tt.ParameterError, match="Nyquist"):
        tt.vibration_component(60.0, 0.01, 0.1, 100.0)
    with pytest.raises(tt.ParameterError, match="damping must be < 1"):
        tt.vibration_component(10.0, 1.5, 0.1, 100.0)


def test_disturbance_model_matches_the_papers_eight_state_example():
    fs = 1000.0
    tip = [tt.ar_component([1.5, -0.6], 0.1), tt.vibration_component(50.0, 0.01, 0.02, fs)]
    tilt = [tt.ar_component([1.4, -0.5], 0.2), tt.vibration_component(80.0, 0.02, 0.03, fs)]
    model = tt.disturbance_model([tip, tilt], [0.05, 0.07], fs=fs)
    vt, vl = tt.vibration_coefficients(50.0, 0.01, fs), tt.vibration_coefficients(80.0, 0.02, fs)
    A = np.zeros((8, 8))
    for row, (a1, a2) in zip((0, 2, 4, 6), ((1.5, -0.6), vt, (1.4, -0.5), vl), strict=True):
        A[row, row : row + 2] = a1, a2
        A[row + 1, row] = 1.0
    np.testing.assert_allclose(model.A, A, atol=0)
    np.testing.assert_array_equal(model.B, np.zeros((8, 2)))
    np.testing.assert_array_equal(model.C, [[1, 0, 1, 0, 0, 0, 0, 0], [0, 0, 0, 0, 1, 0, 1, 0]])
    np.testing.assert_array_equal(model.D, np.eye(2))
    np.testing.assert_allclose(np.diag(model.W), [0.01, 0, 0.0004, 0, 0.04, 0, 0.0009, 0])
    np.testing.assert_allclose(model.V, np.diag([0.05**2, 0.07**2]))
    assert model.fs == fs


def test_components_with_different_fs_are_rejected():
    with pytest.raises(tt.ParameterError, match="share one sampling frequency"):
        tt.parallel(tt.vibration_component(10.0, 0.1, 1.0, 100.0), tt.vibration_component(10.0, 0.1, 1.0, 200.0))


def test_zero_delay_returns_the_same_model(disturbance):
    assert disturbance.with_delay(0) is disturbance


def test_delay_of_the_papers_identity_model():
    delayed = identity_model_undelayed().with_delay(1)
    expected = identity_model()
    for name in "ABCDWV":
        np.testing.assert_array_equal(getattr(delayed, name), getattr(expected, name))


@pytest.mark.parametrize("delay", [1, 2, 3, 5])
def test_delay_structure_and_impulse_response(disturbance, delay):
    plant = disturbance.with_delay(delay)
    n, m = disturbance.n_states, disturbance.n_inputs
    assert plant.n_states == n + m * delay and plant.delay == delay and plant.is_strictly_proper
    np.testing.assert_array_equal(plant.W[n:, :], 0.0)
    # A command u_0 = e_0 first shows in y_d, and only there (D = I, B = 0).
    x = plant.B @ np.array([1.0, 0.0])
    outputs = []
    for _ in range(delay + 3):
        outputs.append(plant.C @ x)
        x = plant.A @ x
    impulse = np.array(outputs)
    expected = np.zeros_like(impulse)
    expected[delay - 1, 0] = 1.0  # y_{k+1} is outputs[0]
    np.testing.assert_array_equal(impulse, expected)


@pytest.mark.parametrize("delay", [-1, "2", True, 0.5, float("nan")])
def test_bad_delay(disturbance, delay):
    with pytest.raises((tt.ParameterError, tt.NonFiniteError), match="delay must"):
        disturbance.with_delay(delay)


@pytest.mark.parametrize("delay", [1.25, 2.6])
def test_fractional_delay_blends_the_two_neighbouring_commands(disturbance, delay):
    plant = disturbance.with_delay(delay)
    d, alpha = int(delay), delay - int(delay)
    n, m = disturbance.n_states, disturbance.n_inputs
    assert plant.n_states == n + m * (d + 1) and plant.delay == pytest.approx(delay) and plant.is_strictly_proper
    x = plant.B @ np.array([0.0, 1.0])
    impulse = []
    for _ in range(d + 4):
        impulse.append(plant.C @ x)
        x = plant.A @ x
    expected = np.zeros((d + 4, 2))
    expected[d - 1, 1], expected[d, 1] = 1.0 - alpha, alpha  # y_{k+d} and y_{k+d+1}
    np.testing.assert_allclose(np.array(impulse), expected, atol=1e-15)
    # The mean delay of the impulse response is the delay asked for.
    lags = np.arange(1, d + 5)
    assert lags @ np.array(impulse)[:, 1] == pytest.approx(delay)


def test_fractional_delay_lqg_is_optimal_between_its_integer_neighbours(disturbance):
    plant = disturbance.with_delay(1.4)
    designed = tt.LQG(plant)
    variance = tt.predicted_variance(plant, designed)
    for wrong in (1, 2):  # an LQG designed for an integer delay, run on the fractional plant
        try:
            mismatched = tt.predicted_variance(plant, tt.LQG(disturbance.with_delay(wrong)))
        except tt.UnstableClosedLoopError:  # worse still
            continue
        assert np.all(variance <= mismatched + 1e-12)
    lower = tt.predicted_variance(disturbance.with_delay(1), tt.LQG(disturbance.with_delay(1)))
    upper = tt.predicted_variance(disturbance.with_delay(2), tt.LQG(disturbance.with_delay(2)))
    assert np.all(lower <= variance + 1e-12) and np.all(variance <= upper + 1e-12)


def test_to_python_control(disturbance):
    control = pytest.importorskip("control")
    system = disturbance.with_delay(1).to_python_control()
    assert isinstance(system, control.StateSpace)
    np.testing.assert_array_equal(system.A, disturbance.with_delay(1).A)
    assert system.dt == pytest.approx(1 / disturbance.fs)


def test_stationary_covariance_requires_stability():
    with pytest.raises(tt.ParameterError, match="A must be stable"):
        identity_model().stationary_covariance()
