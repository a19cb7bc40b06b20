"""The data-driven predictive controller: the predictor's error in closed loop, as a linear system, on real data."""

from __future__ import annotations

import numpy as np
import pytest
from tests.data_paths import SHARED_DATA

import ttlqg as tt
from ttlqg.tuning.evaluation import replay_experiment


def _open_loop(rng: np.random.Generator, n: int = 40_000) -> np.ndarray:
    """Two coupled-free axes of atmosphere and a vibration, with white measurement noise."""
    fs = 1000.0
    plant = tt.disturbance_model(
        [[tt.ar_component([1.8, -0.81], 0.01), tt.vibration_component(30.0 + 7 * i, 0.01, 0.005, fs)] for i in (0, 1)],
        [0.0, 0.0],
        fs=fs,
    )
    series = tt.simulate(plant.with_delay(1), {"ol": tt.OpenLoop()}, n, seed=int(rng.integers(1 << 30)))["ol"].residuals
    return series + 0.01 * rng.standard_normal(series.shape)


@pytest.mark.parametrize("delay", [1, 2, 3, 1.4, 2.75])
def test_in_closed_loop_the_residual_is_the_predictors_error(rng, delay):
    """y_{k+d} = ol_{k+d} - prediction: two implementations (the loop and the regression) agree to rounding.

    A fractional delay blends two commands into each frame's correction; the predictor is
    then fitted on the blended window, and the loop's residual is still its error.
    """
    data = _open_loop(rng)
    train, test = data[:20_000], data[20_000:]
    controller = tt.Predictive.from_training(train, delay)
    assert controller.predictor.fraction == pytest.approx(delay % 1)
    run = tt.replay(test, {"predictive": controller}, delay)["predictive"]
    errors = controller.predictor.errors(test)  # row i is sample order - 1 + delay + i (one more when fractional)
    start = controller.order + (1 if controller.fraction else 0) - 1 + controller.delay
    np.testing.assert_allclose(run.residuals[start:], errors, atol=1e-12)


@pytest.mark.parametrize("delay", [2, 1.6])
def test_its_state_space_reproduces_its_step_and_predicts_its_variance(rng, delay):
    data = _open_loop(rng)
    controller = tt.Predictive.from_training(data[:20_000] - data[:20_000].mean(axis=0), delay)
    realisation = controller.state_space()
    xi = np.zeros(realisation.Ac.shape[0])
    controller.reset()
    p = controller.predictor
    zero_mean = tt.Predictive(tt.ARPredictor(p.coefficients, np.zeros(2), p.order, p.delay, np.zeros(2), p.fraction))
    for y in rng.standard_normal((200, 2)):
        expected = realisation.Cc @ xi + realisation.Dc @ y
        xi = realisation.Ac @ xi + realisation.Bc @ y
        np.testing.assert_allclose(zero_mean.step(y), expected, atol=1e-10)
    # The analytic variance on a known plant against a long simulation of that plant.
    fs = 1000.0
    plant = tt.disturbance_model([[tt.ar_component([1.6, -0.64], 0.02)]] * 2, [0.01, 0.01], fs=fs).with_delay(delay)
    series = tt.simulate(plant, {"ol": tt.OpenLoop()}, 60_000, seed=3)
    trained = tt.Predictive.from_training(series["ol"].residuals - series["ol"].residuals.mean(axis=0), delay)
    predicted = tt.predicted_variance(plant, trained)
    achieved = tt.simulate(plant, {"p": trained}, 200_000, seed=4)["p"].residuals.var(axis=0)
    np.testing.assert_allclose(achieved, predicted, rtol=0.02)  # ~0.5% standard error at 200 000 frames


@pytest.mark.parametrize("delay", [1, 1.5])
def test_a_dropped_frame_is_a_measured_residual_of_zero_and_the_step_allocates_nothing(rng, delay):
    import tracemalloc

    data = _open_loop(rng, 10_000)
    first, second = (tt.Predictive.from_training(data, delay) for _ in range(2))
    for k, y in enumerate(rng.standard_normal((100, 2)) * 0.01):
        if k % 7 == 3:
            np.testing.assert_array_equal(first.predict(), second.step(np.zeros(2)))
        else:
            np.testing.assert_array_equal(first.step(y), second.step(y))
    y = np.ones(2) * 0.01
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for k in range(2000):
        first.step(y) if k % 3 else first.predict()
    grown = sum(stat.size_diff for stat in tracemalloc.take_snapshot().compare_to(before, "filename"))
    tracemalloc.stop()
    assert grown < 4096, grown
    assert isinstance(first, tt.Controller)


