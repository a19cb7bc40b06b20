"""Simulation against prediction: optimality, Parseval, rejection transfer, replay, floor."""

from __future__ import annotations

import numpy as np
import pytest
from tests.conftest import random_disturbance

import ttlqg as tt
from ttlqg.paper import three_vibration_case

N_LONG = 200_000


def batch_standard_error(squares: np.ndarray, n_batches: int = 50) -> np.ndarray:
    """Standard error of the mean of correlated samples, by batch means (per column)."""
    batches = squares[: len(squares) // n_batches * n_batches].reshape(n_batches, -1, squares.shape[1])
    return batches.mean(axis=1).std(axis=0, ddof=1) / np.sqrt(n_batches)


@pytest.fixture(scope="module")
def vibration_model() -> tt.StateSpace:
    return three_vibration_case().disturbance()


@pytest.mark.slow
@pytest.mark.parametrize("delay", [1, 2, 3])
def test_simulated_variance_matches_prediction(vibration_model, delay):
    """LQG within 3% of predicted over 200 000 frames; the integrator within 3 standard errors."""
    plant = vibration_model.with_delay(delay)
    lqg = tt.LQG(plant)
    integrator, predicted_integrator = tt.best_integrator(plant, np.linspace(0.05, 1.5, 30))
    results = tt.simulate(plant, {"lqg": lqg, "integrator": integrator}, N_LONG, seed=delay)
    predicted_lqg = tt.predicted_variance(plant, lqg)
    np.testing.assert_allclose(results["lqg"].variance, predicted_lqg, rtol=0.03)
    squares = results["integrator"].residuals ** 2
    error = batch_standard_error(squares)
    difference = np.abs(results["integrator"].variance - predicted_integrator)
    assert np.all(difference <= 3 * error), (difference, error)
    assert np.all(error <= 0.1 * predicted_integrator)  # three of them still say something
    assert np.all(predicted_lqg <= predicted_integrator)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("delay", [1, 2])
def test_lqg_beats_every_integrator(seed, delay):
    plant = random_disturbance(np.random.default_rng(100 + seed)).with_delay(delay)
    _, best = tt.best_integrator(plant)
    lqg = tt.predicted_variance(plant, tt.LQG(plant))
    assert lqg.sum() <= best.sum() * (1 + 1e-9)
    # Each axis too: the axes are independent, so LQG is optimal on each.
    assert np.all(lqg <= best * (1 + 1e-9))


def test_a_marginally_stable_loop_has_no_variance():
    """Integrator of gain 1 at two frames of delay: z^2 - z + 1, poles at exp(+-i pi/3), on the unit circle."""
    plant = random_disturbance(np.random.default_rng(103)).with_delay(2)
    loop = tt.closed_loop(plant, tt.Integrator(1.0))
    assert loop.spectral_radius == pytest.approx(1.0, abs=1e-12)
    with pytest.raises(tt.UnstableClosedLoopError, match=r"marginally stable|unstable"):
        tt.predicted_variance(plant, tt.Integrator(1.0))
    # A scan over a grid holding that gain skips it, as any unstable candidate.
    chosen, _ = tt.best_integrator(plant, gains=[0.5, 1.0])
    np.testing.assert_array_equal(chosen.gain, 0.5)


@pytest.mark.parametrize("delay", [1, 2])
def test_lqg_reaches_the_prediction_floor(vibration_model, delay):
    plant = vibration_model.with_delay(delay)
    open_loop = tt.simulate(plant, {"ol": tt.OpenLoop()}, 100_000, seed=7)["ol"].residuals
    floor = tt.prediction_floor(open_loop, delay, order=40)
    np.testing.assert_allclose(floor, tt.predicted_variance(plant, tt.LQG(plant)), rtol=0.03)


def test_closed_loop_psd_obeys_parseval(vibration_model):
    plant = vibration_model.with_delay(1)
    fs = plant.fs
    freqs = np.linspace(0.0, fs / 2, 400_001)
    for controller in (tt.LQG(plant), tt.Integrator(0.5)):
        psd = tt.closed_loop_psd(plant, controller, freqs)
        integral = np.trapezoid(psd, freqs, axis=0)
        np.testing.assert_allclose(integral, tt.predicted_variance(plant, controller), rtol=1e-3)
    integral = np.trapezoid(tt.statespace_psd(plant, freqs), freqs, axis=0)
    np.testing.assert_allclose(integral, vibration_model.output_variance(), rtol=1e-3)


def test_rejection_transfer_equals_sensitivity_from_python_control():
    control = pytest.importorskip("control")
    fs = 1000.0
    model = tt.disturbance_model(
        [[tt.ar_component([1.6, -0.7], 0.1), tt.vibration_component(60.0, 0.01, 0.05, fs)]], [0.05], fs=fs
    )
    plant = model.with_delay(2)
    freqs = np.geomspace(0.5, 499.0, 300)
    for controller in (tt.LQG(plant), tt.Integrator(0.3, n_inputs=1)):
        realisation = controller.state_space()
        k_sys = control.ss(realisation.Ac, realisation.Bc, realisation.Cc, realisation.Dc, 1 / fs)
        p_sys = control.ss(plant.A, plant.B, plant.C, plant.D, 1 / fs)
        omega = 2 * np.pi * freqs
        p_resp = p_sys.frequency_response(omega).complex.reshape(-1)
        k_resp = k_sys.frequency_response(omega).complex.reshape(-1)
        sensitivity = np.abs(1 / (1 - p_resp * k_resp)) ** 2
        np.testing.assert_allclose(tt.rejection_transfer(plant, controller, freqs)[:, 0], sensitivity, rtol=1e-8)


def test_empirical_rejection_matches_analytic(vibration_model):
    plant = vibration_model.with_delay(1)
    lqg = tt.LQG(plant)
    runs = tt.simulate(plant, {"ol": tt.OpenLoop(), "lqg": lqg}, 100_000, seed=3)
    freqs, empirical = tt.empirical_rejection_transfer(runs["lqg"].residuals, runs["ol"].residuals, plant.fs)
    analytic = tt.rejection_transfer(plant, lqg, freqs)
    band = freqs > 2.0  # the lowest bins hold the Welch window's DC leakage
    difference_db = np.abs(10 * np.log10(empirical[band] / analytic[band]))
    assert np.median(difference_db) < 0.2 and np.percentile(difference_db, 99) < 1.0


@pytest.mark.parametrize("delay", [2, 1.3])
def test_replay_equals_simulation_on_the_same_noise(vibration_model, delay):
    """Closing the loop on a recorded open-loop series is the same as simulating the plant."""
    plant = vibration_model.with_delay(delay)
    runs = tt.simulate(plant, {"ol": tt.OpenLoop(), "lqg": tt.LQG(plant)}, 5000, seed=11)
    replayed = tt.replay(runs["ol"].residuals, {"lqg": tt.LQG(plant)}, delay)
    np.testing.assert_allclose(replayed["lqg"].residuals, runs["lqg"].residuals, atol=1e-12)
    np.testing.assert_allclose(replayed["lqg"].commands, runs["lqg"].commands, atol=1e-12)


def test_replay_adds_the_same_noise_for_every_controller():
    open_loop = np.zeros((1000, 2))
    runs = tt.replay(open_loop, {"a": tt.OpenLoop(), "b": tt.OpenLoop()}, 1, noise_sigma=[0.1, 0.2], seed=5)
    np.testing.assert_array_equal(runs["a"].residuals, runs["b"].residuals)
    np.testing.assert_allclose(runs["a"].rms, [0.1, 0.2], rtol=0.1)


def test_simulation_is_paired_and_seeded(vibration_model):
    plant = vibration_model.with_delay(1)
    first = tt.simulate(plant, {"a": tt.OpenLoop(), "b": tt.Integrator(0.4)}, 2000, seed=1)
    again = tt.simulate(plant, {"a": tt.OpenLoop()}, 2000, seed=1)
    np.testing.assert_array_equal(first["a"].residuals, again["a"].residuals)
    # The measurement noise is the same draw for both controllers.
    np.testing.assert_allclose(
        first["a"].residuals - first["a"].noiseless_residuals,
        first["b"].residuals - first["b"].noiseless_residuals,
        atol=1e-14,
    )
    assert first["b"].commands.shape == (2000, 2)


def test_unstable_loop_is_a_clear_error(vibration_model):
    plant = vibration_model.with_delay(1)
    with pytest.raises(tt.UnstableClosedLoopError, match="spectral radius"):
        tt.predicted_variance(plant, tt.Integrator(2.5))


def test_closing_a_loop_on_an_undelayed_model_says_to_add_a_delay(vibration_model):
    with pytest.raises(tt.NotCausalError, match=r"with_delay\(d\) with d >= 1"):
        tt.simulate(vibration_model, {"lqg": tt.LQG(vibration_model)}, 10)
    with pytest.raises(tt.NotCausalError):
        tt.predicted_variance(vibration_model, tt.Integrator(0.1))


def test_mismatched_controller_is_a_shape_error(vibration_model):
    with pytest.raises(tt.ShapeError, match="must take 2 measurement"):
        tt.simulate(vibration_model.with_delay(1), {"x": tt.Integrator(0.1, n_inputs=3)}, 10)
    with pytest.raises(tt.ShapeError, match="match open_loop"):
        tt.replay(np.zeros((100, 2)), {"x": tt.OpenLoop(1)}, 1)


def test_bad_simulation_arguments(vibration_model):
    plant = vibration_model.with_delay(1)
    with pytest.raises(tt.ParameterError, match="n_steps must be an integer"):
        tt.simulate(plant, {"ol": tt.OpenLoop()}, 0)
    with pytest.raises(tt.ParameterError, match="non-empty mapping"):
        tt.simulate(plant, {}, 10)
    with pytest.raises(tt.ParameterError, match="delay must be > 0"):
        tt.replay(np.zeros((100, 2)), {"ol": tt.OpenLoop()}, 0)
    with pytest.raises(tt.ParameterError, match="delay must be >= 1 frame"):
        tt.replay(np.zeros((100, 2)), {"ol": tt.OpenLoop()}, 0.5)
    with pytest.raises(tt.NonFiniteError, match="open_loop must be finite"):
        tt.replay(np.full((100, 2), np.nan), {"ol": tt.OpenLoop()}, 1)
    with pytest.raises(tt.ShapeError, match="at least"):
        tt.prediction_floor(np.zeros((50, 2)), 1)


def test_best_integrator_per_axis_is_each_axis_minimum():
    fs = 100.0
    slow = [tt.ar_component([1.8, -0.81], 0.01)]
    fast = [tt.ar_component([1.8, -0.81], 0.001), tt.vibration_component(25.0, 0.02, 0.02, fs)]
    plant = tt.disturbance_model([slow, fast], noise_sigma=[0.002, 0.01], fs=fs).with_delay(1)
    grid = np.linspace(0.02, 1.5, 75)
    _, common_variance = tt.best_integrator(plant, grid)
    separate, variance = tt.best_integrator(plant, grid, per_axis=True)
    assert separate.gain[0] > 1.0 > 0.1 > separate.gain[1]  # a slow axis and a vibration-and-noise one
    for axis in range(2):
        on_grid = [tt.predicted_variance(plant, tt.Integrator(g))[axis] for g in grid]
        assert variance[axis] == pytest.approx(min(on_grid), rel=1e-9)
    assert np.all(variance <= common_variance * (1 + 1e-12)) and variance.sum() < 0.9 * common_variance.sum()


def test_best_integrator_gain_margin_caps_the_gain():
    fs = 100.0
    axes = [[tt.ar_component([1.8, -0.81], 0.01), tt.vibration_component(9.0, 0.02, 0.01, fs)]] * 2
    plant = tt.disturbance_model(axes, noise_sigma=[1e-4, 1e-4], fs=fs).with_delay(1)
    grid = np.linspace(0.01, 1.99, 100)
    free, free_variance = tt.best_integrator(plant, grid)
    robust, variance = tt.best_integrator(plant, grid, gain_margin=2.0)
    assert free.gain[0] > 1.0  # low noise: the lowest variance sits near the stability limit (g < 2)
    assert robust.gain[0] <= 1.99 / 2 and np.all(variance >= free_variance)
    with pytest.raises(tt.ParameterError, match="gain_margin must be >= 1"):
        tt.best_integrator(plant, grid, gain_margin=0.5)


def test_variance_standard_error_of_an_ar1_is_its_closed_form():
    phi, sigma, n = 0.9, 0.3, 5000
    plant = tt.disturbance_model([[tt.ar_component([phi], sigma)]], noise_sigma=[0.0], fs=100.0).with_delay(1)
    got = tt.variance_standard_error(plant, tt.OpenLoop(1), n)
    # sum_tau R(tau)^2 for R(tau) = s2 phi^|tau| with s2 = sigma^2 / (1 - phi^2)
    s2 = sigma**2 / (1 - phi**2)
    expected = np.sqrt(2 / n * s2**2 * (1 + phi**2) / (1 - phi**2))
    assert got[0] == pytest.approx(expected, rel=1e-3)


def test_variance_standard_error_matches_repeated_runs():
    """The spread of the mean square over many short closed-loop runs is the predicted standard error."""
    fs = 100.0
    axes = [[tt.ar_component([1.8, -0.81], 0.002), tt.vibration_component(9.0, 0.03, 0.003, fs)]]
    plant = tt.disturbance_model(axes, noise_sigma=[0.002], fs=fs).with_delay(1)
    integrator = tt.Integrator(0.5, n_inputs=1)
    n, repeats = 1000, 300
    squares = [
        np.mean(tt.simulate(plant, {"i": integrator}, n, seed=seed)["i"].residuals ** 2) for seed in range(repeats)
    ]
    predicted = tt.variance_standard_error(plant, integrator, n)[0]
    # the sample standard deviation of 300 draws is itself known to about 4% (1/sqrt(2 * 300))
    assert np.std(squares, ddof=1) == pytest.approx(predicted, rel=0.15)
    assert np.mean(squares) == pytest.approx(tt.predicted_variance(plant, integrator)[0], rel=0.03)


def test_figures_leave_the_users_backend_alone(tmp_path):
    """Drawing and writing a figure neither sets a backend nor imports pyplot (a notebook's stays)."""
    import subprocess
    import sys

    script = (
        "import sys, matplotlib; matplotlib.use('svg'); import numpy as np, ttlqg as tt; from ttlqg import plots;"
        "plant = tt.disturbance_model([[tt.ar_component([0.9], 0.1)]], [0.05], fs=100.0).with_delay(1);"
        "runs = tt.simulate(plant, {'int': tt.Integrator(0.3, n_inputs=1)}, 2000, seed=1);"
        "figure = plots.plot_time_series(runs, 100.0);"
        f"figure.savefig({str(tmp_path / 'f.png')!r});"
        "print(matplotlib.get_backend(), 'matplotlib.pyplot' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["svg", "False"]
    assert (tmp_path / "f.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_controller_has_one_colour_in_every_figure():
    """The rejection figure skips the open loop; a colour by position shifted every controller's (issue 47)."""
    from ttlqg import plots

    fs = 100.0
    plant = tt.disturbance_model([[tt.ar_component([0.9], 0.1)]], [0.05], fs=fs).with_delay(1)
    runs = tt.simulate(plant, {"openloop": tt.OpenLoop(1), "integrator": tt.Integrator(0.3, n_inputs=1),
                               "lqg": tt.LQG(plant)}, 2000, seed=1)  # fmt: skip
    figures = [
        plots.plot_rejection(runs, "openloop", fs),
        plots.plot_psds(runs, fs, units="rad"),
        plots.plot_time_series(runs, fs),
    ]
    seen: dict[str, set[str]] = {}
    for figure in figures:
        for axis in figure.axes:
            for line in axis.get_lines():
                name = line.get_label().split(" (rms")[0]
                if name in runs:
                    seen.setdefault(name, set()).add(line.get_color())
    assert set(seen) == set(runs)
    for name, colours in seen.items():
        assert colours == {plots.controller_colour(name)}, name
    assert len({plots.controller_colour(name) for name in runs}) == len(runs)
    assert plots.controller_colour("LQG (timed)") == plots.controller_colour("lqg")
    assert "rad$^2$/Hz" in figures[1].axes[0].get_ylabel()
