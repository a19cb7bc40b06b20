"""pyRTC telemetry sessions in: the pseudo-open loop rebuilt, the rate, the delay, and named errors.

Sessions are written in pyRTC's documented layout (``session.json``, per stream
``frames.npy``, ``timestamps.npy``, ``frame_ids.npy``); one is written by pyRTC's own
:class:`pyrtc.telemetry.Telemetry` from its synthetic loop, and the pseudo-open loop read
back is checked against the one pyRTC's loop computed itself, frame by frame.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import ttlqg as tt
from ttlqg.cli import cli
from ttlqg.errors import MissingFileError, ParameterError, TelemetryFormatError
from ttlqg.telemetry import is_pyrtc_session, read_pyrtc_session

FS = 500.0


def _write_session(folder: Path, streams: dict, config: dict | None = None) -> Path:
    """A session in pyRTC's layout: streams maps name -> (frames, timestamps, frame ids or None)."""
    folder.mkdir(parents=True)
    records = []
    for name, (frames, timestamps, ids) in streams.items():
        (folder / name).mkdir()
        np.save(folder / name / "frames.npy", np.asarray(frames, dtype=np.float32))
        np.save(folder / name / "timestamps.npy", np.asarray(timestamps, dtype=float))
        (folder / name / "metadata.json").write_text(json.dumps({"name": name}))
        record = {"name": name, "frames_file": f"{name}/frames.npy", "timestamps_file": f"{name}/timestamps.npy",
                  "metadata_file": f"{name}/metadata.json"}  # fmt: skip
        if ids is not None:
            np.save(folder / name / "frame_ids.npy", np.asarray(ids, dtype=np.uint64))
            record["frame_ids_file"] = f"{name}/frame_ids.npy"
        records.append(record)
    manifest = {"schema_version": 1, "streams": records, "config": config, "metadata": {}}
    (folder / "session.json").write_text(json.dumps(manifest))
    return folder


@pytest.fixture
def closed_loop(tmp_path):
    """A closed-loop session: 4-mode residuals through a 12-slope IM, commands, delay 2, ids from 100."""
    rng = np.random.default_rng(3)
    n, n_modes, delay = 2000, 4, 2
    truth = np.cumsum(rng.standard_normal((n, n_modes)), axis=0) * 0.01  # the modes' pseudo-open loop
    commands = rng.standard_normal((n, n_modes)) * 0.1
    applied = np.vstack([np.zeros((delay, n_modes)), commands[:-delay]])
    residual = truth + applied  # pyRTC's modal frame: residual = pol + applied
    im = rng.standard_normal((12, n_modes))
    slopes = residual @ im.T  # what cm = pinv(im) maps back exactly
    times = 1.7e9 + np.arange(n) / FS + rng.uniform(0, 2e-5, n)
    ids = 100 + np.arange(n)
    np.save(tmp_path / "im.npy", im)
    config = {"loop": {"im_file": "../im.npy", "predictor": {"delay_frames": delay}}}
    streams = {"signal": (slopes, times, ids), "wfc": (commands, times, ids)}
    folder = _write_session(tmp_path / "session_a", streams, config=config)
    return folder, truth, delay


def test_a_closed_loop_session_gives_its_pseudo_open_loop_rate_and_delay(closed_loop):
    folder, truth, delay = closed_loop
    assert is_pyrtc_session(folder) and is_pyrtc_session(folder / "session.json")
    session = read_pyrtc_session(folder)  # the IM and the delay from the session's config
    assert session.closed and session.delay == delay and session.modes == (0, 1)
    np.testing.assert_allclose(session.fs, FS, rtol=1e-3)
    # The first `delay` frames have no recorded command; float32 frames: 1e-5 relative.
    np.testing.assert_allclose(session.open_loop, truth[delay:, :2], atol=2e-5 * np.abs(truth).max())
    series, fs = tt.read_telemetry_and_rate(folder, modes=(1, 3))
    np.testing.assert_allclose(series, truth[delay:, [1, 3]], atol=2e-5 * np.abs(truth).max())
    assert fs == pytest.approx(FS, rel=1e-3)


