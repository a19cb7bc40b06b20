"""Experiments on the simulated FAST bench: closed-loop correctness, telemetry, safety."""

from __future__ import annotations

import multiprocessing
import os
import signal

import numpy as np
import pytest

import ttlqg as tt
from ttlqg import realtime as rt
from ttlqg.optics import BenchConfig
from ttlqg.optics.budget import BenchTooSlowError


@pytest.fixture(scope="module")
def calibration():
    experiment = rt.Experiment(rt.NoDisturbance(), duration=0.1, config=BenchConfig(seed=11))
    return experiment.prepare()


def _experiment(schedule, duration, calibration, **options):
    return rt.Experiment(schedule, duration, config=BenchConfig(seed=12), calibration=calibration, **options)


def test_integrator_corrects_a_step(calibration):
    result = _experiment(rt.Step((0.05, -0.03), start=20), 1.0, calibration).run(tt.Integrator(0.5))
    assert result.completed and result.n_dropped == 0
    residual = result.residuals
    # The frame of the step sees it whole, to within its noise (5 standard deviations of
    # the corrected residual, about 0.025 rad in tilt: one frame's estimate is that noisy);
    # the loop then removes it (delay ~1 frame).
    noise = residual[40:].std(axis=0)
    assert np.all(np.abs(residual[20] - [0.05, -0.03]) <= 5 * noise)
    assert np.all(np.abs(residual[19]) <= 5 * noise)  # and not the frame before
    assert np.all(np.abs(residual[40:].mean(axis=0)) < 0.003)
    np.testing.assert_allclose(result.arrays["command"][60:].mean(axis=0), [-0.05, 0.03], atol=0.005)


def test_integrator_on_a_slow_sine_matches_the_predicted_rejection(calibration):
    """Residual amplitude at the sine frequency against |S| of an integrator with one frame of delay."""
    fs, frequency, amplitude, gain = 100.0, 1.5, 0.05, 0.4
    n = 1000
    result = _experiment(rt.Sine(amplitude, frequency), n / fs, calibration).run(tt.Integrator(gain))
    t = np.arange(n) / fs
    probe = np.exp(-2j * np.pi * frequency * t)
    measured = 2 * np.abs(result.residuals[:, 0] @ probe) / n
    z = np.exp(2j * np.pi * frequency / fs)
    # Plant y_k = d_k + u_{k-1}: S(z) = (1 - z^-1) / (1 - z^-1 + g z^-1).
    predicted = amplitude * abs((1 - 1 / z) / (1 - 1 / z + gain / z))
    assert abs(20 * np.log10(measured / predicted)) < 2.0, (measured, predicted)
    open_loop = _experiment(rt.Sine(amplitude, frequency), n / fs, calibration).run(tt.OpenLoop())
    assert 2 * np.abs(open_loop.residuals[:, 0] @ probe) / n == pytest.approx(amplitude, rel=0.1)


def test_rejection_psd_matches_the_analytic_transfer(calibration):
    """White-noise disturbance: empirical rejection within 2 dB of the analytic one below 10 Hz."""
    fs, gain = 100.0, 0.3
    schedule = rt.WhiteNoise((0.02, 0.02), seed=3)
    n = 2048
    closed = _experiment(schedule, n / fs, calibration).run(tt.Integrator(gain))
    opened = _experiment(schedule, n / fs, calibration).run(tt.OpenLoop())
    freqs, ratio = tt.empirical_rejection_transfer(closed.residuals, opened.residuals, fs)
    plant = tt.disturbance_model([[tt.ar_component([0.0], 1.0)]] * 2, [0.0, 0.0], fs=fs).with_delay(1)
    analytic = tt.rejection_transfer(plant, tt.Integrator(gain), freqs)
    band = (freqs > 1.0) & (freqs < 10.0)
    difference = 10 * np.log10(ratio[band, 0] / analytic[band, 0])
    assert np.median(np.abs(difference)) < 2.0


def test_to_pandas_has_a_row_per_frame_and_a_column_per_value(calibration):
    pd = pytest.importorskip("pandas")
    result = _experiment(rt.Sine(0.02, 3.0), 0.2, calibration).run(tt.Integrator(0.3))
    frame = result.to_pandas()
    assert isinstance(frame, pd.DataFrame) and len(frame) == result.arrays["frame"].size == 20
    n_modes = result.arrays["measurement"].shape[1]
    assert {f"measurement_{j}" for j in range(n_modes)} | {"command_0", "command_1", "flags"} <= set(frame.columns)
    np.testing.assert_array_equal(frame["command_1"].to_numpy(), result.arrays["command"][:, 1])
    np.testing.assert_array_equal(frame["exposure_start_ns"].to_numpy(), result.arrays["exposure_start_ns"])


