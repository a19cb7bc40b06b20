"""AO Telemetry (AOT) files in: ttlqg's own exports and files another tool would write read to one series."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

import ttlqg as tt
from ttlqg.cli import cli
from ttlqg.realtime.telemetry import ExperimentResult
from ttlqg.telemetry.aot import export_aot

aotpy = pytest.importorskip("aotpy")

FS = 200.0
N = 3000


def _closed_loop(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """An open-loop series and a closed loop on it: ttlqg's convention, y_k = ol_k + u_{k-1}."""
    rng = np.random.default_rng(seed)
    open_loop = np.cumsum(rng.standard_normal((N, 2)), axis=0) * 0.01 + 0.02 * rng.standard_normal((N, 2))
    residual, command = np.empty_like(open_loop), np.zeros_like(open_loop)
    position = np.zeros(2)
    for k in range(N):
        residual[k] = open_loop[k] + position  # the command of frame k - 1 acts now
        command[k] = position - 0.4 * residual[k]
        position = command[k]
    return open_loop, residual, command


def _ttlqg_export(tmp_path, residual, command):
    arrays = {
        "frame": np.arange(N),
        "exposure_start_ns": np.round(np.arange(N) * 1e9 / FS).astype(np.int64),
        "measurement": np.column_stack([residual, np.zeros((N, 3))]),
        "command": command,
    }
    path = tmp_path / "ttlqg.fits"
    export_aot(ExperimentResult(arrays, "completed", {}, FS), path)
    return path


def _other_tool(tmp_path, residual, correction, *, loops=("tip/tilt",), stamps=True, rate=FS, delay=1.0, name="o"):
    """An AOT file as another tool writes it: AO convention (the correction subtracts), no ttlqg metadata."""
    time = aotpy.Time("frames", timestamps=(np.arange(N) / FS).tolist()) if stamps else None
    system = aotpy.AOSystem(ao_mode="SCAO", name="another RTC")
    system.main_telescope = aotpy.MainTelescope("telescope")
    source = aotpy.NaturalGuideStar("star")
    system.sources = [source]
    system.wavefront_sensors, system.wavefront_correctors, system.loops = [], [], []
    for index, kind in enumerate(loops):
        sensor = aotpy.ShackHartmann(
            f"wfs{index}",
            source=source,
            n_valid_subapertures=1,
            measurements=aotpy.Image(f"slopes{index}", data=residual[:, :, None], time=time),
        )
        if kind == "tip/tilt":
            corrector = aotpy.TipTiltMirror(f"ttm{index}", telescope=system.main_telescope)
        else:
            corrector = aotpy.DeformableMirror(f"dm{index}", telescope=system.main_telescope, n_valid_actuators=2)
        system.wavefront_sensors.append(sensor)
        system.wavefront_correctors.append(corrector)
        system.loops.append(
            aotpy.ControlLoop(
                f"loop{index}",
                input_sensor=sensor,
                commanded_corrector=corrector,
                commands=aotpy.Image(f"commands{index}", data=correction, time=time),
                framerate=rate,
                delay=delay,
                closed=True,
            )
        )
    path = tmp_path / f"{name}.fits"
    system.write_to_file(str(path))
    return path


def test_ttlqg_exports_and_another_tools_file_read_back_to_the_same_open_loop(tmp_path):
    open_loop, residual, command = _closed_loop()
    ours = _ttlqg_export(tmp_path, residual, command)
    theirs = _other_tool(tmp_path, residual, -command)  # their correction is minus our corrector position
    expected = open_loop[1:]  # pol exists from frame `delay` on
    for path in (ours, theirs):
        data, fs = tt.telemetry.read_telemetry_and_rate(path)
        assert fs == pytest.approx(FS)
        np.testing.assert_allclose(data, expected, atol=1e-12)
        np.testing.assert_allclose(tt.read_telemetry(path), expected, atol=1e-12)


def test_the_cli_takes_the_rate_from_an_aot_file_and_refuses_a_contradiction(tmp_path):
    _, residual, command = _closed_loop()
    path = _ttlqg_export(tmp_path, residual, command)
    result = CliRunner().invoke(cli, ["identify", str(path), "--no-refine", "-o", str(tmp_path / "m.json")])
    assert result.exit_code == 0, result.output
    assert tt.DisturbanceModel.load(tmp_path / "m.json").fs == pytest.approx(FS)
    result = CliRunner().invoke(cli, ["replay", str(path), "--fs", "100", "--delay", "1"])
    assert result.exit_code == 2 and "disagrees with ttlqg.fits's own frame rate 200 Hz" in result.stderr
    result = CliRunner().invoke(cli, ["pol", "--residuals", str(path), "-o", str(tmp_path / "pol.npy")])
    assert result.exit_code == 0, result.output
    np.testing.assert_allclose(np.load(tmp_path / "pol.npy"), tt.read_telemetry(path))
    plain = tmp_path / "plain.npy"
    np.save(plain, residual)
    result = CliRunner().invoke(cli, ["identify", str(plain)])
    assert result.exit_code == 2 and "--fs is required for plain.npy" in result.stderr


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"loops": ("dm",)}, r"no tip/tilt loop .*loop0 \(DeformableMirror\)"),
        ({"loops": ("tip/tilt", "tip/tilt")}, r"2 tip/tilt loops \['loop0', 'loop1'\]"),
        ({"stamps": False}, "no timestamps"),
        ({"rate": 150.0}, "declares 150 Hz but its timestamps say 200 Hz"),
        ({"delay": None}, "no loop delay"),
    ],
)
def test_aot_files_that_cannot_give_a_tip_tilt_series_say_why(tmp_path, options, match):
    _, residual, command = _closed_loop()
    path = _other_tool(tmp_path, residual, -command, **options)
    with pytest.raises(tt.TelemetryFormatError, match=match):
        tt.read_telemetry(path)


def test_a_named_loop_and_a_given_delay_choose_among_several(tmp_path):
    open_loop, residual, command = _closed_loop()
    path = _other_tool(tmp_path, residual, -command, loops=("tip/tilt", "tip/tilt"), delay=None)
    data, _ = tt.telemetry.read_telemetry_and_rate(path, dataset="loop1", loop_delay=1)
    np.testing.assert_allclose(data, open_loop[1:], atol=1e-12)
    with pytest.raises(tt.TelemetryFormatError, match="no control loop 'loop9'"):
        tt.telemetry.read_telemetry_and_rate(path, dataset="loop9", loop_delay=1)
