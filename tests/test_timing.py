"""The real frame times: the timing-aware LQG, the timed plant, and the loop's variance along a timing.

Invariants: on a regular grid the timing-aware LQG is the fixed-rate LQG (to rounding) and
the analytic variance along the timing is the steady-state prediction; the fast per-interval
discretisation is Van Loan's; the tabulated gains are the exact ones between grid points;
the optimal (exact, law-averaged) controller is never beaten by the others, analytically;
and the analytic variance is what a Monte Carlo run of the same loop measures, within its
sampling error. Performance figures (how much jitter costs the fixed-rate LQG) are in
``benchmarks/bench_timing.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

import ttlqg as tt

FS = 1000.0


def _model(sampling: str = "exposure") -> tt.DisturbanceModel:
    tip = tt.AxisModel(
        tt.Atmosphere((1.75, -0.7525), 0.004),
        (tt.Vibration(18.0, 0.02, 0.002), tt.Vibration(150.0, 0.01, 0.002)),
        0.01,
        name="tip",
    )
    tilt = tt.AxisModel(tt.Atmosphere((1.7, -0.72), 0.004), (tt.Vibration(27.0, 0.015, 0.002),), 0.01, name="tilt")
    return tt.DisturbanceModel((tip, tilt), fs=FS, sampling=sampling)


@pytest.mark.parametrize("sampling", ["exposure", "point"])
def test_the_timed_plant_is_van_loans_discretisation_at_every_interval(sampling):
    model = _model(sampling)
    plant = tt.TimedPlant(model, 1)
    continuous = model.continuous()
    for dt in (0.3e-3, 1e-3, 1.7e-3, 6e-3):
        A, W, V = plant.matrices(dt)
        reference = continuous.discretise(dt)
        np.testing.assert_allclose(A, reference.A, atol=1e-10)
        np.testing.assert_allclose(W, reference.W, atol=1e-10 * np.max(np.abs(reference.W)))
        np.testing.assert_allclose(V, reference.V)
        np.testing.assert_allclose(plant.C, reference.C)


@pytest.mark.parametrize("delay", [1, 2])
def test_on_a_regular_grid_it_is_the_fixed_rate_lqg(delay):
    model = _model()
    plant = tt.TimedPlant(model, delay)
    fixed = tt.LQG.from_model(model, delay)
    timed = tt.TimingAwareLQG(plant)
    regular = tt.FrameTiming.regular(1500, FS)
    runs = tt.simulate(plant, {"fixed": fixed, "timed": timed}, 1500, seed=3, timing=regular)
    scale = np.max(np.abs(runs["fixed"].commands))
    np.testing.assert_allclose(runs["timed"].commands, runs["fixed"].commands, atol=1e-9 * scale)
    predicted = tt.predicted_variance(model.to_statespace(delay), fixed)
    along = tt.timed_variance(plant, {"fixed": fixed, "timed": timed}, regular)
    np.testing.assert_allclose(along["fixed"], predicted, rtol=1e-8)
    np.testing.assert_allclose(along["timed"], predicted, rtol=1e-8)


def test_the_gain_table_is_the_exact_gain_between_its_points():
    timed = tt.TimingAwareLQG(tt.TimedPlant(_model(), 1))
    scale = np.max(np.abs(timed._update_table))
    for dt in np.random.default_rng(0).uniform(0.2e-3, 3.5e-3, 12):
        interpolated, _ = timed.frame_map(dt, True)
        exact, _ = timed._fused(dt)
        assert np.max(np.abs(interpolated - exact)) < 1e-4 * scale


def test_a_step_off_the_table_is_computed_exactly_and_a_drop_is_a_time_update():
    plant = tt.TimedPlant(_model(), 1)
    timed = tt.TimingAwareLQG(plant)
    y = np.array([0.01, -0.02])
    timed.step_timed(y, 1e-3)
    x = timed._buffers[timed._phase][: timed._n].copy()
    u = np.array(timed.predict_timed(9e-3))  # a 9 ms stall: off the 4-period table
    A, _, _ = plant.matrices(9e-3)
    moved = timed._buffers[timed._phase][: timed._n]
    np.testing.assert_allclose(moved, A @ x, atol=1e-12)
    np.testing.assert_allclose(u, timed._ahead @ (A @ x), atol=1e-12)
    assert round(9e-3, 9) in timed._extra


def test_the_optimal_timed_controller_is_never_beaten_and_the_fixed_rate_one_pays_for_jitter():
    model = _model()
    plant = tt.TimedPlant(model, 1)
    timing = tt.FrameTiming.jittered(1200, FS, 0.2, drop_rate=0.02, seed=4)
    controllers = {
        "best": tt.TimingAwareLQG(plant, gains="exact", interval_law=timing.intervals),
        "table": tt.TimingAwareLQG(plant, interval_law=timing.intervals),
        "nominal": tt.TimingAwareLQG(plant),
        "fixed": tt.LQG.from_model(model, 1),
    }
    variance = {name: v.sum() for name, v in tt.timed_variance(plant, controllers, timing).items()}
    for name in ("table", "nominal", "fixed"):
        assert variance["best"] <= variance[name] * (1 + 1e-9), name
    assert variance["table"] < 1.01 * variance["best"]
    assert variance["fixed"] > 1.05 * variance["best"]  # a line at 150 Hz and 20% jitter


def test_the_analytic_variance_is_what_a_monte_carlo_run_measures():
    model = _model()
    plant = tt.TimedPlant(model, 1)
    timing = tt.FrameTiming.jittered(4000, FS, 0.1, drop_rate=0.01, seed=6)
    best = tt.TimingAwareLQG(plant, gains="exact", interval_law=timing.intervals)
    analytic = tt.timed_variance(plant, best, timing)
    run = tt.simulate_timed(plant, {"best": best}, timing, seed=7)["best"]
    squares = run.residuals[200:] ** 2
    batches = squares[: squares.shape[0] // 200 * 200].reshape(-1, 200, 2).mean(axis=1)
    error = batches.std(axis=0, ddof=1) / np.sqrt(batches.shape[0])  # the optimal residual is near white
    assert np.all(np.abs(squares.mean(axis=0) - analytic) < 4 * error)


def test_frame_timing_from_timestamps_and_its_refusals():
    starts = np.array([0, 1_000_000, 2_100_000, 2_900_000], dtype=np.int64)
    timing = tt.FrameTiming.from_timestamps(starts, FS, dropped=[False, False, True, False])
    np.testing.assert_allclose(timing.intervals, [1e-3, 1e-3, 1.1e-3, 0.8e-3])
    assert timing.dropped.tolist() == [False, False, True, False]
    with pytest.raises(tt.ParameterError, match="exposure_start_ns must increase strictly"):
        tt.FrameTiming.from_timestamps(starts[::-1], FS)
    with pytest.raises(tt.ParameterError, match="intervals must be a non-empty array of positive seconds"):
        tt.FrameTiming(np.array([1e-3, -1e-3]), np.zeros(2, dtype=bool), 1e-3)
    with pytest.raises(tt.ShapeError, match=r"dropped must have shape \(2,\)"):
        tt.FrameTiming(np.array([1e-3, 1e-3]), np.zeros(3, dtype=bool), 1e-3)
    with pytest.raises(tt.ParameterError, match=r"drop_rate must be in \[0, 1\)"):
        tt.FrameTiming.jittered(10, FS, 0.1, drop_rate=1.5)
    drawn = tt.FrameTiming.resampled([1e-3, 1.2e-3, 5e-3], 50, FS, seed=1)
    assert set(np.round(drawn.intervals[1:], 6)) <= {1e-3, 1.2e-3, 5e-3}


def test_what_a_timed_loop_refuses():
    model = _model()
    plant = tt.TimedPlant(model, 1)
    timing = tt.FrameTiming.regular(300, FS)
    with pytest.raises(tt.ParameterError, match="gains must be 'table' or 'exact', got 'fast'"):
        tt.TimingAwareLQG(plant, gains="fast")
    with pytest.raises(tt.ParameterError, match="delay must be"):
        tt.TimedPlant(model, 0)
    with pytest.raises(tt.ParameterError, match=r"a timing needs a ttlqg\.TimedPlant"):
        tt.simulate(model.to_statespace(1), {"lqg": tt.LQG.from_model(model, 1)}, 300, timing=timing)
    with pytest.raises(tt.ParameterError, match="n_steps=200 must equal the timing's 300 frames"):
        tt.simulate(plant, {"lqg": tt.LQG.from_model(model, 1)}, 200, timing=timing)
    with pytest.raises(tt.ParameterError, match="controller must be a TimingAwareLQG or an LQG"):
        tt.timed_variance(plant, tt.Integrator(0.3, n_inputs=2), timing)
    with pytest.raises(tt.ParameterError, match="noise must be one of"):
        tt.TimedPlant(model, 1, noise="shot")


def test_ttlqg_run_with_measured_frame_times_closes_the_loop_with_the_timed_lqg(tmp_path, small_bench_json):
    from click.testing import CliRunner

    import ttlqg.realtime as rt
    from ttlqg.cli import cli

    axis = tt.AxisModel(tt.Atmosphere((0.95,), 0.002), (tt.Vibration(9.0, 0.02, 0.001),), 0.002)
    made = tt.DisturbanceModel((axis, axis), fs=50.0).save(tmp_path / "model.json")  # the bench's rate
    arguments = ["run", "--controller", "lqg", "--model", str(made), "--frame-times", "measured"]
    arguments += ["--duration", "1", "--config", small_bench_json, "--offline", "-o", str(tmp_path / "run.h5")]
    result = CliRunner().invoke(cli, arguments)
    assert result.exit_code == 0, result.output
    loaded = rt.ExperimentResult.load(tmp_path / "run.h5")
    assert loaded.metadata["controller"]["name"] == "LQG (timed)"
    assert loaded.reason == "completed" and np.all(np.isfinite(loaded.residuals))
    # Offline the frames are on the grid: the same loop as the fixed-rate LQG's, command for command.
    nominal = [a if a != "measured" else "nominal" for a in arguments[:-1]] + [str(tmp_path / "fixed.h5")]
    assert CliRunner().invoke(cli, nominal).exit_code == 0
    fixed = rt.ExperimentResult.load(tmp_path / "fixed.h5")
    scale = np.max(np.abs(fixed.arrays["command"]))
    np.testing.assert_allclose(loaded.arrays["command"], fixed.arrays["command"], atol=1e-6 * scale)
    refused = CliRunner().invoke(cli, ["run", "--controller", "integrator", "--frame-times", "measured",
                                       "--duration", "1", "--config", small_bench_json, "--offline"])  # fmt: skip
    assert refused.exit_code == 2 and refused.output.startswith("error: measured frame times are for an LQG")


class _Recording(tt.TimingAwareLQG):
    """The timed LQG, recording the intervals the loop gives it."""

    def __init__(self, plant):
        super().__init__(plant)
        self.intervals = []

    def reset(self):
        super().reset()
        self.intervals = []

    def step_timed(self, y, dt):
        self.intervals.append(("measured", dt))
        return super().step_timed(y, dt)

    def predict_timed(self, dt):
        self.intervals.append(("dropped", dt))
        return super().predict_timed(dt)


def test_in_real_time_the_loop_gives_the_timed_lqg_each_frames_measured_interval():
    import ttlqg.realtime as rt
    from ttlqg.optics import BenchConfig
    from ttlqg.optics.budget import BenchTooSlowError

    config = BenchConfig(seed=12, pupil_pixels=24, detector_pixels=128, frame_rate=50.0, exposure=0.01,
                         readout_time=0.005)  # fmt: skip
    axis = tt.AxisModel(tt.Atmosphere((0.95,), 0.002), (tt.Vibration(9.0, 0.02, 0.001),), 0.002)
    controller = _Recording(tt.TimedPlant(tt.DisturbanceModel((axis, axis), fs=50.0), 1))
    experiment = rt.Experiment(rt.Sine(0.02, 2.0), 2.0, config=config, offline=False)
    experiment.prepare()
    for attempt in range(3):  # a busy machine may refuse to start the bench: its budget is measured
        try:
            result = experiment.run(controller)
            break
        except BenchTooSlowError:
            if attempt == 2:
                pytest.skip("the bench process could not keep up on this machine three times in a row")
    assert result.completed
    kept = (result.arrays["flags"] & rt.DROPPED) == 0
    kinds = [kind for kind, _ in controller.intervals]
    intervals = np.array([dt for _, dt in controller.intervals])
    assert kinds.count("measured") == int(kept.sum())  # one timed step per measured frame
    # This bench exposes on its grid: every interval is a whole number of periods, the nominal one
    # for a frame the loop never saw.
    assert np.all(intervals > 0)
    np.testing.assert_allclose(intervals / 0.02, np.round(intervals / 0.02), atol=1e-4)
    assert all(dt == pytest.approx(0.02) for kind, dt in controller.intervals if kind == "dropped")
    # The intervals add up to the time the estimate moved on: from the first measured exposure to the
    # last, and a period for each frame predicted after it.
    starts = result.arrays["exposure_start_ns"][kept]
    trailing = len(kinds) - 1 - max(i for i, kind in enumerate(kinds) if kind == "measured")
    assert intervals[1:].sum() == pytest.approx((starts[-1] - starts[0]) * 1e-9 + 0.02 * trailing, abs=1e-6)