def _loop(pol, delay, first, second=None, switch_at=-1, frames=None):
    """Close a loop on ``pol`` by hand (``y_k = pol_k + c_k``, the correction blended for a fractional delay).

    ``first`` runs until ``switch_at``, where ``second`` takes over with ``start_from`` from
    the last ``frames`` frames (all of them if None) and then steps.
    """
    whole, fraction = int(delay), delay - int(delay)
    n, m = pol.shape
    y, u = np.zeros((n, m)), np.zeros((n, m))

    def command(k):
        return u[k] if k >= 0 else np.zeros(m)

    for k in range(n):
        y[k] = pol[k] + (1 - fraction) * command(k - whole) + fraction * command(k - whole - 1)
        if k == switch_at:
            previous = np.vstack([np.zeros((1, m)), u[:k]])  # row j: u_{j-1}
            start = 0 if frames is None else k + 1 - frames
            u[k] = second.start_from(y[start : k + 1], previous[start : k + 1])
        else:
            u[k] = (second if 0 <= switch_at < k else first).step(y[k])
    return y, u


@pytest.mark.parametrize("delay", [1, 2, 1.4])
def test_start_from_takes_over_with_the_state_of_one_that_ran_all_along(rng, delay):
    """After a switch from an integrator, the predictive controller commands what one that ran from frame 0 does.

    Its state is a finite history, so the commands agree to rounding from the switch on,
    with exactly :meth:`settling_frames` frames given; with fewer, they do not.
    """
    data = _open_loop(rng, 5000)
    pol = data[2000:]
    reference = tt.Predictive.from_training(data[:2000], delay, orders=(8, 16))
    _, expected = _loop(pol, delay, reference)
    trained = tt.Predictive.from_training(data[:2000], delay, orders=(8, 16))
    frames = trained.settling_frames()
    assert frames == trained.order + int(np.ceil(delay))
    switch_at = 1500
    _, commands = _loop(pol, delay, tt.Integrator(0.3, n_inputs=2), trained, switch_at, frames)
    scale = np.abs(expected).max()
    np.testing.assert_allclose(commands[switch_at:], expected[switch_at:], rtol=0, atol=1e-12 * scale)
    assert np.abs(commands[switch_at - 1] - expected[switch_at - 1]).max() > 1e-3 * scale  # it was another's loop
    short = tt.Predictive.from_training(data[:2000], delay, orders=(8, 16))
    _, cut = _loop(pol, delay, tt.Integrator(0.3, n_inputs=2), short, switch_at, frames - 2)
    assert np.abs(cut[switch_at] - expected[switch_at]).max() > 1e-6 * scale


def test_start_from_bridges_a_dropped_frame_and_refuses_what_it_cannot_use(rng):
    data = _open_loop(rng, 3000)
    controller = tt.Predictive.from_training(data[:2000], 2, orders=(8,))
    y, u = data[2000:2100], np.zeros((100, 2))
    gap = y.copy()
    gap[95] = np.nan
    held = y.copy()
    held[95] = y[94]  # the sample before it again (the commands are zero: the samples are the measurements)
    np.testing.assert_array_equal(controller.start_from(gap, u).copy(), controller.start_from(held, u).copy())
    with pytest.raises(tt.ParameterError, match="measured frame"):
        controller.start_from(np.vstack([y, np.full((1, 2), np.nan)]), np.zeros((101, 2)))
    with pytest.raises(tt.ShapeError, match="previous_commands"):
        controller.start_from(y, np.zeros((99, 2)))
    with pytest.raises(tt.ParameterError, match="more than 1 frames"):
        controller.start_from(y[:1], u[:1])