def test_telemetry_file_round_trip(tmp_path, calibration):
    path = tmp_path / "run.h5"
    result = _experiment(rt.Sine(0.02, 3.0), 0.3, calibration).run(tt.Integrator(0.3), output=path)
    loaded = rt.ExperimentResult.load(path)
    assert loaded.reason == "completed" and loaded.fs == 100.0
    for name, values in result.arrays.items():
        np.testing.assert_array_equal(loaded.arrays[name], values)
    assert loaded.metadata["controller"]["type"] == "Integrator"
    assert loaded.metadata["schedule"]["type"] == "Sine"
    starts = loaded.arrays["exposure_start_ns"]
    assert np.all(np.diff(starts) == 10_000_000)
    assert np.all(loaded.arrays["command_ns"] >= loaded.arrays["measured_ns"])
    assert np.all(loaded.arrays["measured_ns"] >= loaded.arrays["image_ready_ns"])


class _Exploding(tt.Integrator):
    def __init__(self, frame: int):
        super().__init__(0.3)
        self.count, self.frame = 0, frame

    def step(self, y):
        self.count += 1
        if self.count > self.frame:
            raise RuntimeError("boom")
        return super().step(y)


class _NonFinite(tt.Integrator):
    def __init__(self, frame: int):
        super().__init__(0.3)
        self.count, self.frame = 0, frame

    def step(self, y):
        self.count += 1
        return np.array([np.nan, 0.0]) if self.count > self.frame else super().step(y)


class _WrongShape(tt.Integrator):
    def __init__(self, frame: int, shape: tuple[int, ...]):
        super().__init__(0.3)
        self.count, self.frame, self.shape = 0, frame, shape

    def step(self, y):
        self.count += 1
        return np.zeros(self.shape) if self.count > self.frame else super().step(y)


class _Interrupting(tt.Integrator):
    def __init__(self, frame: int, signal_number: int = signal.SIGINT):
        super().__init__(0.3)
        self.count, self.frame, self.signal_number = 0, frame, signal_number

    def step(self, y):
        self.count += 1
        if self.count == self.frame:
            os.kill(os.getpid(), self.signal_number)
        return super().step(y)


@pytest.mark.parametrize(
    ("controller", "reason"),
    [
        (_Exploding(30), "controller raised RuntimeError at frame 30: boom"),
        (_NonFinite(30), "non-finite command at frame 30"),
        (_WrongShape(30, (3,)), "controller returned a command of shape (3,) at frame 30, expected (2,)"),
        (_WrongShape(30, (2, 1)), "controller returned a command of shape (2, 1) at frame 30, expected (2,)"),
        (_Interrupting(30), "interrupted by SIGINT"),
        (_Interrupting(30, signal.SIGTERM), "interrupted by SIGTERM"),
    ],
)
def test_faults_end_safely_with_the_flat_and_the_telemetry(tmp_path, calibration, controller, reason):
    experiment = _experiment(rt.Sine(0.03, 2.0), 1.0, calibration)
    path = tmp_path / "fault.h5"
    result = experiment.run(controller, output=path)
    assert result.reason == reason
    assert not result.completed
    loaded = rt.ExperimentResult.load(path)
    assert loaded.reason == reason
    assert 29 <= loaded.arrays["frame"].size <= 31  # every completed frame, nothing after the fault
    assert np.all(loaded.arrays["frame"] == np.arange(loaded.arrays["frame"].size))
    bench = experiment._bench
    np.testing.assert_array_equal(bench.dm_channel("correction"), 0.0)
    np.testing.assert_array_equal(bench.dm_channel("disturbance"), 0.0)
    np.testing.assert_array_equal(bench.dm_channel("flat"), calibration.best_flat)


def test_commands_beyond_the_actuator_range_are_clipped_and_flagged(calibration):
    class Wild(tt.Integrator):
        def step(self, y):
            return np.array([5.0, -5.0])

    result = _experiment(rt.NoDisturbance(), 0.1, calibration).run(Wild(0.1))
    assert np.all(result.arrays["flags"] & rt.CLIPPED)
    np.testing.assert_array_equal(result.arrays["command"], [[1.0, -1.0]] * result.arrays["command"].shape[0])


