"""The bad-input contract, second pass (issue 31): each root cause a hostile-but-realistic user found.

Outputs that are not regular files, inputs inside output folders, HDF5 under a file-size
limit, a kill mid-write, controllers that do not fit the loop, glitches, text files a
spreadsheet writes, components at another rate. Each test asserts the contract: a typed
error (in the CLI one ``error:`` line and exit 2) before any work, and nothing lost.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import ttlqg as tt
from ttlqg.cli import cli
from ttlqg.controller_file import save_controller
from ttlqg.outputs import atomic_path, check_destination, check_outputs
from ttlqg.telemetry.checks import OUTLIER_SIGMAS, check_outliers

FS = 100.0
EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "data" / "synthetic_openloop_100hz.npy"


def _error_line(result) -> str:
    """The CLI's last output line, which must be its one error line."""
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output, result.output
    return result.output.strip().splitlines()[-1]


@pytest.fixture
def series(tmp_path) -> Path:
    rng = np.random.default_rng(3)
    t = np.arange(4000) / FS
    data = np.column_stack([np.sin(2 * np.pi * 9 * t), np.cos(2 * np.pi * 14 * t)])
    data += 0.1 * rng.standard_normal((4000, 2))
    path = tmp_path / "series.npy"
    np.save(path, data)
    return path


# --------------------------------------------------------------------------- outputs that are not regular files


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs")
def test_a_fifo_as_output_is_refused_and_stays_a_fifo(tmp_path, series):
    fifo = tmp_path / "out.fifo"
    os.mkfifo(fifo)
    result = CliRunner().invoke(cli, ["identify", str(series), "--fs", "100", "-o", str(fifo)])
    assert "is a FIFO, not a regular file" in _error_line(result)
    assert fifo.is_fifo()
    with pytest.raises(tt.ParameterError, match="FIFO"), atomic_path(fifo):
        pass  # the writer itself refuses too, for any caller


def test_a_device_is_never_replaced():
    # Only the check: a test must not risk writing over the machine's /dev/null.
    with pytest.raises(tt.ParameterError, match=r"/dev/null is a character device, not a regular file"):
        check_destination("-o", "/dev/null")
    with pytest.raises(tt.ParameterError, match="character device"):
        check_outputs({"--result": "/dev/null"}, {})


def test_a_path_ending_in_a_slash_or_naming_a_folder_is_not_a_file_output(tmp_path, series):
    result = CliRunner().invoke(cli, ["identify", str(series), "--fs", "100", "-o", f"{tmp_path}/newdir/"])
    assert "ends in '/', which names a folder" in _error_line(result)
    assert not (tmp_path / "newdir").exists()
    replay = tt.replay_experiment(np.load(series), FS, 1, n_vibrations=1, refine=False)
    with pytest.raises(tt.ParameterError, match="is a folder"):
        replay.save(tmp_path)


# --------------------------------------------------------------------------- inputs inside output folders


def test_a_sweep_never_writes_its_table_over_an_input_in_its_folder(tmp_path, series):
    folder = tmp_path / "dir"
    folder.mkdir()
    telemetry = folder / "sweep.csv"
    np.savetxt(telemetry, np.load(series), delimiter=",")
    before = telemetry.read_bytes()
    started = time.perf_counter()
    result = CliRunner().invoke(cli, ["sweep", f"{telemetry}@100", "--out", str(folder)])
    line = _error_line(result)
    assert "is the input FILES" in line and "sweep.csv" in line and time.perf_counter() - started < 10
    assert telemetry.read_bytes() == before
    cells = folder / "cells"
    cells.mkdir()
    inside = cells / "night.npy"
    np.save(inside, np.load(series))
    result = CliRunner().invoke(cli, ["sweep", f"{inside}@100", "--out", str(folder)])
    assert "lies in" in _error_line(result) and inside.exists()


