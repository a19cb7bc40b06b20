"""The compiled loop path: its controller steps against the Python classes, and real-time runs on it.

The Python classes are the reference (ttlqg.realtime.compiled's module docstring): over long
random sequences of measurements, drops, intervals and delay modes, both give the same
commands to 1e-12 (relative to the largest command), and the object stands where the
compiled steps left it.
"""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest

import ttlqg as tt
from ttlqg import realtime as rt
from ttlqg.errors import ParameterError
from ttlqg.markov_delay import MarkovDelay
from ttlqg.optics import BenchConfig

pytest.importorskip("numba")
from ttlqg.realtime.compiled import CHUNK_NS, compiled_form, loop_path

FS = 1000.0
FRAMES = 20_000
TOLERANCE = 1e-12


def _model() -> tt.DisturbanceModel:
    tip = tt.AxisModel(tt.Atmosphere((1.75, -0.7525), 0.004), (tt.Vibration(18.0, 0.02, 0.002),
                       tt.Vibration(150.0, 0.01, 0.002)), 0.01, name="tip")  # fmt: skip
    tilt = tt.AxisModel(tt.Atmosphere((1.7, -0.72), 0.004), (tt.Vibration(27.0, 0.015, 0.002),), 0.01, name="tilt")
    return tt.DisturbanceModel((tip, tilt), fs=FS)


def _measurements(seed: int, n: int = FRAMES, drop: float = 0.02) -> np.ndarray:
    """Random measurements with a share ``drop`` of frames dropped (NaN rows), in bursts now and then."""
    rng = np.random.default_rng(seed)
    y = rng.standard_normal((n, 2)) * 0.01
    dropped = rng.random(n) < drop
    if drop > 0:
        dropped[np.minimum(rng.integers(0, n, 20)[:, None] + np.arange(4), n - 1)] = True  # bursts of four
    y[dropped] = np.nan
    return y


def _reference(controller, ys, *, intervals=None, modes=None) -> np.ndarray:
    """The Python classes' commands for the same sequence (step or predict per row)."""
    out = np.zeros((ys.shape[0], 2))
    for k, y in enumerate(ys):
        dropped = bool(np.isnan(y[0]))
        if intervals is not None:
            command = controller.predict_timed(intervals[k]) if dropped else controller.step_timed(y, intervals[k])
        elif modes is not None:
            command = controller.predict() if dropped else controller.step_mode(y, int(modes[k]))
        else:
            command = controller.predict() if dropped else controller.step(y)
        out[k] = command
    return out


def _agree(compiled: np.ndarray, reference: np.ndarray) -> None:
    scale = float(np.max(np.abs(reference)))
    assert np.all(np.isfinite(compiled))
    assert np.max(np.abs(compiled - reference)) <= TOLERANCE * scale


def _twins(make):
    """Two controllers built alike: one for the compiled steps, one for the reference."""
    return make(), make()


@pytest.mark.parametrize("seed", [1, 2])
def test_the_compiled_integrator_and_lqg_give_the_reference_commands(seed):
    ys = _measurements(seed)
    for make in (
        lambda: tt.Integrator([0.4, 0.3], 0.99),
        lambda: tt.OpenLoop(),
        lambda: tt.LQG.from_model(_model(), 1),
        lambda: tt.LQG.from_model(_model(), 2),
        lambda: tt.LQG.from_model(_model(), 1.4),  # a fractional delay: feedthrough in the design
    ):
        fast, slow = _twins(make)
        form = compiled_form(fast)
        commands = form.run(ys)
        _agree(commands, _reference(slow, ys))
        # The object stands where the compiled steps left it: its next Python step agrees.
        _agree(np.asarray(fast.step(np.array([0.003, -0.002]))), np.asarray(slow.step(np.array([0.003, -0.002]))))


def test_the_compiled_mode_dependent_lqg_gives_the_reference_commands():
    chain = MarkovDelay.two_modes((1.0, 2.0), 0.3, 0.6)
    ys = _measurements(3)
    modes = chain.sample(FRAMES, 7)
    fast, slow = _twins(lambda: tt.ModeDependentLQG.from_model(_model(), chain))
    _agree(compiled_form(fast).run(ys, modes=modes), _reference(slow, ys, modes=modes))


