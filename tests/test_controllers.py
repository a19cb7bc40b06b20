"""Controllers: the integrator law, LQG gains (predict and cancel), fused step, realisation."""

from __future__ import annotations

import numpy as np
import pytest
from tests.conftest import random_disturbance

import ttlqg as tt


def test_open_loop_returns_zeros():
    controller = tt.OpenLoop(3)
    np.testing.assert_array_equal(controller.step(np.ones(3)), np.zeros(3))
    assert controller.n_inputs == 3 and isinstance(controller, tt.Controller)


def test_every_controller_is_a_callable_controller(disturbance):
    y = np.ones(2)
    for controller in (tt.OpenLoop(2), tt.Integrator(0.3), tt.LQG(disturbance.with_delay(1))):
        assert isinstance(controller, tt.Controller)
        expected = controller.step(y).copy()
        controller.reset()
        np.testing.assert_array_equal(controller(y), expected)


def test_integrator_law_with_leak(rng):
    gain, leak = np.array([0.3, 0.5]), 0.95
    controller = tt.Integrator(gain, leak)
    u = np.zeros(2)
    for y in rng.standard_normal((50, 2)):
        u = leak * u - gain * y
        np.testing.assert_allclose(controller(y), u, rtol=1e-14)
    controller.reset()
    np.testing.assert_array_equal(controller.step(np.zeros(2)), 0.0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"gain": -0.1}, "gain must be >= 0"),
        ({"gain": 0.1, "leak": 1.5}, r"leak must be in \[0, 1\]"),
        ({"gain": [0.1, 0.2], "n_inputs": 3}, r"gain must have shape \(3,\)"),
        ({"gain": np.nan}, "gain must be finite"),
    ],
)
def test_integrator_bad_parameters(kwargs, match):
    with pytest.raises((tt.ParameterError, tt.ShapeError, tt.NonFiniteError), match=match):
        tt.Integrator(**kwargs)


def test_lqg_rejects_non_models():
    with pytest.raises(tt.ParameterError, match=r"plant must be a ttlqg\.StateSpace"):
        tt.LQG(np.eye(2))


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_predict_and_cancel(disturbance, delay):
    """With delay d the optimal L applies -C A^d to the disturbance states, 0 to commands."""
    lqg = tt.LQG(disturbance.with_delay(delay))
    n = disturbance.n_states
    expected = -disturbance.C @ np.linalg.matrix_power(disturbance.A, delay)
    np.testing.assert_allclose(lqg.L[:, :n], expected, atol=1e-8)
    np.testing.assert_allclose(lqg.L[:, n:], 0.0, atol=1e-8)


def test_kalman_gain_formula(disturbance):
    plant = disturbance.with_delay(1)
    lqg = tt.LQG(plant)
    P, C, V = lqg.observer.P, plant.C, plant.V
    np.testing.assert_allclose(lqg.K, P @ C.T @ np.linalg.inv(C @ P @ C.T + V), rtol=1e-10, atol=1e-14)
    # The filter gain never corrects the stored commands: they are known exactly.
    np.testing.assert_allclose(lqg.K[disturbance.n_states :], 0.0, atol=1e-12)


def _naive_lqg(lqg: tt.LQG, measurements: np.ndarray) -> np.ndarray:
    """The paper's three stages written out, with no fusion."""
    A, B, C, D = lqg.plant.A, lqg.plant.B, lqg.plant.C, lqg.plant.D
    x_hat = np.zeros(lqg.plant.n_states)
    u = np.zeros(lqg.plant.n_inputs)
    commands = []
    for y in measurements:
        predicted = A @ x_hat + B @ u
        x_hat = predicted + lqg.K @ (y - C @ predicted - D @ u)
        u = lqg.L @ x_hat
        commands.append(u)
    return np.array(commands)


@pytest.mark.parametrize("delay", [0, 1, 2])
def test_fused_step_equals_the_three_stages(rng, delay):
    plant = random_disturbance(rng).with_delay(delay)
    lqg = tt.LQG(plant)
    measurements = rng.standard_normal((300, 2)) * 0.1
    fused = np.array([lqg.step(y).copy() for y in measurements])
    np.testing.assert_allclose(fused, _naive_lqg(lqg, measurements), rtol=1e-9, atol=1e-12)


def test_step_returns_read_only_views_of_its_buffers(disturbance):
    lqg = tt.LQG(disturbance.with_delay(1))
    returned = {id(lqg.step(np.ones(2))) for _ in range(10)}
    assert len(returned) <= 2  # two preallocated buffers take turns
    with pytest.raises(ValueError):
        lqg.step(np.ones(2))[0] = 1.0


def test_step_allocates_no_arrays(disturbance):
    import tracemalloc

    lqg = tt.LQG(disturbance.with_delay(1))
    integrator = tt.Integrator(0.3)
    y = np.ones(2)
    for controller in (lqg, integrator):
        controller.step(y)
        tracemalloc.start()
        before = tracemalloc.take_snapshot()
        for k in range(2000):
            controller.step(y) if k % 3 else controller.predict()
        after = tracemalloc.take_snapshot()
        tracemalloc.stop()
        grown = sum(stat.size_diff for stat in after.compare_to(before, "filename"))
        # 2000 steps allocating even one 16-byte array each would grow by > 30 kB.
        assert grown < 4096, f"{controller.name} allocated {grown} bytes over 2000 steps"