@pytest.mark.parametrize("stage", ["align", "calibrate", "linearity"])
def test_bench_stages_never_write_over_their_configuration(tmp_path, stage):
    name = {"align": "setup.h5", "calibrate": "calibration.h5", "linearity": "linearity.json"}[stage]
    config = tmp_path / name
    tt.optics.BenchConfig(pupil_pixels=24, detector_pixels=64).save(config)
    before = config.read_bytes()
    started = time.perf_counter()
    result = CliRunner().invoke(cli, ["bench", stage, "--config", str(config), "--out", str(tmp_path)])
    assert "is the input --config" in _error_line(result)
    assert time.perf_counter() - started < 5  # refused before the bench is brought up
    assert config.read_bytes() == before


# --------------------------------------------------------------------------- writes cut short, kills


LIMIT = 8 * 1024
"""The file-size limit (bytes) of the HDF5 tests: below either result file, above nothing else written."""


def _limited(limit_bytes: int):
    def preexec() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    return preexec


@pytest.mark.parametrize("command", ["identify", "replay"])
def test_hdf5_under_a_file_size_limit_is_one_error_line_and_no_crash(tmp_path, series, command):
    output = tmp_path / "r.h5"
    arguments = ["--result", str(output)] if command == "identify" else ["--delay", "1", "-o", str(output)]
    run = subprocess.run(
        [sys.executable, "-m", "ttlqg.cli", command, str(series), "--fs", "100", "--no-refine", *arguments],
        capture_output=True, text=True, timeout=300, preexec_fn=_limited(LIMIT), cwd=tmp_path,
    )  # fmt: skip
    assert run.returncode == 2, (run.returncode, run.stderr[-2000:])  # not 139: no segmentation fault
    assert "Traceback" not in run.stderr
    last = run.stderr.strip().splitlines()[-1]
    assert last.startswith("error: ") and "r.h5" in last and "could not be written" in last
    assert not output.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".r.h5.")]


def test_sigterm_mid_write_removes_the_temporary_and_exits_2(tmp_path):
    script = textwrap.dedent(
        f"""
        import os, signal, time
        from ttlqg.cli.app import _exit_on_terminate
        from ttlqg.outputs import atomic_path
        _exit_on_terminate()
        with atomic_path({str(tmp_path / "k.h5")!r}) as temporary:
            temporary.write_bytes(b"half a file")
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(30)
        """
    )
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "terminated (SIGTERM)" in run.stderr
    assert list(tmp_path.iterdir()) == []  # neither the file nor its temporary


def test_a_destinations_orphaned_temporary_is_cleared_by_its_next_write(tmp_path):
    destination = tmp_path / "model.json"
    orphan = tmp_path / ".model.json.ab12cd34.tmp.json"  # a writer SIGKILLed an hour ago
    orphan.write_text("{")
    os.utime(orphan, (time.time() - 3600, time.time() - 3600))
    fresh = tmp_path / ".model.json.zz99yy88.tmp.json"  # a writer at work beside this one
    fresh.write_text("{")
    other = tmp_path / ".other.json.ab12cd34.tmp.json"
    other.write_text("{")
    os.utime(other, (time.time() - 3600, time.time() - 3600))
    with atomic_path(destination) as temporary:
        temporary.write_text("{}")
    assert destination.read_text() == "{}" and not orphan.exists()
    assert fresh.exists() and other.exists()  # another file's, and one too young to be an orphan


def test_a_failed_write_names_the_file(tmp_path):
    destination = tmp_path / "model.json"
    with pytest.raises(tt.OutputError, match=r"model\.json: could not be written \(File too large\)"):
        with atomic_path(destination):
            raise OSError(27, "File too large")
    assert not destination.exists()


# --------------------------------------------------------------------------- controllers that do not fit the loop


def test_replay_refuses_a_controller_file_for_another_rate_or_delay(tmp_path, series):
    file_1khz = save_controller(tmp_path / "fast.json", tt.Integrator(0.3), delay=1, fs=1000.0)
    result = CliRunner().invoke(cli, ["replay", str(series), "--fs", "100", "--delay", "1",
                                      "--controller-file", str(file_1khz)])  # fmt: skip
    assert "is for 1000 Hz, the loop runs at 100 Hz" in _error_line(result)
    file_d2 = save_controller(tmp_path / "d2.json", tt.Integrator(0.3), delay=2, fs=100.0)
    result = CliRunner().invoke(cli, ["replay", str(series), "--fs", "100", "--delay", "1",
                                      "--controller-file", str(file_d2)])  # fmt: skip
    assert "is for a delay of 2 frames, not 1" in _error_line(result)


