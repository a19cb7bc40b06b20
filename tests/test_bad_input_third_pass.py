"""The bad-input contract, third pass (issue 46): the newer classes' API misuse is a typed error naming the argument.

Items 10-12 of the issue: each case refused before any state moves, so the next good call
gives what it would have given.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import ttlqg as tt
from ttlqg.errors import ParameterError, ShapeError
from ttlqg.markov_delay import MarkovDelay


def _model() -> tt.DisturbanceModel:
    axis = tt.AxisModel(tt.Atmosphere((0.95,), 0.003), (), 0.002)
    return tt.DisturbanceModel((axis, tt.AxisModel(tt.Atmosphere((0.9,), 0.003), (), 0.002, name="tilt")), fs=100.0)


@pytest.mark.parametrize("mode", [-1, 2, 5, 1.5, True, "1", None])
def test_a_mode_dependent_step_in_a_mode_the_chain_has_not_is_refused(mode):
    controller = tt.ModeDependentLQG.from_model(_model(), MarkovDelay.two_modes((1.0, 2.0), 0.2, 0.5))
    twin = tt.ModeDependentLQG.from_model(_model(), MarkovDelay.two_modes((1.0, 2.0), 0.2, 0.5))
    y = np.array([0.01, -0.02])
    with pytest.raises(ParameterError, match=r"mode must be a delay mode 0\.\.1 of the chain") as refused:
        controller.step_mode(y, mode)
    assert ("step() steps in the current mode" in str(refused.value)) == (mode == -1)
    np.testing.assert_array_equal(controller.step_mode(y, 1), twin.step_mode(y, 1))  # nothing moved
    assert np.array_equal(controller.step_mode(y, np.int64(0)), twin.step_mode(y, 0))  # numpy integers are modes


def test_a_measurement_of_the_wrong_shape_is_refused_not_spread_over_the_axes():
    chain = MarkovDelay.two_modes((1.0, 2.0), 0.2, 0.5)
    jump = tt.ModeDependentLQG.from_model(_model(), chain)
    timed = tt.TimingAwareLQG(tt.TimedPlant(_model(), 1))
    for bad in (np.array([0.01]), np.zeros(3), np.zeros((2, 1)), 0.01):
        with pytest.raises(ShapeError, match=r"y must have shape \(2,\)"):
            jump.step_mode(bad, 0)
        with pytest.raises(ShapeError, match=r"y must have shape \(2,\)"):
            timed.step_timed(bad, 0.01)


@pytest.mark.parametrize("dt", [-0.01, 0.0, math.nan, math.inf, -math.inf, "0.01", None, True])
def test_a_timed_step_over_an_interval_that_is_not_one_is_refused(dt):
    controller, twin = (tt.TimingAwareLQG(tt.TimedPlant(_model(), 1)) for _ in range(2))
    y = np.array([0.01, -0.02])
    with pytest.raises(ParameterError, match=r"dt must be the frame's interval, a positive finite number of seconds"):
        controller.step_timed(y, dt)
    with pytest.raises(ParameterError, match=r"dt must be the frame's interval"):
        controller.predict_timed(dt)
    np.testing.assert_array_equal(controller.step_timed(y, 0.012), twin.step_timed(y, 0.012))  # nothing moved


def test_a_delay_chain_of_flags_text_or_the_wrong_count_is_refused_with_its_argument():
    with pytest.raises(ParameterError, match="share must be a real number"):
        MarkovDelay.two_modes((1, 2), "0.3")
    with pytest.raises(ParameterError, match="persistence must be a real number"):
        MarkovDelay.two_modes((1, 2), 0.3, True)
    with pytest.raises(ParameterError, match="delays must be the two modes' delays"):
        MarkovDelay.two_modes((1, 2, 3), 0.3)
    for delays in ((True, 2), ("1", 2), (1, None)):
        with pytest.raises(ParameterError, match="delays must be numbers of frames"):
            MarkovDelay(delays, np.eye(2))
    chain = MarkovDelay((np.float64(1.0), 2), np.eye(2))  # numpy numbers are numbers
    assert chain.delays == (1.0, 2.0)


def _duplicated(text: str, key: str, value: str) -> str:
    """The JSON text with ``"key": value`` named a second time right after its first appearance."""
    import re

    match = re.search(rf'"{key}":\s*[^,}}\]]+', text)
    assert match, key
    return text[: match.end()] + f', "{key}": {value}' + text[match.end():]


def test_a_file_that_names_a_key_twice_is_refused_naming_the_key(tmp_path):
    """Issue 46 item 2: the last of two keys won silently ("fs": 100 then 1000 read a 1000 Hz model)."""
    from ttlqg.controller_file import load_controller, save_controller

    model = _model()
    path = tmp_path / "model.json"
    model.save(path)
    path.write_text(_duplicated(path.read_text(), "fs", "1000.0"))
    with pytest.raises(ParameterError, match=r"model.json: the key 'fs' appears twice in one object"):
        tt.DisturbanceModel.load(path)
    with pytest.raises(ParameterError, match=r"the key 'fs' appears twice"):
        tt.DisturbanceModel.from_json(path.read_text())
    chain = tmp_path / "chain.json"
    MarkovDelay.two_modes((1.0, 2.0), 0.2, 0.5, fs=100.0).save(chain)
    chain.write_text(_duplicated(chain.read_text(), "fs", "1000.0"))
    with pytest.raises(ParameterError, match=r"the key 'fs' appears twice"):
        MarkovDelay.load(chain)
    controller = tmp_path / "controller.json"
    save_controller(controller, tt.Integrator(0.4), delay=1, fs=100.0)
    controller.write_text(_duplicated(controller.read_text(), "kind", '"integrator"'))
    with pytest.raises(ParameterError, match=r"the key 'kind' appears twice"):
        load_controller(controller)


def test_every_json_reader_refuses_a_duplicated_key_at_any_depth():
    import json

    from ttlqg.persistence import DuplicateKeyError, loads

    assert loads('{"a": 1, "b": {"c": [1, {"d": 2}]}}') == {"a": 1, "b": {"c": [1, {"d": 2}]}}
    for text, key in (('{"a": 1, "a": 2}', "a"), ('{"b": {"c": 1, "c": 1}}', "c"), ('[{"d": 1, "d": 2}]', "d")):
        with pytest.raises(DuplicateKeyError) as refused:
            loads(text)
        assert refused.value.key == key and json.loads(text)  # the standard reader kept the last, silently


def test_a_self_tuning_loop_that_would_re_tune_every_frame_or_hold_gigabytes_is_refused_at_once():
    """Issue 46 item 8: interval=1e-9 (0 frames) re-tuned every frame forever; window=1e9 s raised a raw MemoryError."""
    from ttlqg.tuning.self_tuning import MAX_WINDOW_FRAMES

    with pytest.raises(ParameterError, match=r"interval must be at least one frame \(0\.01 s at 100 Hz"):
        tt.SelfTuning(100.0, 1.0, interval=1e-9, window=10.0)
    for window in (1e9, 1e6, (MAX_WINDOW_FRAMES + 100) / 100.0):
        with pytest.raises(ParameterError, match=rf"window must hold at most {MAX_WINDOW_FRAMES} frames"):
            tt.SelfTuning(100.0, 1.0, interval=10.0, window=window)
    assert tt.SelfTuning(100.0, 1.0, interval=0.01, window=10.0).interval == 0.01  # one frame: allowed