@pytest.mark.parametrize("jitter", [0.0, 0.2, 0.6])
def test_the_compiled_timing_aware_lqg_gives_the_reference_commands(jitter):
    rng = np.random.default_rng(4)
    period = 1.0 / FS
    # Intervals around the period, and a few far from it (but on the table: 0.01-4 periods).
    intervals = period * np.clip(1.0 + jitter * rng.standard_normal(FRAMES), 0.05, 3.9)
    ys = _measurements(5)
    plant = tt.TimedPlant(_model(), 1)
    fast, slow = _twins(lambda: tt.TimingAwareLQG(plant, interval_law=intervals[:500]))
    _agree(compiled_form(fast).run(ys, intervals=intervals), _reference(slow, ys, intervals=intervals))


def test_an_interval_off_the_timed_table_is_refused_by_the_compiled_steps_and_leaves_the_state():
    plant = tt.TimedPlant(_model(), 1)
    fast, slow = _twins(lambda: tt.TimingAwareLQG(plant))
    ys = _measurements(6, n=100, drop=0.0)
    intervals = np.full(100, 1.0 / FS)
    intervals[60] = 6.0 / FS  # a stall: off the table (4 periods)
    form = compiled_form(fast)
    with pytest.raises(ParameterError, match="frame 60"):
        form.run(ys, intervals=intervals)
    _reference(slow, ys[:60], intervals=intervals[:60])
    # The frames before it went through, and the Python object takes the off-table frame on.
    _agree(np.asarray(fast.step_timed(ys[60], intervals[60])), np.asarray(slow.step_timed(ys[60], intervals[60])))


def test_controllers_without_a_compiled_form_say_why():
    exact = tt.TimingAwareLQG(tt.TimedPlant(_model(), 1), gains="exact")
    assert "exact gain law" in compiled_form(exact)

    class Custom(tt.Integrator):
        pass

    assert "no compiled form" in compiled_form(Custom(0.5))
    chosen, why = loop_path("auto", object(), tt.Integrator(0.5))
    assert chosen is None and "shared-memory" in why
    assert loop_path("python", object(), tt.Integrator(0.5))[0] is None
    with pytest.raises(ParameterError, match="loop_path='compiled' cannot be had"):
        loop_path("compiled", object(), tt.Integrator(0.5))
    with pytest.raises(ParameterError, match="loop_path must be one of"):
        loop_path("numba", object(), tt.Integrator(0.5))


# ---------------------------------------------------------------------------- real time on the compiled path

# A small bench at 50 Hz, as tests/test_realtime.py's SLOW: inside its budget on a loaded 2-core machine.
SLOW = BenchConfig(seed=12, pupil_pixels=24, detector_pixels=128, frame_rate=50.0, exposure=0.01, readout_time=0.005)


@pytest.fixture(scope="module")
def slow_calibration():
    return rt.Experiment(rt.NoDisturbance(), duration=0.1, config=SLOW).prepare()


def _invariants(result: rt.ExperimentResult, n_frames: int) -> None:
    """What holds on either path whatever the host does (tests/test_realtime.py's run on the shared bench)."""
    assert result.completed, result.reason
    a = result.arrays
    np.testing.assert_array_equal(a["frame"], np.arange(n_frames))
    dropped = (a["flags"] & rt.DROPPED) != 0
    assert np.all(a["drop_cause"][dropped] > 0) and np.all(a["drop_cause"][~dropped] == 0)
    kept = ~dropped
    starts = a["exposure_start_ns"][kept]
    np.testing.assert_array_equal(starts - result.metadata["realtime"]["start_ns"], 20_000_000 * np.flatnonzero(kept))
    for earlier, later in (("image_ready_ns", "received_ns"), ("received_ns", "measured_ns"),
                           ("measured_ns", "command_ns")):  # fmt: skip
        assert np.all(a[later][kept] >= a[earlier][kept]), (earlier, later)
    assert np.all(np.isfinite(a["measurement"])) and np.all(np.isfinite(a["command"]))


@pytest.mark.parametrize("path", ["compiled", "python"])
def test_a_real_time_run_on_either_path_corrects_a_step_and_says_which_path_ran(slow_calibration, path):
    experiment = rt.Experiment(rt.Step((0.05, 0.0), start=25), 2.0, config=SLOW, calibration=slow_calibration,
                               offline=False, loop_path=path)  # fmt: skip
    controller = tt.Integrator(0.5)
    result = experiment.run(controller)
    _invariants(result, experiment.n_frames)
    assert result.metadata["realtime"]["loop_path"]["path"] == path
    kept = result.kept
    late = result.residuals[60:][kept[60:]]
    assert late.size and np.abs(late.mean(axis=0)).max() < 0.005  # gain 0.5: 1/1000 of the step after 10 frames
    # The integrator's state is the last command applied: the compiled steps wrote the object's own buffer.
    last = np.flatnonzero(kept)[-1]
    np.testing.assert_allclose(controller._u, result.arrays["command"][last], atol=1e-12)