def test_an_unstable_controller_is_refused_not_replayed_into_nan(tmp_path, series):
    unstable = save_controller(tmp_path / "hot.json", tt.Integrator(2.5), delay=1, fs=100.0)
    output = tmp_path / "r.json"
    result = CliRunner().invoke(cli, ["replay", str(series), "--fs", "100", "--delay", "1",
                                      "--controller-file", str(unstable), "-o", str(output)])  # fmt: skip
    assert "makes the loop unstable at a delay of 1 frames (spectral radius 1.5" in _error_line(result)
    assert not output.exists()
    data = np.load(series)
    with pytest.raises(tt.UnstableClosedLoopError, match="spectral radius"):
        tt.replay(data, {"i": tt.Integrator(2.5)}, 1)
    with pytest.raises(tt.UnstableClosedLoopError):  # stable at one frame, not at two
        tt.replay(data, {"i": tt.Integrator(1.5)}, 2)
    assert np.all(np.isfinite(tt.replay(data, {"i": tt.Integrator(1.5)}, 1)["i"].rms))


def test_the_delay_loop_radius_is_the_integrators_textbook_one():
    from ttlqg.analysis import delay_loop_radius

    for gain in (0.2, 0.9, 1.7):  # one frame: u_k = (1 - g) u_{k-1} - g ol_k
        assert delay_loop_radius(tt.Integrator(gain), 1) == pytest.approx(abs(1 - gain), abs=1e-9)
    # Two frames: z^2 - z + g = 0, stable for g < 1 (|z|^2 = g for complex roots).
    assert delay_loop_radius(tt.Integrator(0.9), 2) == pytest.approx(np.sqrt(0.9), abs=1e-9)
    assert delay_loop_radius(tt.Integrator(1.2), 2) > 1


def test_run_refuses_a_delay_that_contradicts_its_controller_file_before_the_bench(tmp_path, small_bench_json):
    rate = tt.optics.BenchConfig.load(small_bench_json).frame_rate
    file_d2 = save_controller(tmp_path / "d2.json", tt.Integrator(0.3), delay=2, fs=rate)
    started = time.perf_counter()
    result = CliRunner().invoke(cli, ["run", "--controller-file", str(file_d2), "--delay", "1", "--duration", "1",
                                      "--config", small_bench_json, "--offline"])  # fmt: skip
    assert "is for a delay of 2 frames, not 1" in _error_line(result)
    assert time.perf_counter() - started < 10


@pytest.mark.parametrize(
    ("controllers", "delay", "length", "error", "match"),
    [
        ({"i": "integrator"}, 1, 1000, tt.ParameterError, "must be a controller"),
        ({"i": tt.Integrator(0.3)}, 10**7, 1000, tt.ShapeError, "samples that a command acts on"),
        ({"i": tt.Integrator(0.3)}, 1, 3, tt.ShapeError, "samples that a command acts on"),
        ({"i": tt.Integrator(0.3, n_inputs=3)}, 1, 1000, tt.ShapeError, "match open_loop"),
    ],
)
def test_the_replay_api_refuses_what_the_cli_refuses(controllers, delay, length, error, match):
    data = np.random.default_rng(0).standard_normal((length, 2))
    with pytest.raises(error, match=match):
        tt.replay(data, controllers, delay)


def test_simulate_refuses_what_is_not_a_controller(disturbance):
    with pytest.raises(tt.ParameterError, match="controller 'x' must be a controller"):
        tt.simulate(disturbance.with_delay(1), {"x": "integrator"}, 100)


def test_components_made_at_another_rate_are_refused():
    line = tt.vibration_component(30.0, 0.01, 0.1, fs=100.0)
    with pytest.raises(tt.ParameterError, match="made for fs=100 Hz, the model is asked for fs=1000 Hz"):
        tt.disturbance_model([[line], [line]], [0.1, 0.1], fs=1000.0)
    assert tt.disturbance_model([[line], [line]], [0.1, 0.1], fs=100.0).fs == 100.0