def test_schedules_validate_and_compose():
    with pytest.raises(tt.ParameterError, match="below the Nyquist frequency 50 Hz"):
        rt.Sine(0.1, 60.0).values(10, 100.0)
    combined = rt.parse_schedule("sine:amplitude=0.05,frequency=2+noise:tip=0.01,tilt=0,seed=1")
    values = combined.values(200, 100.0)
    np.testing.assert_allclose(
        values, rt.Sine(0.05, 2.0).values(200, 100.0) + rt.WhiteNoise((0.01, 0.0), 1).values(200, 100.0)
    )
    step = rt.parse_schedule("step:tip=0.1,start=5").values(10, 100.0)
    assert step[4, 0] == 0 and np.all(step[5:, 0] == 0.1)
    with pytest.raises(tt.ParameterError, match="unknown schedule kind"):
        rt.parse_schedule("wobble")
    with pytest.raises(tt.ParameterError, match="unknown option"):
        rt.parse_schedule("sine:speed=3")
    model = tt.disturbance_model([[tt.vibration_component(10.0, 0.01, 0.01, 100.0)]] * 2, [0.0, 0.0], fs=100.0)
    stochastic = rt.Stochastic(model, seed=2).values(5000, 100.0)
    np.testing.assert_allclose(stochastic.var(axis=0), model.output_variance(), rtol=0.3)


# Real-time tests run a small bench with a long frame: its frame cost (about 1.5 ms) sits far
# inside its budget (0.75 x 15 ms) even on a loaded 2-core machine, so the budget check
# never refuses it; the default bench's margin is benchmarks/bench_realtime.py's business.
SLOW = BenchConfig(seed=12, pupil_pixels=24, detector_pixels=128, frame_rate=50.0, exposure=0.01, readout_time=0.005)


@pytest.fixture(scope="module")
def slow_calibration():
    return rt.Experiment(rt.NoDisturbance(), duration=0.1, config=SLOW).prepare()


class _Predicting(tt.Integrator):
    """An integrator that counts its predict() calls (holding its command over a dropped frame)."""

    def __init__(self, gain: float):
        super().__init__(gain)
        self.predictions = 0

    def reset(self):
        super().reset()
        self.predictions = 0

    def predict(self):
        self.predictions += 1
        return self._u.copy()


def test_real_time_run_on_the_shared_bench(slow_calibration):
    """Invariants that hold whatever the host does; drop counts and latency are benchmarks/bench_realtime.py's."""
    experiment = rt.Experiment(
        rt.Step((0.05, 0.0), start=25), 2.0, config=SLOW, calibration=slow_calibration, offline=False
    )
    controller = _Predicting(0.5)
    result = experiment.run(controller)
    assert result.completed
    a = result.arrays
    assert a["frame"].size == experiment.n_frames
    np.testing.assert_array_equal(a["frame"], np.arange(experiment.n_frames))
    dropped = (a["flags"] & rt.DROPPED) != 0
    # Every dropped frame has a cause, and no measured frame has one.
    assert np.all(a["drop_cause"][dropped] > 0) and np.all(a["drop_cause"][~dropped] == 0)
    assert sum(result.drops_by_cause().values()) == result.n_dropped
    # The controller stepped over every frame it did not measure (one more when the
    # last frame's command came late: the prediction for the frame after the run).
    assert result.n_dropped <= controller.predictions <= result.n_dropped + 1
    kept = ~dropped
    starts = a["exposure_start_ns"][kept]
    start = result.metadata["realtime"]["start_ns"]
    np.testing.assert_array_equal(starts - start, 20_000_000 * np.flatnonzero(kept))  # frame k at start + k T
    for earlier, later in (
        ("image_ready_ns", "received_ns"),
        ("received_ns", "measured_ns"),
        ("measured_ns", "command_ns"),
    ):
        assert np.all(a[later][kept] >= a[earlier][kept]), (earlier, later)
    assert np.all(a["image_ready_ns"][kept] - starts >= round(1e9 * (SLOW.exposure + SLOW.readout_time)))
    # The step is corrected among the measured frames (integrator, gain 0.5: 1/1000 left after 10 frames).
    late = result.residuals[60:][kept[60:]]
    assert late.size and np.abs(late.mean(axis=0)).max() < 0.005
    realtime = result.metadata["realtime"]
    assert realtime["disturbance_writer"] == "bench process" and realtime["frame_cost"]["frame_p99"] > 0


