"""A law slower than a frame: the multi-rate schedule, its exact periodic variance, and the asynchronous worker.

Invariants: one frame a step is the law with one more frame of delay (variance and its
standard error equal the LTI ones); the periodic variance matches a long simulation within
its own standard error; the per-phase realisation steps exactly as the schedule does;
the asynchronous wrapper never waits, writes what the inline schedule writes when the law
is in time, and counts (and still writes) what comes late.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

import ttlqg as tt
from ttlqg.errors import ParameterError
from ttlqg.multirate import MultiRateLaw, multirate_lqg, multirate_standard_error, multirate_variance, slow_design_delay
from ttlqg.realtime.asynchronous import Asynchronous, measure_compute

FS = 100.0


def _model() -> tt.DisturbanceModel:
    tip = tt.AxisModel(tt.Atmosphere((0.95,), 0.003), (tt.Vibration(6.0, 0.05, 0.002),), 0.002, name="tip")
    tilt = tt.AxisModel(tt.Atmosphere((0.9,), 0.004), (), 0.002, name="tilt")
    return tt.DisturbanceModel((tip, tilt), fs=FS)


def test_one_frame_a_step_is_the_law_one_frame_later():
    model = _model()
    law = tt.LQG.from_model(model, 2)
    wrapped = MultiRateLaw(tt.LQG.from_model(model, 2), 1, 1)
    fast = model.to_statespace(1)
    np.testing.assert_allclose(multirate_variance(fast, wrapped), tt.predicted_variance(model.to_statespace(2), law),
                               rtol=1e-9)  # fmt: skip
    np.testing.assert_allclose(
        multirate_standard_error(fast, wrapped, 5000),
        tt.variance_standard_error(model.to_statespace(2), law, 5000),
        rtol=2e-3,  # the LTI one integrates the PSD on a grid
    )
    assert slow_design_delay(1, 1, 1.0) == 2.0 and slow_design_delay(3, 3, 1.5) == pytest.approx(1 + 3.5 / 3)


@pytest.mark.parametrize(("r", "q"), [(3, 3), (4, 3)])
def test_periodic_variance_matches_a_long_simulation(r, q):
    model = _model()
    law = multirate_lqg(model, 1.0, r, q)
    assert law.law.plant.delay == pytest.approx(slow_design_delay(r, q, 1.0))
    plant = model.to_statespace(1)
    predicted = multirate_variance(plant, law)
    n, start = 120_000, 2000
    run = tt.simulate(plant, {"m": law}, n, 1)["m"]
    achieved = np.mean(run.residuals[start:] ** 2, axis=0)
    stderr = multirate_standard_error(plant, law, n - start)
    assert np.all(np.abs(achieved - predicted) < 4 * stderr), (achieved - predicted) / stderr


def test_phase_realisations_step_as_the_schedule_does():
    model = _model()
    wrapped = multirate_lqg(model, 1.0, 3, 2)
    rng = np.random.default_rng(4)
    ys = rng.standard_normal((40, 2)) * 1e-2
    realisations = [wrapped.phase_state_space(phase) for phase in range(3)]
    state = np.zeros(realisations[0].Ac.shape[0])
    wrapped.reset()
    for k, y in enumerate(ys):
        r = realisations[k % 3]
        expected = r.Cc @ state + r.Dc @ y  # u_k = Cc z_k + Dc y_k, then z_{k+1} = Ac z_k + Bc y_k
        state = r.Ac @ state + r.Bc @ y
        np.testing.assert_allclose(wrapped.step(y), expected, rtol=1e-10, atol=1e-14)
    with pytest.raises(ParameterError, match="periodic"):
        wrapped.state_space()
    with pytest.raises(ParameterError, match="latency_frames"):
        MultiRateLaw(tt.LQG.from_model(model, 1), 2, 3)


def test_a_design_that_does_not_hold_the_loop_is_refused():
    """A command landing half-way through a slow frame: the design inverts a blend with its zero at -1."""
    model = _model()
    try:
        multirate_lqg(model, 1.0, 4, 2)
    except tt.UnstableClosedLoopError as error:
        assert "another latency" in str(error)
    slow = multirate_lqg(model, 1.0, 4, 3).law.model
    # The mean of 4 frames has the noise of the mean, at least.
    assert all(s.noise_sigma >= f.noise_sigma / 2 - 1e-15 for s, f in zip(slow.axes, model.axes, strict=True))


class _Slow:
    """A law that takes ``seconds`` per step (sleeping: it releases the interpreter)."""

    def __init__(self, law, seconds: float):
        self.law, self.seconds, self.name = law, seconds, "slow"

    n_inputs = property(lambda self: self.law.n_inputs)
    n_measurements = property(lambda self: self.law.n_measurements)

    def reset(self):
        self.law.reset()

    def step(self, y):
        time.sleep(self.seconds)
        return self.law.step(y)

    __call__ = step

    def state_space(self):
        return self.law.state_space()


def _paced(controller, ys, period: float) -> list[np.ndarray]:
    """Step at a frame rate, as a loop would: one step per period, never waiting for the law."""
    out, start = [], time.perf_counter()
    controller.reset()
    for k, y in enumerate(ys):
        while time.perf_counter() < start + k * period:
            time.sleep(period / 20)
        stepped = time.perf_counter()
        out.append(controller.step(y).copy())
        assert time.perf_counter() - stepped < period  # the loop's step never waits for the law
    return out


def test_asynchronous_writes_what_the_schedule_writes_when_the_law_is_in_time():
    model = _model()
    inline = multirate_lqg(model, 1.0, 3, 3)
    worker = Asynchronous(multirate_lqg(model, 1.0, 3, 3).law, 3, 3, worker="thread")
    ys = np.random.default_rng(1).standard_normal((60, 2)) * 1e-2
    expected = [inline.step(y).copy() for y in (inline.reset() or ys)]
    got = _paced(worker, ys, 0.02)  # 20 ms frames: the microsecond law is always back in time
    worker.close(wait=True)
    np.testing.assert_allclose(np.array(got), np.array(expected), rtol=1e-12, atol=1e-15)
    assert worker.late == 0 and worker.outstanding == 0 and len(worker.compute_seconds) >= 18


def test_asynchronous_uses_a_late_command_late_and_counts_it():
    model = _model()
    design = multirate_lqg(model, 1.0, 2, 2)
    # 30 ms of compute for a 2-frame latency at 10 ms frames.
    worker = Asynchronous(_Slow(design.law, 0.03), 2, 2, worker="thread")
    ys = np.random.default_rng(2).standard_normal((40, 2)) * 1e-2
    got = np.array(_paced(worker, ys, 0.01))
    time.sleep(0.1)
    worker.close(wait=True)
    assert worker.late > 0 and sum(worker.lateness.values()) == worker.late
    assert min(worker.lateness) >= 1
    assert np.any(got != 0.0)  # late commands were written, not dropped
    assert min(worker.compute_seconds) >= 0.03


def test_a_dropped_frame_leaves_the_slow_mean_to_the_measured_frames():
    model = _model()
    law = multirate_lqg(model, 1.0, 3, 3)
    twin = multirate_lqg(model, 1.0, 3, 3)
    y1, y2 = np.array([0.01, -0.02]), np.array([0.03, 0.01])
    law.reset(), twin.reset()
    law.step(y1), law.predict(), law.step(y2)  # frame 1 of the slow frame dropped
    twin.law.reset()
    expected = twin.law.step((y1 + y2) / 2).copy()
    np.testing.assert_allclose(law._pending, expected, rtol=1e-12)
    # A slow frame with no measured frame is the law's own prediction.
    law.reset(), twin.law.reset()
    for _ in range(3):
        law.predict()
    np.testing.assert_allclose(law._pending, twin.law.predict(), rtol=1e-12, atol=1e-15)


def test_measure_compute_and_the_design_for_it():
    model = _model()
    timing = measure_compute(_Slow(tt.LQG.from_model(model, 1), 0.002), n_steps=20)
    assert timing["median"] >= 0.002 and timing["max"] >= timing["p99"] >= timing["median"]
    designed = Asynchronous.for_model(model, 1.0, 0.025)  # 2.5 frames at 100 Hz: a step every 3 frames
    assert designed.frames_per_step == 3 and designed.latency_frames == 3
    assert designed.law.plant.delay == pytest.approx(slow_design_delay(3, 3, 1.0))
    assert designed.law.model.fs == pytest.approx(FS / 3)
    designed.close()
    with pytest.raises(ParameterError, match="worker"):
        Asynchronous(designed.law, 3, 3, worker="fork")


def test_process_worker_gives_the_thread_workers_commands():
    model = _model()
    ys = np.random.default_rng(3).standard_normal((30, 2)) * 1e-2
    results = []
    for worker in ("thread", "process"):
        controller = Asynchronous(multirate_lqg(model, 1.0, 3, 3).law, 3, 3, worker=worker)
        assert controller.wait_ready(60.0)  # a spawned interpreter imports ttlqg first
        results.append(np.array(_paced(controller, ys, 0.03)))
        controller.close(wait=True)
    np.testing.assert_allclose(results[0], results[1], rtol=1e-12, atol=1e-15)


def test_an_offline_experiment_runs_the_asynchronous_law_inline():
    from ttlqg import realtime as rt
    from ttlqg.optics import BenchConfig

    config = BenchConfig(seed=12, pupil_pixels=24, detector_pixels=128, frame_rate=50.0)
    model = tt.DisturbanceModel((tt.AxisModel(tt.Atmosphere((0.9,), 0.002), (), 0.002),) * 2, fs=50.0)
    experiment = rt.Experiment(rt.Sine(0.02, 2.0), 1.0, config=config)
    asynchronous = Asynchronous(multirate_lqg(model, 1.0, 2, 2).law, 2, 2, worker="thread")
    run = experiment.run(asynchronous)
    asynchronous.close(wait=True)
    assert run.completed and run.n_dropped == 0
    # Every command is the inline schedule's on the run's own measurements.
    inline = MultiRateLaw(multirate_lqg(model, 1.0, 2, 2).law, 2, 2)
    inline.reset()
    expected = np.array([inline.step(y).copy() for y in run.residuals])
    np.testing.assert_allclose(run.arrays["command"], expected, rtol=1e-9, atol=1e-12)
    assert np.any(expected != 0.0)


def test_a_dead_process_worker_is_a_clear_error():
    from ttlqg.realtime.asynchronous import WorkerError

    model = _model()
    controller = Asynchronous(multirate_lqg(model, 1.0, 2, 2).law, 2, 2, worker="process")
    assert controller.wait_ready(60.0)
    controller._process.terminate()
    controller._process.join(5.0)
    assert not controller.wait_ready(1.0)
    with pytest.raises(WorkerError, match="ended"):
        for y in np.zeros((4, 2)):
            controller.step(y)
    controller.close()