# --------------------------------------------------------------------------- glitches


def _unit_sine(n: int = 60_000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 1000.0
    return np.column_stack([np.sin(2 * np.pi * 30 * t), np.cos(2 * np.pi * 20 * t)]) + 0.1 * rng.standard_normal((n, 2))


def test_one_glitch_is_refused_with_its_index_not_absorbed_into_the_model():
    data = _unit_sine()
    data[12_345, 0] = 1e4
    with pytest.raises(tt.ParameterError, match=r"'tip' \(column 0\) has 1 glitch sample\(s\) .*at 12345;"):
        tt.identify(data, 1000.0)
    with pytest.raises(tt.ParameterError, match="at 12345"):
        tt.replay_experiment(data, 1000.0, 1)
    data[12_345, 0] = np.nan  # the documented way out: NaN, then drop it
    model = tt.identify(data[np.all(np.isfinite(data), axis=1)], 1000.0, refine=False).model
    assert any(abs(v.frequency - 30.0) < 0.5 for v in model.axes[0].vibrations)


def test_the_shared_kinds_of_telemetry_have_no_glitch_by_this_rule():
    for data in (_unit_sine(seed=1), np.cumsum(np.random.default_rng(2).standard_normal((60_000, 2)), axis=0)):
        check_outliers(data, ("tip", "tilt"))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**16),
    positions=st.lists(st.integers(10, 5_990), min_size=1, max_size=4, unique=True),
    size=st.floats(1e3, 1e8),
    sign=st.sampled_from([-1.0, 1.0]),
)
def test_any_glitch_is_found_where_it_is(seed, positions, size, sign):
    """Generator: glitches of any size from a thousand to 1e8 noise sigmas, anywhere, on either axis."""
    data = _unit_sine(6_000, seed)
    axis = seed % 2
    for position in positions:
        data[position, axis] += sign * size * 0.1
    with pytest.raises(tt.ParameterError) as caught:
        check_outliers(data, ("tip", "tilt"))
    message = str(caught.value)
    assert f"column {axis}" in message
    shown = sorted(positions)[:5]
    assert all(str(position) in message for position in shown if len(positions) <= 5)
    assert f"over {OUTLIER_SIGMAS:g}" in message


# --------------------------------------------------------------------------- text a spreadsheet writes


def test_a_byte_order_mark_does_not_cost_the_first_sample(tmp_path):
    data = np.random.default_rng(0).standard_normal((300, 2))
    path = tmp_path / "bom.csv"
    path.write_bytes(b"\xef\xbb\xbf" + "\n".join(f"{a:.17g},{b:.17g}" for a, b in data).encode())
    np.testing.assert_array_equal(tt.read_telemetry(path), data)


def test_tab_separated_decimal_commas_are_two_axes_and_comma_integers_are_ambiguous(tmp_path):
    data = np.round(np.random.default_rng(1).standard_normal((300, 2)), 4)
    tabbed = tmp_path / "tab.txt"
    tabbed.write_text("\n".join(f"{a}\t{b}".replace(".", ",") for a, b in data) + "\n")
    np.testing.assert_allclose(tt.read_telemetry(tabbed), data)
    ambiguous = tmp_path / "comma.csv"
    ambiguous.write_text("\n".join(f"{int(1e4 * a)},{abs(int(1e4 * b))}" for a, b in data) + "\n")
    with pytest.raises(tt.TelemetryFormatError, match="cannot be told from integer columns"):
        tt.read_telemetry(ambiguous)
    result = CliRunner().invoke(cli, ["identify", str(ambiguous), "--fs", "100"])
    assert "cannot be told from integer columns" in _error_line(result)


# --------------------------------------------------------------------------- exit codes