def test_a_control_matrix_an_explicit_delay_and_pairing_by_position(closed_loop, tmp_path):
    folder, truth, _ = closed_loop
    im = np.load(folder.parent / "im.npy")
    cm_file = tmp_path / "cm.npz"
    np.savez(cm_file, data=np.linalg.pinv(im), pyrtc_calibration=np.array("{}"))
    session = read_pyrtc_session(folder, reconstructor=cm_file, delay=2)
    np.testing.assert_allclose(session.open_loop, truth[2:, :2], atol=2e-5 * np.abs(truth).max())
    # Without frame ids the streams pair by position.
    manifest = json.loads((folder / "session.json").read_text())
    for record in manifest["streams"]:
        record.pop("frame_ids_file")
    (folder / "session.json").write_text(json.dumps(manifest))
    again = read_pyrtc_session(folder)
    np.testing.assert_allclose(again.open_loop, session.open_loop, rtol=0, atol=1e-12)


def test_an_open_loop_session_is_its_modes(tmp_path):
    modes = np.random.default_rng(4).standard_normal((600, 3))
    folder = _write_session(tmp_path / "s", {"ttlqg_signal": (modes, np.arange(600) / FS, None)})
    session = read_pyrtc_session(folder, modes=(2, 0))  # a prefixed stream name is found by its suffix
    assert not session.closed and session.delay is None and session.residual_stream == "ttlqg_signal"
    np.testing.assert_allclose(session.open_loop, modes[:, [2, 0]], rtol=1e-6)


@pytest.mark.parametrize(
    ("change", "error", "match"),
    [
        ("no_im", TelemetryFormatError, "give reconstructor="),
        ("no_delay", ParameterError, "needs the loop's delay"),
        ("hole", TelemetryFormatError, "missed frames"),
        ("command_hole", TelemetryFormatError, "stream 'wfc' missed frames inside the residual's span: 1 residual"),
        ("bad_modes", ParameterError, r"modes must be distinct indices in \[0, 4\)"),
        ("no_signal", TelemetryFormatError, "no 'signal' stream"),
        ("bad_manifest", TelemetryFormatError, "not a readable pyRTC session manifest"),
        ("missing_frames", MissingFileError, "is missing"),
        ("bad_reconstructor", TelemetryFormatError, "an interaction matrix is"),
        ("bad_delay", ParameterError, "delay must be a whole number"),
    ],
)
def test_a_session_without_what_is_needed_is_a_named_error(closed_loop, tmp_path, change, error, match):
    folder, _, _ = closed_loop
    manifest_path = folder / "session.json"
    manifest = json.loads(manifest_path.read_text())
    options: dict = {}
    if change == "no_im":
        manifest["config"]["loop"].pop("im_file")
    elif change == "no_delay":
        manifest["config"]["loop"].pop("predictor")
    elif change == "hole":
        ids = np.load(folder / "signal" / "frame_ids.npy")
        ids[700:] += 1
        np.save(folder / "signal" / "frame_ids.npy", ids)
    elif change == "command_hole":  # pyRTC's capture thread missed one command publication
        ids = np.load(folder / "wfc" / "frame_ids.npy")
        ids[700:] += 1
        np.save(folder / "wfc" / "frame_ids.npy", ids)
    elif change == "bad_modes":
        options["modes"] = (0, 4)
    elif change == "no_signal":
        manifest["streams"] = [r for r in manifest["streams"] if r["name"] != "signal"]
    elif change == "bad_manifest":
        manifest = "{not json"
    elif change == "missing_frames":
        (folder / "wfc" / "frames.npy").unlink()
    elif change == "bad_reconstructor":
        np.save(tmp_path / "wrong.npy", np.ones((5, 5)))
        options["reconstructor"] = tmp_path / "wrong.npy"
    elif change == "bad_delay":
        options["delay"] = 0
    manifest_path.write_text(manifest if isinstance(manifest, str) else json.dumps(manifest))
    with pytest.raises(error, match=match):
        read_pyrtc_session(folder, **options)


