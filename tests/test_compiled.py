"""The compiled loop path: its controller steps against the Python classes, and real-time runs on it.

The Python classes are the reference (ttlqg.realtime.compiled's module docstring): over long
random sequences of measurements, drops, intervals and delay modes, both give the same
commands to 1e-12 (relative to the largest command), and the object stands where the
compiled steps left it.
"""

from __future__ import annotations

import numpy as np
import pytest

import ttlqg as tt
from ttlqg.errors import ParameterError
from ttlqg.markov_delay import MarkovDelay

pytest.importorskip("numba")
from ttlqg.realtime.compiled import compiled_form, loop_path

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