def test_a_sweep_whose_every_cell_failed_exits_2(tmp_path, series):
    result = CliRunner().invoke(cli, ["sweep", str(series), "--out", str(tmp_path / "out"), "--workers", "1"])
    assert "every cell of the sweep failed (1 of 1" in _error_line(result)  # no rate given for the file
    assert (tmp_path / "out" / "sweep.csv").exists()  # the table of errors is still written


def test_sigint_ends_a_command_with_status_2(tmp_path):
    big = tmp_path / "big.npy"
    np.save(big, _unit_sine(2_000_000))  # half an hour of telemetry: tens of seconds to identify on any machine
    process = subprocess.Popen([sys.executable, "-m", "ttlqg.cli", "identify", str(big), "--fs", "1000"],
                               stderr=subprocess.PIPE, text=True)  # fmt: skip
    time.sleep(4.0)  # inside the identification
    assert process.poll() is None, "the identification ended before the signal: the test needs a longer one"
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=60)
    assert process.returncode == 2, stderr[-1000:]
    assert stderr.strip().splitlines()[-1] == "error: interrupted"


# --------------------------------------------------------------------------- what a kill leaves behind


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii") as handle:
            return handle.read().split(") ", 1)[1][0] != "Z"  # a zombie has ended
    except (FileNotFoundError, IndexError):
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_the_bench_process_never_outlives_a_parent_killed_outright(tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(textwrap.dedent(
        """
        import time
        from ttlqg import optics
        from ttlqg.optics.shared_bench import SharedBench
        if __name__ == "__main__":
            shared = SharedBench(optics.BenchConfig(pupil_pixels=24, detector_pixels=64, seed=1)).__enter__()
            shared.wait_ready()
            shared.start()
            print(shared._process.pid, flush=True)
            time.sleep(120)
        """
    ))  # fmt: skip
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        bench = int(parent.stdout.readline())
        assert _alive(bench)
        parent.kill()  # SIGKILL: no handler, no cleanup of its own
        parent.wait(timeout=30)
        deadline = time.monotonic() + 15
        while _alive(bench) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(bench), "the bench process outlived its parent"
    finally:
        parent.kill()


# --------------------------------------------------------------------------- API misuse: typed errors


def test_a_step_with_the_wrong_measurement_is_a_shape_error_naming_y():
    data = np.random.default_rng(0).standard_normal((3000, 2))
    model = tt.identify(data, FS, n_vibrations=0, refine=False).model
    for controller in (tt.Integrator(0.3), tt.LQG.from_model(model, 1), tt.Predictive.from_training(data, 1),
                       tt.AdaptivePredictive(tt.fit_ridge_predictor(data, 1))):  # fmt: skip
        with pytest.raises(tt.ShapeError, match=r"y must be a measurement of shape \(2,\)"):
            controller.step(np.zeros(3))


def test_missing_files_and_unreadable_documents_are_typed(tmp_path):
    with pytest.raises(tt.MissingFileError, match="not found"):
        tt.IdentificationResult.load(tmp_path / "missing.h5")
    with pytest.raises(FileNotFoundError):  # still the built-in kind, for callers that catch it
        tt.read_telemetry(tmp_path / "missing.npy")
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(tt.ParameterError, match="nested too deep"):
        tt.DisturbanceModel.load(deep)
    digits = tmp_path / "digits.json"
    digits.write_text('{"schema": "ttlqg.disturbance_model", "version": ' + "7" * 5001 + "}")
    with pytest.raises(tt.ParameterError, match="not valid JSON"):
        tt.DisturbanceModel.load(digits)


def test_a_document_is_written_only_under_a_suffix_that_says_what_it_is(tmp_path, series):
    model = tt.identify(np.load(series), FS, n_vibrations=1, refine=False).model
    with pytest.raises(tt.ParameterError, match=r"\.json, \.h5 or \.hdf5"):
        model.save(tmp_path / "model.npy")
    result = CliRunner().invoke(cli, ["identify", str(series), "--fs", "100", "--result", str(tmp_path / "r.npy")])
    assert "written as .json, .h5 or .hdf5, got .npy" in _error_line(result)
    assert not (tmp_path / "r.npy").exists()


# --------------------------------------------------------------------------- strict models at load


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda d: d["axes"][0].__setitem__("noise_sigma", -1.0), r"axes\[0\]\.noise_sigma = -1\.0 must be in \[0"),
        (lambda d: d["axes"][0]["vibrations"][0].__setitem__("frequency", 70.0), r"vibrations\[0\]\.frequency"),
        (lambda d: d["axes"][0]["atmosphere"].__setitem__("coefficients", [2.5, -0.5]), "not stationary"),
        (lambda d: d["axes"][0]["atmosphere"].__setitem__("sigma", 1e300), r"atmosphere\.sigma = 1e\+300"),
        (lambda d: d["axes"][0]["vibrations"][0].__setitem__("damping", -0.1), r"damping = -0\.1 must be in \(0"),
    ],
)
def test_a_model_file_no_disturbance_can_have_is_refused_by_file_and_field(tmp_path, series, change, match):
    model = tt.identify(np.load(series), FS, n_vibrations=1, refine=False).model
    assert model.axes[0].vibrations and model.axes[0].atmosphere is not None
    document = json.loads(model.save(tmp_path / "good.json").read_text())
    change(document)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(document))
    with pytest.raises(tt.ParameterError, match="bad.json: model field .*" + match):
        tt.DisturbanceModel.load(path)