def test_real_time_refuses_a_bench_that_cannot_keep_up(calibration):
    """A frame period far below the bench's frame cost: refused before frame 0, with the figures."""
    fast = BenchConfig(seed=12, frame_rate=2000.0, exposure=0.0002, readout_time=0.0001)
    experiment = rt.Experiment(rt.NoDisturbance(), 0.5, config=fast, calibration=calibration, offline=False)
    with pytest.raises(BenchTooSlowError, match=r"cannot keep up at 2000 Hz.*a frame takes .* ms.*settings that"):
        experiment.run(tt.Integrator(0.3))


class _Killer(tt.Integrator):
    """An integrator that kills the named child process at its ``frame``-th step."""

    def __init__(self, process_name: str, frame: int):
        super().__init__(0.3)
        self.process_name, self.frame, self.count = process_name, frame, 0

    def step(self, y):
        self.count += 1
        if self.count == self.frame:
            for child in multiprocessing.active_children():
                if child.name == self.process_name:
                    child.kill()
        return super().step(y)


def test_real_time_run_stops_when_the_disturbance_process_dies(slow_calibration):
    experiment = rt.Experiment(
        rt.Sine(0.02, 2.0), 3.0, config=SLOW, calibration=slow_calibration, offline=False, disturbance_in_bench=False
    )
    result = experiment.run(_Killer("ttlqg-disturbance", 40))
    assert result.reason == "the disturbance process died (exit code -9)"  # SIGKILL
    assert 35 <= result.arrays["frame"].size < experiment.n_frames


def test_export_to_the_ao_telemetry_standard(tmp_path, calibration):
    aotpy = pytest.importorskip("aotpy")
    from click.testing import CliRunner

    from ttlqg.cli import cli

    run = tmp_path / "run.h5"
    _experiment(rt.Sine(0.02, 3.0), 0.2, calibration).run(tt.Integrator(0.3), output=run)
    output = tmp_path / "run.fits"
    result = CliRunner().invoke(cli, ["export-aot", str(run), "-o", str(output)])
    assert result.exit_code == 0, result.output
    system = aotpy.AOSystem.read_from_file(str(output))
    loaded = rt.ExperimentResult.load(run)
    np.testing.assert_allclose(system.loops[0].commands.data, loaded.arrays["command"])
    np.testing.assert_allclose(system.wavefront_sensors[0].measurements.data[:, :, 0], loaded.residuals)


def test_real_time_run_stops_when_the_bench_process_dies(slow_calibration, tmp_path):
    experiment = rt.Experiment(rt.Sine(0.02, 2.0), 30.0, config=SLOW, calibration=slow_calibration, offline=False)
    path = tmp_path / "dead-bench.h5"
    result = experiment.run(_Killer("ttlqg-bench", 30), output=path)
    assert result.reason == "the bench process died (exit code -9)"  # the cause, not the missing frames
    loaded = rt.ExperimentResult.load(path)
    # Every frame up to the kill is saved: the 30 the controller stepped on (plus at most
    # one published just before the kill), and any the host made it drop on the way.
    measured = int(np.sum((loaded.arrays["flags"] & rt.DROPPED) == 0))
    assert 30 <= measured <= 31
    assert np.array_equal(loaded.arrays["frame"], np.arange(loaded.arrays["frame"].size))


def _fake_result(commands, measurements, dropped=None):
    n = commands.shape[0]
    flags = np.zeros(n, dtype=np.uint8) if dropped is None else np.where(dropped, rt.DROPPED, 0).astype(np.uint8)
    arrays = {"command": commands, "measurement": measurements, "flags": flags, "frame": np.arange(n)}
    return rt.ExperimentResult(arrays, "completed", {}, 100.0)


