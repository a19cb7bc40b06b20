"""Pseudo-open-loop reconstruction and the ttlqg command end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner
from tests.data_paths import KECK_CENTROIDS, KECK_COMMANDS, KECK_POL, SEAL_OPEN_LOOP, requires_shared_data

import ttlqg as tt
from ttlqg.cli import cli


@requires_shared_data
def test_keck_pseudo_open_loop_matches_the_provided_file_to_float32():
    residuals, commands = tt.read_telemetry(KECK_CENTROIDS), tt.read_telemetry(KECK_COMMANDS)
    provided = np.load(KECK_POL)
    rebuilt = tt.pseudo_open_loop(residuals, commands, delay=1)
    assert rebuilt.shape == provided.shape
    # The file was written in float32: rounding our float64 sum to float32 gives it exactly,
    # and the unrounded sum is within one float32 rounding of it.
    np.testing.assert_array_equal(rebuilt.astype(np.float32), provided)
    spacing = np.spacing(np.abs(provided).astype(np.float32)).astype(float)
    assert np.all(np.abs(rebuilt - provided) <= spacing)


def test_pseudo_open_loop_inverts_replay(rng):
    open_loop = rng.standard_normal((500, 2))
    run = tt.replay(open_loop, {"i": tt.Integrator(0.4)}, delay=2)["i"]
    rebuilt = tt.pseudo_open_loop(run.residuals, run.commands, 2, commands_add=True)
    np.testing.assert_allclose(rebuilt, open_loop[2:], atol=1e-12)
    # In the AO-telemetry convention the recorded correction is minus the corrector position.
    np.testing.assert_allclose(tt.pseudo_open_loop(run.residuals, -run.commands, 2), open_loop[2:], atol=1e-12)


def test_pseudo_open_loop_errors(rng):
    with pytest.raises(tt.ShapeError, match="commands must have the shape"):
        tt.pseudo_open_loop(np.zeros((10, 2)), np.zeros((9, 2)), 1)
    with pytest.raises(tt.ParameterError, match="delay must be an integer"):
        tt.pseudo_open_loop(np.zeros((10, 2)), np.zeros((10, 2)), -1)


@requires_shared_data
def test_cli_pol(tmp_path):
    output = tmp_path / "pol.npy"
    result = CliRunner().invoke(
        cli,
        [
            "pol",
            "--residuals",
            str(KECK_CENTROIDS),
            "--commands",
            str(KECK_COMMANDS),
            "--delay",
            "1",
            "-o",
            str(output),
        ],
    )
    assert result.exit_code == 0, result.output
    np.testing.assert_array_equal(np.load(output).astype(np.float32), np.load(KECK_POL))


@requires_shared_data
def test_cli_identify_writes_model_and_figure(tmp_path):
    model_path, figure = tmp_path / "model.json", tmp_path / "fit.png"
    result = CliRunner().invoke(
        cli,
        [
            "identify",
            str(SEAL_OPEN_LOOP),
            "--fs",
            "100",
            "--n-vibrations",
            "auto",
            "-o",
            str(model_path),
            "--plot",
            str(figure),
        ],
    )
    assert result.exit_code == 0, result.output
    model = tt.DisturbanceModel.load(model_path)
    assert model.fs == 100.0 and model.n_axes == 2
    assert "frequency (Hz)" in result.output and "atmosphere AR(2)" in result.output
    assert figure.stat().st_size > 10_000


@requires_shared_data
def test_cli_replay_json_schema(tmp_path):
    output = tmp_path / "result.json"
    result = CliRunner().invoke(cli, ["replay", str(SEAL_OPEN_LOOP), "--fs", "100", "--delay", "1", "-o", str(output)])
    assert result.exit_code == 0, result.output
    document = json.loads(output.read_text())
    assert document["schema"] == "ttlqg.replay" and document["runs"] == {}
    data = document["scores"]
    assert set(data["rms"]) == {"openloop", "integrator", "lqg", "predictive"}
    assert all(len(values) == 2 for values in data["rms"].values()) and len(data["floor"]) == 2
    assert data["config"]["delay"] == 1 and data["model"]["schema"] == "ttlqg.disturbance_model"


def test_cli_rejects_bad_options(tmp_path, rng):
    path = tmp_path / "x.npy"
    np.save(path, rng.standard_normal((2000, 2)))
    runner = CliRunner()
    result = runner.invoke(cli, ["identify", str(path), "--fs", "1000", "--n-vibrations", "lots"])
    assert result.exit_code == 2 and "auto" in result.output
    result = runner.invoke(cli, ["replay", str(path), "--fs", "1000", "--delay", "0"])
    assert result.exit_code == 2 and result.output.startswith("error: ") and "delay" in result.output