# --------------------------------------------------------------------------- refused before the costly work


def test_an_ar_order_no_series_supports_is_refused_at_once():
    data = np.random.default_rng(0).standard_normal((6000, 2))
    started = time.perf_counter()
    with pytest.raises(tt.ParameterError, match="ar_order=100000 needs more than the 512 PSD bins"):
        tt.identify(data, FS, ar_order=100000)
    assert time.perf_counter() - started < 2


@pytest.mark.parametrize(
    ("values", "match"),
    [
        (dict(closed_loop_seconds=-1.0), "closed_loop_seconds must be > 0"),
        (dict(closed_loop_seconds=float("nan")), "closed_loop_seconds"),
        (dict(closed_loop_seconds=1e9), "GiB of telemetry"),
        (dict(seed=-1), "seed must be a non-negative integer"),
        (dict(settle_seconds=9.0), "settle_seconds=9 must be shorter"),
    ],
)
def test_demo_settings_no_run_can_have_are_refused_when_made(values, match):
    from ttlqg.demo import DemoSettings

    with pytest.raises(tt.TtlqgError, match=match):  # a ParameterError, or a NonFiniteError for nan
        DemoSettings.quick_settings(**values)


def test_an_unreachable_scheduler_is_refused_in_seconds(tmp_path, series):
    started = time.perf_counter()
    result = CliRunner().invoke(cli, ["sweep", f"{series}@100", "--scheduler", "tcp://127.0.0.1:1",
                                      "--out", str(tmp_path / "out")])  # fmt: skip
    assert "no Dask scheduler answers at tcp://127.0.0.1:1" in _error_line(result)
    assert time.perf_counter() - started < 10


# --------------------------------------------------------------------------- options that would be ignored


def test_options_a_file_has_no_use_for_are_refused_not_ignored(tmp_path, series):
    with pytest.raises(tt.ParameterError, match="dataset='x' names an HDF5 dataset"):
        tt.read_telemetry(series, dataset="x")
    with pytest.raises(tt.ParameterError, match="loop_delay is an AOT file's or a pyRTC session's option"):
        tt.telemetry.read_telemetry_and_rate(series, loop_delay=2)
    result = CliRunner().invoke(cli, ["sweep", f"{series}@100", "--fs", "1000", "--out", str(tmp_path / "o")])
    assert "@100 contradicts fs=1000 Hz" in _error_line(result)


def test_a_fits_file_with_two_data_hdus_needs_the_one_named(tmp_path):
    from astropy.io import fits

    data = np.random.default_rng(0).standard_normal((2, 400))
    path = tmp_path / "two.fits"
    fits.HDUList([fits.PrimaryHDU(data), fits.ImageHDU(data * 2, name="OTHER")]).writeto(path)
    with pytest.raises(tt.TelemetryFormatError, match=r"2 HDUs hold data \(\['PRIMARY', 'OTHER'\]\); name one"):
        tt.read_telemetry(path)
    np.testing.assert_allclose(tt.read_telemetry(path, dataset="OTHER"), 2 * data.T)


