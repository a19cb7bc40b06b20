"""Every saved type round-trips through ``save``/``load`` (ttlqg.persistence), in JSON and HDF5.

One test per type: the object saved and loaded again has the same document, arrays equal
to the bit. Then the refusals: another schema, another version, a file that is not one.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import ttlqg as tt
from ttlqg import optics as op
from ttlqg.persistence import Document, read_document, to_jsonable
from ttlqg.tuning.closed_loop_design import TuningEvent
from ttlqg.tuning.evaluation import ReplayResult, TuneResult, replay_experiment, tune_controllers
from ttlqg.tuning.sweep import SweepResult

FS = 1000.0


def same(a, b) -> bool:
    """Equal documents: dicts and lists by item, arrays by value (NaN equal to NaN), the rest by ==."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        x, y = np.asarray(a), np.asarray(b)
        return x.shape == y.shape and np.array_equal(x, y, equal_nan=x.dtype.kind in "fc")
    return a == b


def round_trips(thing: Document, tmp_path, suffixes=(".json", ".h5")) -> None:
    for suffix in suffixes:
        path = thing.save(tmp_path / f"{type(thing).__name__}{suffix}")
        again = type(thing).load(path)
        assert type(again) is type(thing)
        assert same(again.to_dict(), thing.to_dict()), suffix
        assert json.loads(path.read_text())["schema"] == thing.SCHEMA if suffix == ".json" else True


@pytest.fixture(scope="module")
def series() -> np.ndarray:
    axes = [
        tt.AxisModel(tt.Atmosphere((1.6, -0.65), 0.05), (tt.Vibration(frequency, 0.01, 0.3),), 0.05, name)
        for frequency, name in ((40.0, "tip"), (65.0, "tilt"))
    ]
    plant = tt.DisturbanceModel(tuple(axes), FS).to_statespace(delay=1)
    return tt.simulate(plant, {"ol": tt.OpenLoop(2)}, 6000, seed=3)["ol"].residuals


@pytest.fixture(scope="module")
def small_setup() -> op.BenchSetup:
    config = op.BenchConfig(pupil_pixels=24, detector_pixels=64, seed=2)
    return op.bring_up(op.SimulatedBench(config), config, through="linearity", linearity_amplitude=0.3)


def test_disturbance_model(tmp_path, series):
    model = tt.identify(series, FS, refine=False).model
    round_trips(model, tmp_path)
    assert tt.DisturbanceModel.load(model.save(tmp_path / "m.json")) == model
    assert tt.DisturbanceModel.from_json(model.to_json()) == model


def test_identification_result_keeps_the_spectrum_and_the_covariances(tmp_path, series):
    result = tt.identify(series, FS, n_vibrations=2)
    round_trips(result, tmp_path)
    assert tt.IdentificationResult.load(result.save(tmp_path / "r.h5")) == result
    # The spectrum is the one fitted: the model's expected estimate follows it.
    assert result.spectrum.psd.shape == result.model_psd.shape == (result.spectrum.freqs.size, 2)
    ratio = np.median(result.model_psd / result.spectrum.psd, axis=0)
    assert np.all(np.abs(np.log(ratio)) < 0.2), ratio
    # The covariance is the fit's: its diagonal gives the model's noise standard error.
    for fit, axis in zip(result.fits, result.model.axes, strict=True):
        assert fit.covariance is not None and fit.covariance.shape == (len(fit.parameter_names),) * 2
        np.testing.assert_array_equal(fit.covariance, fit.covariance.T)
        assert np.all(np.linalg.eigvalsh(fit.covariance) > -1e-12 * np.abs(fit.covariance).max())
        noise = fit.parameter_names.index("noise sigma")
        np.testing.assert_allclose(np.sqrt(fit.covariance[noise, noise]) * axis.noise_sigma,
                                   axis.noise_sigma_stderr, rtol=1e-9)  # fmt: skip
    assert "frequency (Hz)" in result.report() and "adequacy" in result.report()