@pytest.mark.parametrize(
    "make", [lambda p: tt.OpenLoop(2), lambda p: tt.Integrator([0.2, 0.4], 0.99), lambda p: tt.LQG(p)]
)
def test_state_space_realisation_reproduces_step(rng, disturbance, make):
    plant = disturbance.with_delay(2)
    controller = make(plant)
    realisation = controller.state_space()
    xi = np.zeros(realisation.Ac.shape[0])
    for y in rng.standard_normal((100, 2)):
        expected = realisation.Cc @ xi + realisation.Dc @ y
        xi = realisation.Ac @ xi + realisation.Bc @ y
        np.testing.assert_allclose(controller.step(y), expected, rtol=1e-10, atol=1e-13)


def _reference_current_estimator(plant, lqg, measurements, dropped):
    """The LQG equations written out: predict, update (skipped on a dropped frame), control."""
    x, u, commands = np.zeros(plant.n_states), np.zeros(plant.n_inputs), []
    for y, drop in zip(measurements, dropped, strict=True):
        predicted = plant.A @ x + plant.B @ u
        x = predicted if drop else predicted + lqg.K @ (y - plant.C @ predicted - plant.D @ u)
        u = lqg.L @ x
        commands.append(u.copy())
    return np.array(commands)


@pytest.mark.parametrize("delay", [1, 2, 1.3])
def test_lqg_predict_is_the_kalman_time_update_alone(rng, disturbance, delay):
    plant = disturbance.with_delay(delay)
    lqg = tt.LQG(plant)
    measurements = rng.standard_normal((300, 2))
    dropped = rng.random(300) < 0.15
    dropped[[10, 11, 12]] = True  # several in a row
    expected = _reference_current_estimator(plant, lqg, measurements, dropped)
    pairs = zip(measurements, dropped, strict=True)
    got = np.array([(lqg.predict() if drop else lqg.step(y)).copy() for y, drop in pairs])
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-12)


def test_predict_keeps_lqg_on_the_frame_grid_when_frames_drop():
    """Closed loop with 5% dropped frames: an LQG told about the drops stays near its optimum.

    Not told, it takes the next measurement for the frame it missed and mistimes its
    17 Hz and 9 Hz predictions.
    """
    fs = 100.0
    tip = [tt.ar_component([1.8, -0.81], 0.01), tt.vibration_component(17.0, 0.005, 0.02, fs)]
    tilt = [tt.ar_component([1.7, -0.72], 0.01), tt.vibration_component(9.0, 0.005, 0.02, fs)]
    plant = tt.disturbance_model([tip, tilt], noise_sigma=[0.002, 0.002], fs=fs).with_delay(1)
    rng = np.random.default_rng(5)
    n = 40_000
    dropped = rng.random(n) < 0.05
    w = rng.multivariate_normal(np.zeros(plant.n_states), plant.W, size=n, method="eigh")
    v = rng.standard_normal((n, 2)) * 0.002
    variances = {}
    for told in (True, False):
        lqg = tt.LQG(plant)
        x, u, residual = np.zeros(plant.n_states), np.zeros(2), np.empty((n, 2))
        for k in range(n):
            residual[k] = plant.C @ x
            if not dropped[k]:
                u = lqg.step(residual[k] + v[k]).copy()
            elif told:
                u = lqg.predict().copy()
            x = plant.A @ x + plant.B @ u + w[k]
        variances[told] = residual[1000:].var(axis=0)
    optimum = tt.predicted_variance(plant, tt.LQG(plant), include_noise=False)
    # Measured (seed 5): told 1.26 / 1.31 x the no-drop optimum (each drop loses one
    # measurement update), not told 7.6 / 9.7 x; holding the last command instead of
    # predicting gave 2.9 / 4.7 x.
    assert np.all(variances[True] < 0.25 * variances[False])
    assert np.all(variances[True] < 1.45 * optimum)


@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_controllers_survive_pickling_and_copying(how, rng):
    """A pickled (a worker's design) or copied controller steps as the original: its views are rebuilt."""
    import copy
    import pickle

    from ttlqg.paper import three_vibration_case

    plant = three_vibration_case().plant()
    train = tt.simulate(plant, {"open": tt.OpenLoop(2)}, 3000, seed=1)["open"].residuals
    controllers = [
        tt.Integrator(0.3),
        tt.LQG(plant),
        tt.Predictive.from_training(train, 1),
        tt.AdaptivePredictive.from_training(train, 1),
    ]
    measurements = rng.normal(0.0, 0.1, (40, 2))
    for original in controllers:
        for y in measurements[:20]:
            original.step(y)
        twin = pickle.loads(pickle.dumps(original)) if how == "pickle" else copy.deepcopy(original)
        for y in measurements[20:]:
            np.testing.assert_array_equal(twin.step(y), original.step(y), err_msg=original.name)
        np.testing.assert_array_equal(twin.predict(), original.predict(), err_msg=original.name)