def test_estimate_delay_recovers_a_fractional_response():
    steps = rt.StepSequence(3000, 0.05, seed=4)
    u = np.array([steps.step(np.zeros(2)).copy() for _ in range(3000)])
    rng = np.random.default_rng(0)
    y = np.zeros((3000, 2))
    y[1:] += 0.7 * u[:-1]
    y[2:] += 0.3 * u[:-2]
    y += 0.01 + 0.002 * rng.standard_normal(y.shape)  # an offset and noise
    dropped = rng.random(3000) < 0.05
    estimate = rt.estimate_delay(_fake_result(u, y, dropped))
    assert estimate.frames == pytest.approx(1.3, abs=4 * estimate.stderr) and estimate.stderr < 0.01
    np.testing.assert_allclose(estimate.response[:3], [[0, 0], [0.7, 0.7], [0.3, 0.3]], atol=0.01)
    assert estimate.integer == 1 and estimate.fraction == pytest.approx(0.3, abs=0.02)
    np.testing.assert_allclose(estimate.gain, 1.0, atol=0.02)


def test_estimate_delay_bad_input():
    still = np.zeros((500, 2))
    with pytest.raises(tt.ParameterError, match="never moved"):
        rt.estimate_delay(_fake_result(still, still))
    with pytest.raises(tt.ShapeError, match="needs at least"):
        rt.estimate_delay(_fake_result(np.ones((20, 2)), np.ones((20, 2))))
    with pytest.raises(tt.ParameterError, match="switch must be"):
        rt.StepSequence(100, 0.05, switch=1.5)


def test_measured_delay_of_the_simulated_bench_is_its_mirror_lag(calibration):
    """Offline: the command lands when the image is ready; the 1.5 ms mirror lag shifts a share alpha
    of the next exposure's mean position to the frame after, alpha = (tau/E) e^(-gap/tau) (1 - e^(-E/tau))."""
    config = BenchConfig(seed=3)
    experiment = _experiment(rt.NoDisturbance(), 4.0, calibration)
    estimate = rt.estimate_delay(experiment.run(rt.StepSequence(experiment.n_frames, 0.03, seed=2)))
    tau, exposure = config.dm_time_constant, config.exposure
    gap = 1 / config.frame_rate - exposure - config.readout_time
    alpha = tau / exposure * np.exp(-gap / tau) * (1 - np.exp(-exposure / tau))
    assert estimate.frames == pytest.approx(1 + alpha, abs=max(3 * estimate.stderr, 0.01))


def test_interpolated_residuals_fill_only_the_dropped_frames():
    y = np.column_stack([np.arange(10.0), -np.arange(10.0)])
    dropped = np.zeros(10, dtype=bool)
    dropped[[3, 4, 7]] = True
    measured = y.copy()
    measured[dropped] = 0.0  # a dropped row holds no measurement
    filled = _fake_result(np.zeros((10, 2)), measured, dropped).interpolated_residuals()
    np.testing.assert_allclose(filled, y)


# ---------------------------------------------------------------------------- ttlqg run


def test_a_script_without_a_main_guard_is_told_why_its_run_failed(tmp_path, small_bench_json):
    """Spawned processes import the script; without the guard they die at once: say so."""
    import subprocess
    import sys

    script = tmp_path / "unguarded.py"
    script.write_text(
        "import ttlqg as tt\n"
        "from ttlqg import realtime as rt\n"
        "from ttlqg.optics import BenchConfig\n"
        f"config = BenchConfig.load({small_bench_json!r})\n"
        "result = rt.Experiment(rt.Sine(0.02, 2.0), 0.5, config=config, offline=False).run(tt.Integrator(0.3))\n"
        "print('REASON', result.reason)\n",
        encoding="utf-8",
    )
    run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    reasons = [line for line in run.stdout.splitlines() if line.startswith("REASON")]
    assert reasons, run.stdout + run.stderr
    assert "process died (exit code 1) before the first frame" in reasons[-1]
    assert "if __name__ == '__main__':" in reasons[-1]