def test_bench_config_and_its_first_files_without_a_header(tmp_path):
    config = op.BenchConfig(seed=5, detector_pixels=128)
    round_trips(config, tmp_path, suffixes=(".json",))
    legacy = tmp_path / "old.json"
    fields = {key: value for key, value in config.to_dict().items() if key not in ("schema", "version",
                                                                                  "software_version")}  # fmt: skip
    legacy.write_text(json.dumps(fields))
    assert op.BenchConfig.load(legacy) == config


def test_bench_setup_alignment_calibration_linearity(tmp_path, small_setup):
    for part in (small_setup.alignment, small_setup.calibration, small_setup.linearity):
        round_trips(part, tmp_path)
    round_trips(small_setup, tmp_path, suffixes=(".h5",))
    again = op.BenchSetup.load(tmp_path / "BenchSetup.h5")
    image = op.SimulatedBench(small_setup.config).get_frame().image
    np.testing.assert_array_equal(again.calibration.measure(image), small_setup.calibration.measure(image))
    assert again.n_modes == len(small_setup.config.modes)


def test_simulation_and_replay_results(tmp_path, series):
    plant = tt.identify(series, FS, refine=False).model.to_statespace(delay=1)
    run = tt.simulate(plant, {"i": tt.Integrator(0.3)}, 500, seed=1)["i"]
    round_trips(run, tmp_path)
    replay = replay_experiment(series, FS, 1, n_vibrations=2, refine=False)
    round_trips(replay, tmp_path, suffixes=(".h5",))
    again = ReplayResult.load(replay.save(tmp_path / "replay.h5"))
    np.testing.assert_array_equal(again.runs["lqg"].residuals, replay.runs["lqg"].residuals)
    assert again.model == replay.model
    summary = ReplayResult.load(replay.save(tmp_path / "replay.json"))  # JSON: the scores, not the series
    assert summary.scores == json.loads(json.dumps(replay.scores)) and summary.runs == {}
    assert summary.config == replay.config and summary.config.options.n_vibrations == 2
    np.testing.assert_array_equal(summary.ratio_to_floor["lqg"], replay.ratio_to_floor["lqg"])


def test_a_replay_file_of_the_first_layout_still_loads(tmp_path, series):
    replay = replay_experiment(series, FS, 1, n_vibrations=2, refine=False)
    old = json.loads(json.dumps({**replay.header(), "scores": replay.scores}))
    config = old["scores"]["config"]
    del config["identify"]  # the first layout kept the three options replay forwarded, and no more
    config.update(n_vibrations=2, ar_order=2, refine=False)
    (tmp_path / "old.json").write_text(json.dumps({**old, "runs": {}}))
    loaded = ReplayResult.load(tmp_path / "old.json")
    assert loaded.config.options == tt.IdentifyOptions(n_vibrations=2, refine=False)
    assert loaded.rms["lqg"].tolist() == replay.rms["lqg"].tolist() and loaded.warnings == replay.warnings


def test_tune_result_rebuilds_its_controller(tmp_path, series):
    tuned = tune_controllers(series, FS, 1, n_vibrations=2, refine=False)
    round_trips(tuned, tmp_path, suffixes=(".json",))
    again = TuneResult.load(tuned.save(tmp_path / "tune.json"))
    assert again.winner == tuned.winner and again.model == tuned.model
    y = np.random.default_rng(5).standard_normal((50, 2))
    first = [tuned.controller.step(row).copy() for row in y]
    second = [again.controller.step(row).copy() for row in y]
    np.testing.assert_allclose(second, first, rtol=1e-12, atol=1e-15)