def test_the_timed_and_mode_dependent_lqg_run_in_real_time_on_the_compiled_path(slow_calibration):
    axis = tt.AxisModel(tt.Atmosphere((0.95,), 0.003), (), 0.002)
    model = tt.DisturbanceModel((axis, tt.AxisModel(tt.Atmosphere((0.9,), 0.003), (), 0.002, name="tilt")),
                                fs=SLOW.frame_rate)  # fmt: skip
    chain = MarkovDelay.two_modes((1.0, 2.0), 0.2, 0.5)
    for controller in (tt.TimingAwareLQG(tt.TimedPlant(model, 1)), tt.ModeDependentLQG.from_model(model, chain)):
        experiment = rt.Experiment(rt.Sine(0.02, 2.0), 1.0, config=SLOW, calibration=slow_calibration,
                                   offline=False, loop_path="compiled")  # fmt: skip
        result = experiment.run(controller)
        _invariants(result, experiment.n_frames)
        assert result.metadata["realtime"]["loop_path"]["path"] == "compiled"
        # A loop with its delay and a slow sine: the residual is well below the disturbance.
        kept = result.kept
        assert np.std(result.residuals[10:, 0][kept[10:]]) < 0.5 * np.std(result.arrays["disturbance"][10:, 0])


def test_a_signal_ends_a_run_on_the_compiled_path_within_a_chunk(slow_calibration):
    # No alignment check: the signal must find the run's own handlers in place (they are, from before the bench starts).
    experiment = rt.Experiment(rt.Sine(0.02, 2.0), 10.0, config=SLOW, calibration=slow_calibration, offline=False,
                               loop_path="compiled", verify_alignment=False)  # fmt: skip
    sent = []

    def interrupt() -> None:
        sent.append(time.monotonic_ns())
        os.kill(os.getpid(), signal.SIGINT)

    timer = threading.Timer(4.0, interrupt)
    timer.start()
    try:
        result = experiment.run(tt.Integrator(0.3))
    finally:
        timer.cancel()
    assert result.reason == "interrupted by SIGINT"
    frames = result.arrays["frame"]
    assert frames.size < experiment.n_frames
    np.testing.assert_array_equal(frames, np.arange(frames.size))
    if frames.size:  # (none when the bench's start-up took the 4 s)
        # The compiled loop returns to Python every CHUNK_NS: no frame commanded a chunk and a frame after the signal.
        assert result.arrays["command_ns"].max() <= sent[0] + CHUNK_NS + 20_000_000


def test_without_numba_every_controller_takes_the_python_path_and_says_why(monkeypatch):
    from ttlqg.realtime import compiled

    monkeypatch.setattr(compiled, "kernels", lambda: "numba is not installed (pip install 'ttlqg[fast]')")
    assert compiled_form(tt.Integrator(0.5)).startswith("numba is not installed")


def test_the_telemetry_columns_are_rows_of_the_blocks_the_compiled_loop_writes():
    from ttlqg.realtime.telemetry import INT_COLUMNS, MARK_COLUMNS

    telemetry = rt.Telemetry(5, 3)
    for row, name in enumerate(INT_COLUMNS):
        telemetry.int_block[row, 2] = row + 7
        assert getattr(telemetry, name)[2] == row + 7
    for row, name in enumerate(MARK_COLUMNS):
        telemetry.mark_block[row, 4] = row + 1
        assert getattr(telemetry, name)[4] == row + 1


def test_ttlqg_run_takes_the_loop_path_asked_for_and_says_so(tmp_path, small_bench_json):
    from click.testing import CliRunner

    from ttlqg.cli import cli
    from ttlqg.realtime.compiled import LOOP_PATHS

    run = cli.commands["run"]
    option = next(p for p in run.params if p.name == "loop_path")
    assert tuple(option.type.choices) == LOOP_PATHS  # the CLI's choices are the library's
    output = tmp_path / "run.h5"
    arguments = ["run", "--controller", "integrator", "--duration", "1", "--config", small_bench_json,
                 "--no-fit-to-machine", "--loop-path", "python", "-o", str(output)]  # fmt: skip
    result = CliRunner().invoke(cli, arguments)
    assert result.exit_code == 0, result.output
    assert "loop path: python (the Python loop was asked for" in " ".join(result.output.split())
    assert rt.ExperimentResult.load(output).metadata["realtime"]["loop_path"]["path"] == "python"
    refused = CliRunner().invoke(cli, ["run", "--controller", "integrator", "--loop-path", "numba"])
    assert refused.exit_code == 2 and "'numba' is not one of" in refused.output