def test_bare_ttlqg_prints_its_usage_in_full():
    run = subprocess.run([sys.executable, "-m", "ttlqg.cli"], capture_output=True, text=True, timeout=60)
    assert run.returncode == 2
    assert run.stderr.startswith("Usage: ttlqg") and "Commands:" in run.stderr and len(run.stderr.splitlines()) > 10


def test_a_controller_for_other_axes_is_refused_before_the_identification(tmp_path, series, monkeypatch):
    three = save_controller(tmp_path / "three.json", tt.Integrator([0.3, 0.3, 0.3]), delay=1, fs=100.0)

    def never(*args, **kwargs):
        raise AssertionError("identify ran before the controller was checked")

    import ttlqg.tuning.evaluation as evaluation  # where replay looks identify up

    monkeypatch.setattr(evaluation, "identify", never)
    result = CliRunner().invoke(cli, ["replay", str(series), "--fs", "100", "--delay", "1",
                                      "--controller-file", str(three)])  # fmt: skip
    assert "must take and return 2 value(s)" in _error_line(result)


def test_run_refuses_a_timing_folder_that_is_a_file_before_the_run(tmp_path, small_bench_json):
    existing = tmp_path / "timing"
    existing.write_text("not a folder")
    output = tmp_path / "run.h5"
    result = CliRunner().invoke(cli, ["run", "--controller", "integrator", "--duration", "1", "--offline",
                                      "--config", small_bench_json, "--plot-timing", str(existing),
                                      "-o", str(output)])  # fmt: skip
    assert "is a file, not a folder" in _error_line(result)
    assert not output.exists() and existing.read_text() == "not a folder"  # refused before the run, not after it