def test_sweep_result(tmp_path):
    import pandas as pd

    table = pd.DataFrame({"file": ["a.npy", "a.npy"], "delay": [1, 2], "controller": ["lqg", "lqg"],
                          "ratio_to_floor": [0.995, 1.01], "error": [None, "fit failed"]})  # fmt: skip
    result = SweepResult(table, tmp_path, computed=2, skipped=0, failed=1, seconds=1.5, workers=2)
    round_trips(result, tmp_path, suffixes=(".json",))
    again = SweepResult.load(result.save(tmp_path / "sweep.json"))
    pd.testing.assert_frame_equal(again.table, table)


def test_delay_estimate_and_tuning_event(tmp_path):
    rng = np.random.default_rng(2)
    estimate = tt.realtime.DelayEstimate(1.07, np.array([1.06, 1.08]), 0.01, rng.standard_normal((5, 2)),
                                         rng.random((5, 2)), 3000)  # fmt: skip
    round_trips(estimate, tmp_path)
    event = TuningEvent(1000, 1003, True, "predicted 5% less variance", "LQG (self-tuned)", (1.0, 2.0),
                        (3.0, float("inf")), None, {"schema": "ttlqg.disturbance_model"}, 500, 1, 0.4)  # fmt: skip
    document = json.loads(json.dumps(event.to_dict(), allow_nan=False))
    assert TuningEvent.from_dict(document) == event


def test_experiment_result(tmp_path):
    arrays = {"frame": np.arange(5), "residual": np.ones((5, 2)), "flags": np.zeros(5, dtype=np.uint8)}
    result = tt.realtime.ExperimentResult(arrays, "completed", {"controller": {"name": "x"}}, 100.0)
    result.save(tmp_path / "run.h5")
    again = tt.realtime.ExperimentResult.load(tmp_path / "run.h5")
    assert same(again.arrays, arrays) and again.metadata == result.metadata and again.fs == 100.0


def test_a_file_of_another_schema_or_version_is_a_named_error(tmp_path, series):
    model = tt.identify(series, FS, refine=False).model
    path = model.save(tmp_path / "model.json")
    with pytest.raises(tt.ParameterError, match=r"model\.json: not a ttlqg bench configuration: schema must be"):
        op.BenchConfig.load(path)
    document = json.loads(path.read_text())
    document["version"] = 7
    path.write_text(json.dumps(document))
    expected = r"model\.json: disturbance model version must be one of \[1, 2\], got 7"
    with pytest.raises(tt.ParameterError, match=expected):
        tt.DisturbanceModel.load(path)
    path.write_text("[1, 2]")
    with pytest.raises(tt.ParameterError, match="is a JSON object, got list"):
        tt.DisturbanceModel.load(path)
    path.write_bytes(b"\x89HDF\r\n\x1a\n not really")
    with pytest.raises(tt.ParameterError, match="not a readable ttlqg"):
        tt.DisturbanceModel.load(path)
    with pytest.raises(FileNotFoundError, match=r"missing\.json"):
        read_document(tmp_path / "missing.json")


def test_a_file_missing_a_field_or_with_a_field_of_the_wrong_form_is_a_named_error(tmp_path, small_setup):
    path = small_setup.alignment.save(tmp_path / "alignment.json")
    document = json.loads(path.read_text())
    del document["fine"]
    path.write_text(json.dumps(document))
    with pytest.raises(tt.ParameterError, match=r"alignment\.json: not a complete ttlqg alignment: field 'fine'"):
        op.AlignmentResult.load(path)
    document = json.loads(small_setup.linearity.save(tmp_path / "linearity.json").read_text())
    document["response"] = "not numbers"
    path.write_text(json.dumps(document))
    with pytest.raises(tt.ParameterError, match="field 'response' must be an array of numbers"):
        op.LinearityResult.load(path)


def test_the_one_encoder():
    assert to_jsonable({"a": np.float32(1.5), "b": (np.arange(2), None), 3: np.bool_(True)}) == {
        "a": 1.5, "b": [[0, 1], None], "3": True}  # fmt: skip
    with pytest.raises(TypeError, match="cannot write object"):
        to_jsonable(object())
    assert to_jsonable(object(), lenient=True).startswith("<object")
