"""ttlqg inside pyRTC: the Kalman predictor against the LQG it stands for, the registered plugin, pyRTC's loop.

The predictor's defining property is tested first, without pyRTC: fed the pseudo-open loop,
its ``h``-step prediction is minus the command of :class:`ttlqg.LQG` at delay ``h`` closed
on the same disturbance, to rounding, and its error has the variance it predicts. The
plugin and the synthetic loop need pyRTC (the ``pyrtc`` extra) and skip without it.
"""

from __future__ import annotations

import copy
import logging

import numpy as np
import pytest

import ttlqg as tt
from ttlqg.errors import ParameterError, ShapeError
from ttlqg.integrations.model_predictor import DisturbancePredictor, PredictorBlock

FS = 1000.0


def _axis(frequency: float, name: str, noise: float = 0.2) -> tt.AxisModel:
    return tt.AxisModel(tt.Atmosphere((0.95,), 0.1),
                        (tt.Vibration(frequency, 0.01, 0.5), tt.Vibration(2.3 * frequency, 0.005, 0.2)),
                        noise, name=name)  # fmt: skip


MODEL = tt.DisturbanceModel(axes=(_axis(40.0, "tip"), _axis(55.0, "tilt")), fs=FS)


def _open_loop(model: tt.DisturbanceModel, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(disturbance C x_k, measured z_k = C x_k + v_k) of the model, from its stationary start."""
    run = tt.simulate(model.to_statespace(delay=1), {"open": tt.OpenLoop(model.n_axes)}, n, seed=seed)["open"]
    return run.noiseless_residuals, run.residuals


@pytest.mark.parametrize("horizon", [1, 2, 3])
def test_the_predictor_is_the_lqg_at_that_delay_fed_the_pseudo_open_loop(horizon):
    _, z = _open_loop(MODEL, 3000, seed=horizon)
    predictor = DisturbancePredictor([PredictorBlock(MODEL, (0, 1), (0.0, 0.0))], n_modes=2, horizon=horizon)
    lqg = tt.LQG.from_model(MODEL, delay=horizon)
    commands = np.zeros_like(z)
    predictions = np.zeros_like(z)
    for k in range(z.shape[0]):
        # The loop of ttlqg.models: y_k = z_k + u_{k-h}, the LQG's own commands applied.
        commands[k] = lqg.step(z[k] + (commands[k - horizon] if k >= horizon else 0.0))
        predictor.update(z[k])
        predictions[k] = predictor.predict()
    scale = np.abs(predictions).max()
    assert scale > 1.0
    np.testing.assert_allclose(predictions, -commands, rtol=0, atol=1e-10 * scale)


def test_the_achieved_prediction_error_is_the_predicted_variance():
    horizon, n = 2, 40_000
    disturbance, z = _open_loop(MODEL, n, seed=11)
    predictor = DisturbancePredictor([PredictorBlock(MODEL, (0, 1), (0.0, 0.0))], n_modes=2, horizon=horizon)
    predictions = np.empty_like(z)
    for k in range(n):
        predictor.update(z[k])
        predictions[k] = predictor.predict()
    error = disturbance[horizon:] - predictions[:-horizon]
    achieved = error[2000:].var(axis=0)  # past the filter's start from zero
    predicted = predictor.error_variance()
    # The 2-step error is MA(1): the relative standard error of its variance over 38 000
    # samples is about 1%; 5% is five of them.
    np.testing.assert_allclose(achieved, predicted, rtol=0.05)
    assert np.all(predicted < np.var(disturbance, axis=0))


def test_blocks_stack_and_the_mean_is_restored():
    one = tt.DisturbanceModel(axes=(_axis(30.0, "mode"),), fs=FS)
    stacked = DisturbancePredictor([PredictorBlock(MODEL, (0, 2), (1.0, -2.0)), PredictorBlock(one, (3,), (0.5,))],
                                   n_modes=5, horizon=2)  # fmt: skip
    alone = DisturbancePredictor([PredictorBlock(one, (0,), (0.5,))], n_modes=1, horizon=2)
    _, z = _open_loop(MODEL, 200, seed=3)
    for k in range(200):
        pol = np.array([z[k, 0] + 1.0, 7.0, z[k, 1] - 2.0, z[k, 0] + 0.5, -3.0])
        stacked.update(pol)
        alone.update(pol[3:4])
    prediction = stacked.predict()
    assert prediction[1] == 0.0 and prediction[4] == 0.0  # modes in no block
    np.testing.assert_allclose(prediction[3], alone.predict()[0], rtol=1e-12)
    assert stacked.n_states == MODEL.to_statespace().n_states + one.to_statespace().n_states
    # From a zero state with zero-mean input the prediction is the mean.
    stacked.reset()
    stacked.update(np.array([1.0, 0.0, -2.0, 0.5, 0.0]))
    np.testing.assert_allclose(stacked.predict()[[0, 2, 3]], [1.0, -2.0, 0.5], atol=1e-12)


def test_a_frame_allocates_nothing_and_the_prediction_is_read_only():
    predictor = DisturbancePredictor([PredictorBlock(MODEL, (0, 1), (0.0, 0.0))], n_modes=2, horizon=2)
    pol = np.array([0.1, -0.2], dtype=np.float32)  # pyRTC's modes are float32
    predictor.update(pol)
    first = predictor.predict()
    predictor.update(pol)
    second = predictor.predict()
    assert np.shares_memory(first, second)  # one buffer
    with pytest.raises(ValueError, match="read-only"):
        second[0] = 1.0


def test_bad_blocks_and_measurements_are_refused():
    block = PredictorBlock(MODEL, (0, 1), (0.0, 0.0))
    with pytest.raises(ParameterError, match="one block only"):
        DisturbancePredictor([block, PredictorBlock(MODEL, (1, 2), (0.0, 0.0))], n_modes=3, horizon=1)
    with pytest.raises(ParameterError, match=r"in \[0, 2\)"):
        DisturbancePredictor([PredictorBlock(MODEL, (0, 2), (0.0, 0.0))], n_modes=2, horizon=1)
    with pytest.raises(ShapeError, match="one entry per model axis"):
        DisturbancePredictor([PredictorBlock(MODEL, (0,), (0.0,))], n_modes=2, horizon=1)
    with pytest.raises(ParameterError, match="horizon"):
        DisturbancePredictor([block], n_modes=2, horizon=0)
    with pytest.raises(ParameterError, match="at least one"):
        DisturbancePredictor([], n_modes=2, horizon=1)
    predictor = DisturbancePredictor([block], n_modes=2, horizon=1)
    with pytest.raises(ShapeError, match=r"pol must have shape \(2,\)"):
        predictor.update(np.zeros(3))


# ---------------------------------------------------------------------------------------
# The pyRTC plugin

pyrtc_predictive = pytest.importorskip("pyrtc.predictive", reason="pyRTC (the pyrtc extra) is not installed")
plugin = pytest.importorskip("ttlqg.integrations.pyrtc")


def _fitted(conf: dict, pol: np.ndarray):
    predictor = pyrtc_predictive.make_predictor(conf, pol.shape[1])
    return predictor.fit(pol)


@pytest.fixture(scope="module")
def training():
    """Eight seconds of the model's pseudo-open loop, tip and tilt, and four more modes of AR(1)."""
    _, z = _open_loop(MODEL, 8000, seed=21)
    rng = np.random.default_rng(22)
    others = np.zeros((8000, 4))
    for k in range(1, 8000):
        others[k] = 0.9 * others[k - 1] + rng.standard_normal(4)
    return np.hstack([z, others + 0.1 * rng.standard_normal((8000, 4))])


def test_the_plugin_is_registered_and_maps_pyrtcs_horizon_onto_ttlqgs_delay(training):
    assert plugin.PREDICTOR_NAME in pyrtc_predictive.available_predictors()
    # What pyRTC's Loop.configure_predictor builds from `predictor: {type: ttlqg, delay_frames: 2, fs: ...}`:
    # horizon defaults to delay_frames, and make_predictor drops the loop-level keys.
    conf = {"type": "ttlqg", "delay_frames": 2, "horizon": 2, "fs": FS, "gain": 1.0, "fit_frames": 8000}
    predictor = _fitted(conf, training[:, :2])
    assert isinstance(predictor, plugin.TtlqgPredictor) and predictor.horizon == 2
    predictor.reset()  # from a zero state, as the LQG below
    model = predictor.identification.model
    lqg = tt.LQG.from_model(model, delay=2)
    _, z = _open_loop(MODEL, 500, seed=5)
    commands = np.zeros_like(z)
    for k in range(z.shape[0]):
        commands[k] = lqg.step(z[k] - predictor.filter.blocks[0].mean + (commands[k - 2] if k >= 2 else 0.0))
        predictor.update(z[k])
        prediction = predictor.predict() - np.array(predictor.filter.blocks[0].mean)
        np.testing.assert_allclose(prediction, -commands[k], atol=1e-9 * max(1.0, np.abs(commands[k]).max()))


def test_before_a_fit_it_is_pyrtcs_persistence():
    predictor = pyrtc_predictive.make_predictor({"type": "ttlqg", "fs": FS}, 3)
    assert not predictor.fitted
    predictor.update(np.array([1.0, -2.0, 3.0], dtype=np.float32))
    np.testing.assert_array_equal(predictor.predict(), [1.0, -2.0, 3.0])


def test_other_modes_go_to_the_named_pyrtc_predictor(training):
    predictor = _fitted({"type": "ttlqg", "fs": FS, "horizon": 1, "others": "ar_kalman"}, training)
    reference = pyrtc_predictive.make_predictor({"type": "ar_kalman", "horizon": 1}, 4).fit(training[:, 2:])
    assert predictor.filter.blocks[0].modes == (0, 1) and len(predictor.filter.blocks) == 1
    predictor.reset()  # both from a zero state
    for row in training[-50:]:
        predictor.update(row)
        reference.update(row[2:])
    np.testing.assert_allclose(predictor.predict()[2:], reference.predict(), rtol=1e-12)


def test_other_modes_may_have_a_ttlqg_model_each(training):
    conf = {"type": "ttlqg", "fs": FS, "horizon": 1, "others": "ttlqg", "n_vibrations": 0, "choose": False}
    predictor = _fitted(conf, training[:, :4])
    assert [block.modes for block in predictor.filter.blocks] == [(0, 1), (2,), (3,)]
    # An AR(1) mode at 0.9 with noise: the model's one-step error is below the mode's variance.
    variance = predictor.filter.error_variance()
    assert np.all(variance[2:] < 0.5 * training[:, 2:4].var(axis=0))


def test_the_identification_goes_to_pyrtcs_logger(training, caplog):
    with caplog.at_level(logging.INFO, logger="pyrtc.predictive.ttlqg"):
        _fitted({"type": "ttlqg", "fs": FS, "horizon": 2}, training[:, :2])
    text = "\n".join(record.getMessage() for record in caplog.records if record.name == "pyrtc.predictive.ttlqg")
    assert "ttlqg identification of modes (0, 1)" in text and "axis tip" in text
    assert "predicted residual RMS" in text


@pytest.mark.parametrize(
    ("conf", "match"),
    [
        ({}, "predictor.fs"),
        ({"fs": -5.0}, "predictor.fs"),
        ({"fs": FS, "tip_tilt_modes": [0, 0]}, "tip_tilt_modes"),
        ({"fs": FS, "tip_tilt_modes": [0, 9]}, "tip_tilt_modes"),
        ({"fs": FS, "others": "no_such_predictor"}, "unknown predictor type"),
        ({"fs": FS, "others": "ttlqg_"}, "unknown predictor type"),
        ({"fs": FS, "others": {"type": "ttlqg"}}, "predictor.others"),
    ],
)
def test_a_bad_config_is_refused_when_the_loop_is_built(conf, match):
    with pytest.raises(ValueError, match=match):
        pyrtc_predictive.make_predictor({"type": "ttlqg", **conf}, 4)


def test_too_short_a_record_is_refused(training):
    predictor = pyrtc_predictive.make_predictor({"type": "ttlqg", "fs": FS}, 2)
    with pytest.raises(ValueError, match="at least 256 frames"):
        predictor.fit(training[:100, :2])
    with pytest.raises(ValueError, match=r"shape \(num_frames, 2\)"):
        predictor.fit(training[:, :3])


def test_scattered_modes_are_gathered_and_scattered_back(training):
    # Tip and tilt as modes 1 and 3, the others (0 and 2) left to ar_kalman: neither run is a slice.
    data = training[:, [2, 0, 3, 1]]
    conf = {"type": "ttlqg", "fs": FS, "horizon": 1, "tip_tilt_modes": [1, 3], "others": "ar_kalman"}
    predictor = _fitted(conf, data)
    tip_tilt = _fitted({"type": "ttlqg", "fs": FS, "horizon": 1, "tip_tilt_modes": [0, 1]}, data[:, [1, 3]])
    kalman = pyrtc_predictive.make_predictor({"type": "ar_kalman", "horizon": 1}, 2).fit(data[:, [0, 2]])
    predictor.reset()
    tip_tilt.reset()
    for row in data[-50:]:
        predictor.update(row.astype(np.float32))
        tip_tilt.update(row[[1, 3]].astype(np.float32))
        kalman.update(row[[0, 2]].astype(np.float32))
    prediction = predictor.predict()
    np.testing.assert_allclose(prediction[[1, 3]], tip_tilt.predict(), rtol=1e-9)
    np.testing.assert_allclose(prediction[[0, 2]], kalman.predict(), rtol=1e-6)


def test_a_pyrtc_config_names_the_loop_through_ttlqg():
    # `class_name: ttlqg.integrations.pyrtc.Loop` resolves, in any process, to pyRTC's own Loop,
    # importing this module on the way: which registers the predictor before the loop builds it.
    from pyrtc.component_loading import resolve_class_symbol
    from pyrtc.loop import Loop

    assert resolve_class_symbol("ttlqg.integrations.pyrtc.Loop") is Loop


def _drift(n: int, fs: float = 200.0, seed: int = 0) -> np.ndarray:
    """pyRTC's kind of drift: two slow sinusoids per mode, nearly noiseless (a model class ttlqg's lines miss)."""
    t = np.arange(n) / fs
    rng = np.random.default_rng(seed)
    columns = [a * (np.sin(2 * np.pi * f * t + p) + 0.35 * np.cos(2 * np.pi * (0.37 * f + 0.11) * t))
               for a, f, p in ((0.3, 1.2, 0.3), (0.2, 1.5, 1.3))]  # fmt: skip
    return np.column_stack(columns) + 1e-3 * rng.standard_normal((n, 2))


def test_the_window_predictor_is_the_ar_predictors_own_errors():
    data = _drift(3000)
    fitted = tt.fit_ridge_predictor(data[:2000], 2)
    from ttlqg.integrations.model_predictor import WindowPredictor

    window = WindowPredictor(fitted, (0, 1), n_modes=2)
    predictions = np.empty_like(data)
    for k, row in enumerate(data):
        window.update(row)
        predictions[k] = window.predict()
    expected = fitted.errors(data)  # row i: sample order - 1 + 2 + i
    start = fitted.order - 1
    errors = data[start + 2 :] - predictions[start:-2]
    np.testing.assert_allclose(errors, expected, rtol=0, atol=1e-10 * np.abs(data).max())


def test_an_inadequate_model_gives_way_to_the_data_driven_predictor():
    data = _drift(4096)
    conf = {"type": "ttlqg", "fs": 200.0, "horizon": 2}
    chosen = _fitted(conf, data[:2048])
    kept = _fitted({**conf, "choose": False}, data[:2048])
    assert chosen.choice == "data-driven" and kept.choice == "model"
    assert chosen.filter is None and kept.filter is not None
    errors = {}
    for name, predictor in (("chosen", chosen), ("kept", kept)):
        predictions = np.empty_like(data)
        for k, row in enumerate(data):
            predictor.update(row)
            predictions[k] = predictor.predict()
        errors[name] = np.mean((data[2048 + 2 :] - predictions[2048:-2]) ** 2)  # after the fit: held back
    assert errors["chosen"] < 0.8 * errors["kept"], errors


def test_a_fit_leaves_the_state_that_pyrtcs_replay_continues():
    # pyRTC's fit_predictor replays the record's last 64 frames into the fitted predictor; after
    # that its state must be the one of a predictor that saw the whole record, frame by frame.
    data = _drift(6000)
    record = data[:4000]
    fitted = _fitted({"type": "ttlqg", "fs": 200.0, "horizon": 2}, record)
    assert fitted.choice == "data-driven"  # a window of many lags: the case a cold start would break
    for row in record[-plugin.PYRTC_REPLAY :]:
        fitted.update(row)
    streamed = copy.deepcopy(fitted)  # a copy keeps its buffers and views together
    streamed.reset()
    for row in record:
        streamed.update(row)
    for row in data[4000:4100]:
        np.testing.assert_allclose(fitted.predict(), streamed.predict(), rtol=0, atol=1e-12)
        fitted.update(row)
        streamed.update(row)