def test_a_missing_file_is_reported_before_the_fitting_libraries_load(tmp_path):
    code = textwrap.dedent(
        f"""
        import sys
        from click.testing import CliRunner
        from ttlqg.cli import cli
        result = CliRunner().invoke(cli, ["identify", {str(tmp_path / "missing.npy")!r}, "--fs", "100"])
        print(result.exit_code, "scipy.optimize" in sys.modules, result.output.strip().splitlines()[-1])
        """
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.stdout.split(" ", 2)[:2] == ["2", "False"], run.stdout + run.stderr
    assert "telemetry file not found" in run.stdout


def test_a_result_file_with_a_field_of_another_kind_is_refused(tmp_path, series):
    replay = tt.replay_experiment(np.load(series), FS, 1, n_vibrations=1, refine=False)
    document = json.loads(replay.save(tmp_path / "r.json").read_text())
    document["scroes"] = {}
    (tmp_path / "bad.json").write_text(json.dumps(document))
    from ttlqg.tuning.evaluation import ReplayResult

    with pytest.raises(tt.ParameterError, match=r"bad.json: unknown field\(s\) \['scroes'\] in this replay result"):
        ReplayResult.load(tmp_path / "bad.json")


def test_a_models_config_holds_only_what_identify_records(tmp_path, series):
    from ttlqg.disturbance import CONFIG_KEYS

    model = tt.identify(np.load(series), FS, n_vibrations=1, refine=False).model
    assert set(model.config) <= CONFIG_KEYS  # every key identify writes is one a model file may hold
    document = json.loads(model.save(tmp_path / "m.json").read_text())
    document["config"]["bogus"] = 1
    (tmp_path / "bad.json").write_text(json.dumps(document))
    with pytest.raises(tt.ParameterError, match=r"unknown field\(s\) \['bogus'\] in the model's config"):
        tt.DisturbanceModel.load(tmp_path / "bad.json")


def test_run_refuses_a_controller_for_other_axes_before_the_bench_comes_up(tmp_path, small_bench_json):
    rate = tt.optics.BenchConfig.load(small_bench_json).frame_rate
    three = save_controller(tmp_path / "three.json", tt.Integrator([0.3, 0.3, 0.3]), delay=1, fs=rate)
    started = time.perf_counter()
    result = CliRunner().invoke(cli, ["run", "--controller-file", str(three), "--duration", "1",
                                      "--config", small_bench_json, "--offline"])  # fmt: skip
    assert "must take and return 2 value(s)" in _error_line(result) and time.perf_counter() - started < 10


# --------------------------------------------------------------------------- generators, one per root cause


@settings(max_examples=40, deadline=None)
@given(gain=st.floats(0.01, 3.0), delay=st.sampled_from([1, 2, 3, 1.5]))
def test_any_integrator_is_replayed_finite_or_refused_as_unstable(gain, delay):
    """Generator: integrators of any gain at any delay; never a NaN row, never a refusal of a stable loop."""
    from ttlqg.analysis import delay_loop_radius

    data = np.random.default_rng(1).standard_normal((400, 2))
    controller = tt.Integrator(gain)
    if delay_loop_radius(controller, delay) > 1.0 + 1e-9:
        with pytest.raises(tt.UnstableClosedLoopError):
            tt.replay(data, {"i": controller}, delay)
    else:
        assert np.all(np.isfinite(tt.replay(data, {"i": controller}, delay)["i"].residuals))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    separator=st.sampled_from([",", ";", "\t", " ", "; "]),
    decimal=st.sampled_from([".", ","]),
    bom=st.booleans(),
    header=st.booleans(),
    seed=st.integers(0, 1000),
)
def test_any_text_telemetry_reads_back_as_written_or_is_refused(tmp_path_factory, separator, decimal, bom, header,
                                                                 seed):  # fmt: skip
    """Generator: the separators, decimal marks, byte-order marks and header lines spreadsheets write."""
    data = np.round(np.random.default_rng(seed).standard_normal((300, 2)), 6)
    lines = [separator.join(f"{value:.6f}".replace(".", decimal) for value in row) for row in data]
    text = ("tip" + separator + "tilt\n" if header else "") + "\n".join(lines) + "\n"
    path = tmp_path_factory.mktemp("text") / "t.csv"
    path.write_bytes((b"\xef\xbb\xbf" if bom else b"") + text.encode())
    try:
        read = tt.read_telemetry(path)
    except tt.TelemetryFormatError:
        assert decimal == "," and separator == ","  # only the ambiguous pair may be refused
        return
    np.testing.assert_allclose(read, data, atol=1e-9)  # never another shape or other numbers


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    field=st.sampled_from(["noise_sigma", "frequency", "damping", "sigma", "coefficients"]),
    value=st.sampled_from([-1.0, 0.0, 1e300, 1e9]),
)
def test_any_physically_impossible_model_field_is_refused_by_name(tmp_path_factory, field, value):
    """Generator: a model field set to a value no disturbance can have (or a harmless one, then loaded)."""
    axis = tt.AxisModel(tt.Atmosphere((1.5, -0.6), 0.01), (tt.Vibration(10.0, 0.01, 0.1),), 0.01, name="tip")
    document = json.loads(json.dumps(tt.persistence.to_jsonable(tt.DisturbanceModel((axis, axis), FS).to_dict())))
    target = document["axes"][0]
    if field == "noise_sigma":
        target["noise_sigma"] = value
    elif field == "coefficients":
        target["atmosphere"]["coefficients"] = [value, 0.0]
    elif field == "sigma":
        target["atmosphere"]["sigma"] = value
    else:
        target["vibrations"][0][field] = value
    path = tmp_path_factory.mktemp("model") / "m.json"
    path.write_text(json.dumps(document))
    valid = {
        "noise_sigma": 0 <= value <= 1e150,
        "sigma": 0 <= value <= 1e150,
        "frequency": 0 < value < FS / 2,
        "damping": 0 < value <= 1,
        "coefficients": abs(value) < 1,
    }[field]
    if valid:
        tt.DisturbanceModel.load(path)
    else:
        with pytest.raises(tt.ParameterError, match=rf"m\.json: model field axes\[0\]\..*{field}"):
            tt.DisturbanceModel.load(path)