def test_real_time_loop_through_an_external_shared_memory_driver(tmp_path):
    """examples/shared_memory_driver.py in its own process: align, calibrate and close the loop through the layout."""
    import subprocess
    import sys
    import uuid
    from pathlib import Path

    from ttlqg.optics import SharedMemoryOptics

    config = BenchConfig(pupil_pixels=24, detector_pixels=128, frame_rate=50.0, seed=6)
    config_path = tmp_path / "lab.json"
    config.save(config_path)
    name = f"ttlqg_lab_{uuid.uuid4().hex[:8]}"
    driver = Path(__file__).resolve().parent.parent / "examples" / "shared_memory_driver.py"
    process = subprocess.Popen(
        [sys.executable, str(driver), "--name", name, "--config", str(config_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert process.stdout.readline().strip() == f"ready {name}", process.stderr.read()
        optics = SharedMemoryOptics(name, config.modes, config.max_command, timeout=5.0)
        experiment = rt.Experiment(
            rt.Step((0.05, -0.03), start=20), 1.6, config=config, optics=optics, offline=False, verify_alignment=False
        )
        calibration = experiment.prepare()  # alignment and calibration through the driver
        np.testing.assert_allclose(calibration.best_flat[:2], -np.array(config.misalignment), atol=0.05)
        result = experiment.run(_Predicting(0.5))
        assert result.completed, result.reason
        a = result.arrays
        kept = (a["flags"] & rt.DROPPED) == 0
        assert np.all(a["drop_cause"][~kept] > 0) and np.all(a["drop_cause"][kept] == 0)
        assert result.metadata["realtime"]["disturbance_writer"] == "writer process"
        # The writer put each frame's disturbance on before that frame's exposure began.
        assert np.all(a["disturbance_ns"][kept] <= a["exposure_start_ns"][kept])
        starts = a["exposure_start_ns"][kept]
        np.testing.assert_array_equal(
            starts - result.metadata["realtime"]["start_ns"], 20_000_000 * np.flatnonzero(kept)
        )
        # The step reaches the sensor whole, then the loop removes it.
        late = result.residuals[50:][kept[50:]]
        assert late.size and np.abs(late.mean(axis=0)).max() < 0.006
        # The run leaves the driver's mirror at the best flat.
        np.testing.assert_array_equal(optics.dm_channel("correction"), 0.0)
        np.testing.assert_array_equal(optics.dm_channel("disturbance"), 0.0)
        optics.close()
    finally:
        process.terminate()
        process.wait(timeout=10)


def test_a_bench_accepted_once_is_recorded_not_refused_when_its_process_measures_it_slower(slow_calibration,
                                                                                        monkeypatch):
    """The first run judges the bench; a later run of the same experiment records a slow measurement and runs."""
    from ttlqg.realtime import experiment as module

    experiment = rt.Experiment(rt.NoDisturbance(), 0.2, config=SLOW, calibration=slow_calibration, offline=False)
    monkeypatch.setattr(module, "budget_shortfall", lambda *_: "a frame takes 99.00 ms (p99)")
    with pytest.raises(BenchTooSlowError, match=r"99\.00 ms.*settings that should fit.*--fit-to-machine"):
        experiment.run(tt.Integrator(0.3))
    monkeypatch.setattr(module, "budget_shortfall", lambda *_: None)
    assert experiment.run(tt.Integrator(0.3)).completed  # accepted: its first run started
    monkeypatch.setattr(module, "budget_shortfall", lambda *_: "a frame takes 99.00 ms (p99)")
    result = experiment.run(tt.Integrator(0.3))
    assert result.completed
    assert "99.00 ms" in result.metadata["realtime"]["budget_warning"]
    assert "goes on" in result.metadata["realtime"]["budget_warning"]
    assert result.metadata["realtime"]["placement"] == {"pinned": False, "loop_cpu": None, "bench_cpu": None}


def test_the_schedule_and_drops_figures_hide_nothing(calibration):
    """The measurement shows round the command (they coincide at this scale), legends sit beside the
    panels, and the timing panel's top clears its highest point (issue 47: each was hidden or cut)."""
    from ttlqg.realtime.figures import plot_drops, plot_schedule

    result = _experiment(rt.Step((0.02, 0.0), start=5), 0.3, calibration).run(tt.Integrator(0.5))
    schedule = plot_schedule(result)
    styles = {line.get_label(): line for line in schedule.axes[0].get_lines() if not line.get_label().startswith("_")}
    ring, dot = styles["measurement (ring)"], styles["DM command (dot)"]
    assert ring.get_markerfacecolor() == "none" and ring.get_markersize() > 2 * dot.get_markersize()
    drops = plot_drops(result)
    drops.canvas.draw()
    for axis in drops.axes:
        legend = axis.get_legend()
        if legend is not None:  # entirely right of its panel
            assert legend.get_window_extent().x0 >= axis.get_window_extent().x1
    top = drops.axes[0]
    highest = max(float(np.max(line.get_ydata())) for line in top.get_lines() if len(line.get_ydata()))
    assert top.get_ylim()[1] >= 1.5 * highest