def test_the_pyrtc_options_are_refused_for_other_files(tmp_path):
    path = tmp_path / "series.npy"
    np.save(path, np.random.default_rng(0).standard_normal((400, 2)))
    with pytest.raises(ParameterError, match="modes is a pyRTC session's option"):
        tt.read_telemetry_and_rate(path, modes=(0, 1))
    with pytest.raises(ParameterError, match="reconstructor is a pyRTC session's option"):
        tt.read_telemetry_and_rate(path, reconstructor=path)
    with pytest.raises(TelemetryFormatError, match="nor a pyRTC session"):
        tt.read_telemetry_and_rate(tmp_path)


def test_the_cli_identifies_a_session_and_names_a_bad_option(closed_loop, tmp_path):
    folder, _, _ = closed_loop
    output = tmp_path / "model.json"
    result = CliRunner().invoke(cli, ["identify", str(folder), "--n-vibrations", "0", "--no-refine",
                                      "--modes", "0,1", "-o", str(output)])  # fmt: skip
    assert result.exit_code == 0, result.output
    model = tt.DisturbanceModel.load(output)
    assert model.fs == pytest.approx(FS, rel=1e-3) and model.n_axes == 2
    result = CliRunner().invoke(cli, ["identify", str(folder), "--modes", "0,x"])
    assert result.exit_code == 2 and "error: --modes must be comma-separated" in result.output


def _capture_pyrtc_session(folder: Path, pause: float):
    """Step pyRTC's loop while its own Telemetry records 300 frames; the session's path, the loop's POL by frame."""
    from pyrtc.calibration import save_calibration
    from pyrtc.telemetry import Telemetry

    from ttlqg.integrations.pyrtc_synthetic import SyntheticLoop

    added = np.random.default_rng(1).standard_normal((4000, 2)).astype(np.float32) * 0.05
    conf = {"gain": 0.3, "predictor": {"type": "persistence", "delay_frames": 2, "fit_frames": 4000}}
    with SyntheticLoop(4, 200.0, delay=2, added=added, loop_conf=conf) as system:
        telemetry = Telemetry({"data_dir": str(folder / "data")})
        streams = [system.loop.input_stream_name("signal"), system.loop.output_stream_name("wfc")]
        saved: dict = {}
        capture = threading.Thread(target=lambda: saved.setdefault("path", telemetry.save(streams, 300)))
        capture.start()
        time.sleep(0.3)  # the capture threads are waiting for new publications
        pol_by_frame = {}
        while capture.is_alive():
            system.step("predictive_integrator")
            count = system.loop._pol_count
            pol_by_frame[int(system.loop.frame_id)] = system.loop._pol_record[(count - 1) % 4000, :2].copy()
            time.sleep(pause)  # let the capture keep up: a missed publication would be refused
        capture.join()
        telemetry.close()
        save_calibration(folder / "im.npz", system.loop.im, "interaction_matrix")
    return saved["path"], pol_by_frame


def test_a_session_written_by_pyrtc_gives_the_pseudo_open_loop_pyrtcs_loop_computed(tmp_path):
    """pyRTC's own Telemetry writes the session; its pseudo-open loop is the one pyRTC's loop computed.

    pyRTC's capture is a Python thread polling shared memory: on a loaded machine it can miss
    a publication, and the reader then refuses the session (its hole is named; tested above).
    That is pyRTC's timing, not the property tested here, so a session with a hole is
    recorded again, each time with a slower loop (at most four tries).
    """
    pytest.importorskip("pyrtc", reason="pyRTC (the pyrtc extra) is not installed")
    for attempt in range(4):
        folder = tmp_path / f"try{attempt}"
        path, pol_by_frame = _capture_pyrtc_session(folder, 0.002 * 4**attempt)
        try:
            session = read_pyrtc_session(path, delay=2, reconstructor=folder / "im.npz")
            break
        except TelemetryFormatError as error:
            if "missed frames" not in str(error) or attempt == 3:
                raise
    ids = np.load(next(Path(path).glob("*signal/frame_ids.npy")))
    expected = np.array([pol_by_frame[int(i)] for i in ids[2:]])
    # pyRTC computes in float32, this reader in float64 from float32 frames.
    np.testing.assert_allclose(session.open_loop, expected, atol=1e-4 * np.abs(expected).max())