def test_self_tuning_hands_the_loop_to_a_predictive_controller_bumplessly(rng):
    """SelfTuning.switch takes a Predictive: from the switch on, the loop is the one it would have run all along."""
    from tests.switching import Forcing

    data = _open_loop(rng, 5000)
    pol = data[2000:]
    delay = 2
    expected = tt.replay(pol, {"p": tt.Predictive.from_training(data[:2000], delay, orders=(16,))}, delay)["p"]
    tuning = tt.SelfTuning(1000.0, delay, initial=tt.Integrator(0.3), interval=np.inf)
    new = tt.Predictive.from_training(data[:2000], delay, orders=(16,))
    run = tt.replay(pol, {"f": Forcing(tuning, new, 1500, warm=True)}, delay)["f"]
    assert tuning.events[-1].accepted and tuning.controller is new
    scale = np.abs(expected.commands).max()
    np.testing.assert_allclose(run.commands[1500:], expected.commands[1500:], rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(run.residuals[1500 + delay :], expected.residuals[1500 + delay :], atol=1e-12 * scale)


def test_the_predictor_is_chosen_on_held_back_data_and_misuse_is_refused(rng):
    data = _open_loop(rng, 20_000)
    predictor = tt.fit_ridge_predictor(data, 1)
    assert predictor.order in tt.prediction.RIDGE_ORDERS
    # The held-back error it reports is what the chosen pair made on the last quarter.
    assert np.all(predictor.training_variance > 0)
    with pytest.raises(tt.ParameterError, match=r"delay must be >= 1 frame"):
        tt.Predictive.from_training(data, 0.5)
    with pytest.raises(tt.ParameterError, match="ARPredictor"):
        tt.Predictive("not a predictor")
    with pytest.raises(tt.ShapeError, match="at least"):
        tt.fit_ridge_predictor(data[:50], 1)


REAL = [
    ("keck_n0088_pseudo_open_loop.npy", 1000.0),
    ("seal_lab_openloop_tt_13_07_2021_12.npy", 100.0),
    ("seal_lab_openloop_tt_13_07_2021_14.npy", 100.0),
    ("seal_lab_openloop_tt_14_07_2021_16.npy", 100.0),
]


@pytest.mark.parametrize(("name", "fs"), REAL, ids=[name.split(".")[0] for name, _ in REAL])
def test_on_real_telemetry_the_predictive_controller_is_within_three_percent_of_the_floor(name, fs):
    path = SHARED_DATA / name
    if not path.exists():
        pytest.skip(f"real telemetry {path} not found (the project's shared/ folder beside the checkout)")
    data = tt.read_telemetry(path)
    for delay in (1, 2):
        result = replay_experiment(data, fs, delay).scores
        ratio = np.array(result["ratio_to_floor"]["predictive"])
        assert np.all(ratio <= 1.03), (name, delay, ratio)


def _with_vibration(frequency: float, n: int, seed: int) -> np.ndarray:
    fs = 1000.0
    plant = tt.disturbance_model(
        [[tt.ar_component([1.8, -0.81], 0.01), tt.vibration_component(frequency, 0.002, 0.01, fs)]] * 2,
        [0.0, 0.0],
        fs=fs,
    )
    series = tt.simulate(plant.with_delay(1), {"ol": tt.OpenLoop()}, n, seed=seed)["ol"].residuals
    return series + 0.005 * np.random.default_rng(seed).standard_normal(series.shape)


def test_the_adaptive_predictor_follows_a_vibration_that_moves():
    """Trained at 30 Hz; the vibration moves to 37 Hz: the RLS predictor follows, the fixed one cannot."""
    base = tt.fit_ridge_predictor(_with_vibration(30.0, 20_000, 1), 1)
    test = np.vstack([_with_vibration(30.0, 10_000, 2), _with_vibration(37.0, 30_000, 3)])
    controllers = {
        "fixed": tt.Predictive(base),
        "adaptive": tt.AdaptivePredictive(base),
        "frozen": tt.AdaptivePredictive(base, initial_gain=0.0),
    }
    runs = tt.replay(test, controllers, 1)
    before = {name: run.residuals[2_000:10_000].var(axis=0) for name, run in runs.items()}
    after = {name: run.residuals[-10_000:].var(axis=0) for name, run in runs.items()}
    assert np.all(before["adaptive"] <= 1.05 * before["fixed"])  # adapting costs little where nothing moves
    assert np.all(after["adaptive"] <= 0.5 * after["fixed"])  # and wins where it does (measured 0.29x)
    np.testing.assert_array_equal(runs["frozen"].residuals, runs["fixed"].residuals)  # no gain: the fixed loop


def test_the_adaptive_step_allocates_nothing_and_a_dropped_frame_teaches_nothing(rng):
    import tracemalloc

    controller = tt.AdaptivePredictive(tt.fit_ridge_predictor(_with_vibration(30.0, 10_000, 4), 2))
    for y in rng.standard_normal((50, 2)) * 0.01:
        controller.step(y)
    learned = controller.coefficients
    controller.predict()
    np.testing.assert_array_equal(controller.coefficients, learned)
    # In closed loop (y_k = ol_k + u_{k-2}), as it runs: fed an input that ignores its commands,
    # a predictive controller's own reconstruction z = y - u has no plant to steady it.
    open_loop = _with_vibration(30.0, 2_000, 5)
    applied, y = np.zeros((2, 2)), np.zeros(2)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for k in range(2000):
        np.add(open_loop[k], applied[k % 2], out=y)
        applied[k % 2] = controller.step(y) if k % 3 else controller.predict()
    grown = sum(stat.size_diff for stat in tracemalloc.take_snapshot().compare_to(before, "filename"))
    tracemalloc.stop()
    assert grown < 4096, grown
    controller.reset()
    np.testing.assert_array_equal(controller.coefficients, controller.predictor.coefficients)
    with pytest.raises(tt.ParameterError, match="forgetting"):
        tt.AdaptivePredictive(controller.predictor, forgetting=1.5)


def test_the_adaptive_predictor_with_a_fractional_delay(rng):
    """Without learning it is the batch controller; learning, its residual stays the blended regression's size."""
    data = _open_loop(rng)
    train, test = data[:20_000], data[20_000:]
    fixed = tt.Predictive.from_training(train, 1.5)
    frozen = tt.AdaptivePredictive(fixed.predictor, initial_gain=0.0)
    runs = tt.replay(test, {"fixed": fixed, "frozen": frozen}, 1.5)
    np.testing.assert_allclose(runs["frozen"].residuals, runs["fixed"].residuals, atol=1e-12)
    learning = tt.AdaptivePredictive(fixed.predictor)
    adapted = tt.replay(test, {"adaptive": learning}, 1.5)["adaptive"].residuals[100:]
    assert np.var(adapted, axis=0).sum() <= 1.05 * np.var(runs["fixed"].residuals[100:], axis=0).sum()
    with pytest.raises(tt.ParameterError, match="whole-frame delay"):
        from ttlqg.controller_file import controller_document

        controller_document(fixed, delay=1, fs=1000.0)
