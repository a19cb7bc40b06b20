"""The bad-input contract: nothing lost, nothing crashes, nothing silently wrong.

Every case here was seen by a hostile-but-fair user (issue 16) and failed before:
written over an input, left a truncated file, ended in a traceback, or fitted
degenerate data in silence. Each test asserts the contract itself: a typed error (in
the CLI one ``error:`` line and exit 2) or a valid result, never another exception,
and never an input changed.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import ttlqg as tt
from ttlqg.cli import cli
from ttlqg.outputs import atomic_path, check_outputs

FS = 100.0


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _run(*args: str) -> tuple[int, str]:
    """The CLI in-process; returns its exit code and its stderr."""
    result = CliRunner().invoke(cli, list(args), catch_exceptions=False)
    return result.exit_code, result.stderr


def _one_error_line(stderr: str) -> str:
    lines = [line for line in stderr.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("error: ")]
    assert len(errors) == 1 and lines[-1] == errors[0], stderr
    assert "Traceback" not in stderr
    return errors[0]


@pytest.fixture
def telemetry(tmp_path: Path) -> Path:
    path = tmp_path / "x.npy"
    np.save(path, np.random.default_rng(0).standard_normal((3000, 2)))
    return path


# --------------------------------------------------------------------------- nothing lost


@pytest.mark.parametrize("link", ["same", "hard", "symbolic"])
def test_identify_never_writes_over_its_input(telemetry, tmp_path, link):
    target = telemetry
    if link == "hard":
        target = tmp_path / "hard.npy"
        os.link(telemetry, target)
    elif link == "symbolic":
        target = tmp_path / "sym.npy"
        target.symlink_to(telemetry)
    before = _digest(telemetry)
    code, stderr = _run("identify", str(telemetry), "--fs", "100", "-o", str(target))
    assert code == 2 and "never writes over its inputs" in _one_error_line(stderr)
    assert _digest(telemetry) == before


def test_pol_never_writes_over_its_inputs_and_writes_the_suffix_it_is_given(telemetry, tmp_path):
    commands = tmp_path / "c.npy"
    np.save(commands, np.zeros((3000, 2)))
    before = _digest(telemetry)
    code, stderr = _run("pol", "--residuals", str(telemetry), "--commands", str(commands), "--delay", "1", "-o",
                        str(telemetry))  # fmt: skip
    assert code == 2 and "--residuals" in _one_error_line(stderr)
    assert _digest(telemetry) == before
    for name in ("out.csv", "out.txt", "out.npy"):
        out = tmp_path / name
        code, _ = _run("pol", "--residuals", str(telemetry), "--commands", str(commands), "--delay", "1",
                       "-o", str(out))  # fmt: skip
        assert code == 0 and out.exists() and not (tmp_path / f"{name}.npy").exists()
        np.testing.assert_allclose(tt.read_telemetry(out), np.load(telemetry)[1:], rtol=1e-15)
    code, stderr = _run("pol", "--residuals", str(telemetry), "--commands", str(commands), "--delay", "1", "-o",
                        str(tmp_path / "out.dat"))  # fmt: skip
    assert code == 2 and ".npy, .csv or .txt" in _one_error_line(stderr)


def test_outputs_into_a_missing_folder_or_onto_each_other_are_refused(tmp_path, telemetry):
    with pytest.raises(tt.ParameterError, match="does not exist"):
        check_outputs({"--output": tmp_path / "no" / "m.json"}, {"FILE": telemetry})
    with pytest.raises(tt.ParameterError, match="same file"):
        check_outputs({"--output": tmp_path / "a.png", "--plot": tmp_path / "a.png"}, {"FILE": telemetry})


def test_a_write_that_fails_part_way_leaves_the_previous_file_whole(tmp_path):
    path = tmp_path / "model.json"
    path.write_text('{"old": true}\n')
    with pytest.raises(OSError, match="disk full"), atomic_path(path) as temporary:
        temporary.write_text("{half a fi")
        raise OSError("disk full")
    assert path.read_text() == '{"old": true}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.json"]  # no temporary left behind


@pytest.mark.skipif(sys.platform == "win32", reason="file-size limits are POSIX")
@pytest.mark.parametrize("command", ["identify", "replay", "pol"])
def test_a_write_cut_by_a_file_size_limit_leaves_the_old_output_intact(telemetry, tmp_path, command):
    """``ulimit -f 1`` while writing over an existing output (it left 1-50 kB of invalid content before)."""
    out = tmp_path / ("out.npy" if command == "pol" else "out.json")
    old = json.dumps({"previous": list(range(400))})
    out.write_text(old)
    if command == "pol":
        args = ["pol", "--residuals", str(telemetry), "--commands", str(telemetry), "--delay", "1"]
    else:
        args = [
            command,
            str(telemetry),
            "--fs",
            "100",
            "--no-refine",
            *(["--delay", "1"] if command == "replay" else []),
        ]
    script = textwrap.dedent(
        f"""
        import resource, sys
        from ttlqg.cli import main
        resource.setrlimit(resource.RLIMIT_FSIZE, (1024, 1024))
        sys.argv = ["ttlqg", *{args!r}, "-o", {str(out)!r}]
        main()
        """
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    _one_error_line(done.stderr)
    assert out.read_text() == old
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([out.name, "x.npy"])


def test_readers_never_see_a_partial_model_while_two_processes_write_it(tmp_path):
    model = tt.identify(np.random.default_rng(1).standard_normal((3000, 2)), FS, refine=False).model
    path = tmp_path / "model.json"
    model.save(path)
    writer = textwrap.dedent(
        f"""
        import time, ttlqg as tt
        model = tt.DisturbanceModel.load({str(path)!r})
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            model.save({str(path)!r})
        """
    )
    writers = [subprocess.Popen([sys.executable, "-c", writer]) for _ in range(2)]
    reads = invalid = 0
    try:
        while any(w.poll() is None for w in writers):
            try:
                json.loads(path.read_text())
            except json.JSONDecodeError:
                invalid += 1
            reads += 1
    finally:
        for w in writers:
            w.wait(timeout=60)
    assert all(w.returncode == 0 for w in writers)
    assert reads > 50 and invalid == 0, (reads, invalid)


# --------------------------------------------------------------------------- one error boundary


def test_an_unexpected_exception_is_one_error_line_and_debug_shows_the_traceback(telemetry, monkeypatch):
    def broken(*args, **kwargs):
        raise KeyError("surprise")

    monkeypatch.setattr(importlib.import_module("ttlqg.identification"), "identify", broken)
    code, stderr = _run("identify", str(telemetry), "--fs", "100")
    assert code == 2 and "KeyError" in _one_error_line(stderr)
    with pytest.raises(KeyError):
        CliRunner().invoke(cli, ["--debug", "identify", str(telemetry), "--fs", "100"], catch_exceptions=False)


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["identify", "--fs"], "requires an argument"),
        (["replay", "x.npy", "--fs", "100", "--delay", "abc"], "not a valid integer"),
        (["nosuch"], "No such command"),
        (["replay", "x.npy", "--fs", "100", "--delay", "-1"], ">= 1"),
        (["pol", "--residuals", "r.npy", "--commands", "c.npy", "--delay", "-1", "-o", "p.npy"], ">= 1"),
    ],
)
def test_usage_errors_are_one_line_too(args, expected, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    np.save(tmp_path / "x.npy", np.random.default_rng(0).standard_normal((3000, 2)))
    code, stderr = _run(*args)
    assert code == 2 and expected in _one_error_line(stderr)


def test_help_still_prints_in_full():
    result = CliRunner().invoke(cli, ["identify", "--help"])
    assert result.exit_code == 0 and "Usage:" in result.output and "--fs" in result.output


def test_the_cli_answers_help_without_importing_the_numerical_stack():
    """Lazy imports (what makes `ttlqg --help` fast): importing the CLI loads no scipy, lmfit or matplotlib."""
    code = "import sys, ttlqg.cli; print(sorted(m for m in ('scipy', 'lmfit', 'matplotlib') if m in sys.modules))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert done.stdout.strip() == "[]"


def test_ttlqg_names_resolve_to_the_functions_not_to_their_modules():
    # Binding the modules (as any import of them does) must not hide the functions.
    importlib.import_module("ttlqg.identification")
    importlib.import_module("ttlqg.simulate")

    assert callable(tt.identify) and callable(tt.simulate)
    assert set(tt.__all__) <= set(dir(tt))


# --------------------------------------------------------------------------- degenerate data


@pytest.mark.parametrize(
    ("column", "match"),
    [
        (np.zeros(3000), "constant"),
        (np.full(3000, 7.0), "constant"),
        (1e6 + 1e-9 * np.random.default_rng(0).standard_normal(3000), "rounding level"),
        (1e-200 * np.random.default_rng(0).standard_normal(3000), "rescale"),
    ],
)
def test_a_dead_or_unresolvable_axis_is_refused_by_name_beside_a_good_one(column, match):
    data = np.column_stack([np.random.default_rng(1).standard_normal(3000), column])
    with pytest.raises(tt.ParameterError, match=f"'tilt' \\(column 1\\).*{match}"):
        tt.identify(data, FS)


def test_replay_of_constant_data_is_an_error_line(tmp_path):
    path = tmp_path / "c.npy"
    np.save(path, np.ones((3000, 2)))
    code, stderr = _run("replay", str(path), "--fs", "100", "--delay", "1")
    assert code == 2 and "constant" in _one_error_line(stderr)


@pytest.mark.parametrize("fs", [1e-300, 1e300, 0.0, -5.0])
def test_absurd_sampling_rates_are_refused(fs):
    with pytest.raises(tt.ParameterError, match="fs must"):
        tt.identify(np.random.default_rng(0).standard_normal((3000, 2)), fs)


def test_a_sharp_line_keeps_its_variance_and_is_flagged():
    """``sin(2 pi 30 t) + 0.01 N(0, 1)``, 60 s at 1 kHz: the model had 0.013 of the data's 0.50."""
    fs = 1000.0
    t = np.arange(60_000) / fs
    rng = np.random.default_rng(0)
    data = np.column_stack(
        [np.sin(2 * np.pi * 30 * t), 0.3 * np.sin(2 * np.pi * 47.3 * t + 1)]
    ) + 0.01 * rng.standard_normal((t.size, 2))
    model = tt.identify(data, fs).model
    plant = model.to_statespace()
    variance = plant.output_variance() + np.diag(plant.V)
    np.testing.assert_allclose(variance, data.var(axis=0), rtol=0.1)
    assert all(any("sharp line" in flag for flag in axis.fit.flags) for axis in model.axes)


def test_replay_refuses_a_delay_the_data_cannot_support_before_any_fit(tmp_path, monkeypatch):
    """``--delay 500`` on 600 samples designed a 1000-state LQG for 231 s before failing."""

    def never(*args, **kwargs):
        raise AssertionError("identify ran before the delay was checked")

    monkeypatch.setattr(importlib.import_module("ttlqg.identification"), "identify", never)
    path = tmp_path / "short.npy"
    np.save(path, np.random.default_rng(0).standard_normal((600, 2)))
    code, stderr = _run("replay", str(path), "--fs", "100", "--delay", "500")
    assert code == 2 and "delay must be at most 15 frames" in _one_error_line(stderr)


# --------------------------------------------------------------------------- files that lie


def test_decimal_comma_files_are_read_as_numbers(tmp_path):
    values = np.random.default_rng(0).standard_normal((400, 2))
    path = tmp_path / "comma.csv"
    path.write_text("tip;tilt\n" + "\n".join(f"{a:.6f};{b:.6f}".replace(".", ",") for a, b in values) + "\n")
    np.testing.assert_allclose(tt.read_telemetry(path), values, atol=1e-6)
    mixed = tmp_path / "mixed.csv"
    mixed.write_text("\n".join(["0,5;1,5"] * 200 + ["0.5;1.5"] * 200) + "\n")
    with pytest.raises(tt.TelemetryFormatError, match="decimal"):
        tt.read_telemetry(mixed)


def test_size_claims_in_headers_are_checked_before_any_allocation(tmp_path):
    header = np.lib.format.header_data_from_array_1_0(np.zeros((2, 2)))
    header["shape"] = (4_000_000_000, 2)
    huge = tmp_path / "huge.npy"
    with open(huge, "wb") as handle:
        np.lib.format.write_array_header_1_0(handle, header)
        handle.write(b"\0" * 64)
    with pytest.raises(tt.TelemetryFormatError, match="header declares shape"):
        tt.read_telemetry(huge)
    from astropy.io import fits

    good = tmp_path / "good.fits"
    fits.PrimaryHDU(np.zeros((300, 2))).writeto(good)
    raw = good.read_bytes().replace(b"NAXIS2  =                  300", b"NAXIS2  =         100000000000")
    (tmp_path / "huge.fits").write_bytes(raw)
    with pytest.raises(tt.TelemetryFormatError, match="header declares shape"):
        tt.read_telemetry(tmp_path / "huge.fits")
    written = good.read_bytes().replace(b"NAXIS2  =                  300", b"NAXIS2  =                 1E11")
    (tmp_path / "float.fits").write_bytes(written)  # astropy itself fails on a non-integer NAXIS
    with pytest.raises(tt.TelemetryFormatError, match=r"float\.fits: not a readable FITS file"):
        tt.read_telemetry(tmp_path / "float.fits")
    import h5py

    with h5py.File(tmp_path / "huge.h5", "w") as handle:  # declared, never written: the file stays small
        handle.create_dataset("tt", shape=(10**12, 2), dtype="f8", chunks=(1024, 2))
    with pytest.raises(tt.TelemetryFormatError, match="GiB"):
        tt.read_telemetry(tmp_path / "huge.h5")
    with pytest.raises(tt.ParameterError, match="pupil_pixels"):
        tt.optics.BenchConfig(pupil_pixels=100_000)


def test_empty_and_looping_files_are_named_errors(tmp_path):
    (tmp_path / "empty.npy").write_bytes(b"")
    code, stderr = _run("identify", str(tmp_path / "empty.npy"), "--fs", "100")
    assert code == 2 and "empty.npy" in _one_error_line(stderr)
    (tmp_path / "a").symlink_to(tmp_path / "b")
    (tmp_path / "b").symlink_to(tmp_path / "a")
    with pytest.raises(tt.TelemetryFormatError, match="symbolic links"):
        tt.read_telemetry(tmp_path / "a")


# --------------------------------------------------------------------------- messages and misuse


def test_controllers_and_state_spaces_refuse_what_they_cannot_do(disturbance, tmp_path):
    data = np.random.default_rng(0).standard_normal((500, 2)) * 0.01
    with pytest.raises(tt.ParameterError, match="designed for a delay of 2"):
        tt.replay(data, {"lqg": tt.LQG(disturbance.with_delay(2))}, 1)
    A = np.eye(2) * (0.5 + 0.1j)
    with pytest.raises(tt.ParameterError, match="A must be real"):
        tt.StateSpace(A, np.zeros((2, 1)), np.eye(2), np.zeros((2, 1)), np.eye(2), np.eye(2))
    with pytest.raises(tt.ParameterError, match="ar_order must be an integer >= 0, got -1"):
        tt.identify(data, FS, ar_order=-1)


def test_run_lqg_with_no_delay_is_not_causal(tmp_path):
    model = tt.identify(np.random.default_rng(1).standard_normal((3000, 2)), FS, refine=False).model
    model.save(tmp_path / "m.json")
    code, stderr = _run("run", "--controller", "lqg", "--model", str(tmp_path / "m.json"), "--delay", "0",
                        "--duration", "1", "--offline")  # fmt: skip
    assert code == 2 and ">= 1 frame" in _one_error_line(stderr)


def test_linearity_refuses_an_amplitude_the_mirror_would_clip_before_aligning(tmp_path):
    code, stderr = _run("bench", "linearity", "--amplitude", "5", "--out", str(tmp_path))
    assert code == 2 and "max_command" in _one_error_line(stderr)
    assert not (tmp_path / "alignment.png").exists()


def test_a_schedule_option_that_is_not_a_number_is_named_with_its_value():
    from ttlqg.realtime import parse_schedule

    with pytest.raises(tt.ParameterError, match="amplitude must be a number, got 'abc'"):
        parse_schedule("sine:amplitude=abc")


@pytest.mark.parametrize("version", [True, 1.0, "1", 2, None])
def test_a_model_file_of_another_version_is_refused(version):
    model = tt.identify(np.random.default_rng(1).standard_normal((3000, 2)), FS, refine=False).model
    data = json.loads(model.to_json())
    data["version"] = version
    with pytest.raises(tt.ParameterError, match=r"version must be one of \[1\]"):
        tt.DisturbanceModel.from_dict(data)


def test_unknown_fields_are_refused_at_every_level():
    model = tt.identify(np.random.default_rng(1).standard_normal((3000, 2)), FS, refine=False).model
    base = json.loads(model.to_json())
    for where in (base, base["axes"][0], base["axes"][0]["atmosphere"]):
        where["surprise"] = 1
        with pytest.raises(tt.ParameterError, match="unknown field"):
            tt.DisturbanceModel.from_dict(base)
        del where["surprise"]
    assert tt.DisturbanceModel.from_dict(base) == model


def test_a_noiseless_signal_is_refused_with_what_to_add():
    """A noiseless sine was fitted to 0.2% of its variance and replayed at 8e10 x a zero floor."""
    t = np.arange(60_000) / 1000.0
    data = np.column_stack([np.sin(2 * np.pi * 30 * t), np.random.default_rng(0).standard_normal(t.size)])
    with pytest.raises(tt.ParameterError, match="'tip' \\(column 0\\) is predictable to float64 rounding"):
        tt.identify(data, 1000.0)


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda d: d.__setitem__("axes", [[1, 2], [3, 4]]), r"'axes\[0\]' must be an object"),
        (lambda d: d["axes"][0].__setitem__("atmosphere", [1.9, -0.9]), "atmosphere' must be an object"),
        (lambda d: d["axes"][1]["vibrations"].append({"frequency": "7"}), "lacks"),
    ],
)
def test_a_malformed_model_file_is_an_error_naming_the_field(tmp_path, mutate, match):
    model = tt.identify(np.random.default_rng(1).standard_normal((3000, 2)), FS, refine=False).model
    data = json.loads(model.to_json())
    mutate(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(tt.ParameterError, match=match):
        tt.DisturbanceModel.load(path)
    code, stderr = _run("run", "--controller", "lqg", "--model", str(path), "--duration", "1", "--offline")
    assert code == 2 and "bad.json" in _one_error_line(stderr)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("misalignment", [0.1], "misalignment must be"),
        ("static_aberration", [0.04], "static_aberration must map"),
        ("seed", "abc", "seed must be"),
        ("pupil_pixels", 100_000, "pupil_pixels must be <="),
    ],
)
def test_a_malformed_bench_configuration_is_an_error_naming_the_field(tmp_path, field, value, match):
    config = tt.optics.BenchConfig().to_dict()
    config[field] = value
    path = tmp_path / "bench.json"
    path.write_text(json.dumps(config))
    with pytest.raises(tt.ParameterError, match=match):
        tt.optics.BenchConfig.load(str(path))
    code, stderr = _run("bench", "align", "--config", str(path), "--out", str(tmp_path / "out"))
    assert code == 2 and match in _one_error_line(stderr)


def test_library_warnings_do_not_reach_the_terminal(tmp_path):
    """astropy's note on a truncated FITS file was printed above the error."""
    from astropy.io import fits

    good = tmp_path / "good.fits"
    fits.PrimaryHDU(np.zeros((300, 2))).writeto(good)
    (tmp_path / "cut.fits").write_bytes(good.read_bytes()[:4000])
    done = subprocess.run(
        [sys.executable, "-m", "ttlqg.cli", "identify", str(tmp_path / "cut.fits"), "--fs", "100"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 2
    assert [line for line in done.stderr.splitlines() if line.strip()] == [_one_error_line(done.stderr)]


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX modes")
def test_atomic_writes_give_the_modes_an_ordinary_write_would(tmp_path):
    from ttlqg.outputs import write_text

    (tmp_path / "plain.txt").write_text("x")
    write_text(tmp_path / "new.txt", "x")
    assert (tmp_path / "new.txt").stat().st_mode == (tmp_path / "plain.txt").stat().st_mode
    existing = tmp_path / "kept.txt"
    existing.write_text("old")
    existing.chmod(0o600)
    write_text(existing, "new")
    assert existing.read_text() == "new" and existing.stat().st_mode & 0o777 == 0o600


def test_a_figure_format_matplotlib_cannot_write_is_refused_before_any_fit(telemetry, monkeypatch):
    def never(*args, **kwargs):
        raise AssertionError("identify ran before the figure path was checked")

    monkeypatch.setattr(importlib.import_module("ttlqg.identification"), "identify", never)
    code, stderr = _run("identify", str(telemetry), "--fs", "100", "--plot", str(telemetry.parent / "fit.xyz"))
    assert code == 2 and "not 'xyz'" in _one_error_line(stderr)


def test_files_that_are_not_runs_and_runs_too_long_for_memory_are_named_errors(telemetry):
    code, stderr = _run("export-aot", str(telemetry), "-o", str(telemetry.parent / "a.fits"))
    assert code == 2 and "x.npy: not a readable ttlqg experiment file" in _one_error_line(stderr)
    code, stderr = _run("run", "--controller", "integrator", "--duration", "1e9", "--offline")
    assert code == 2 and "GiB are available" in _one_error_line(stderr)
    code, stderr = _run("run", "--controller", "integrator", "--duration", "1", "--gain", "nan", "--offline")
    assert code == 2 and _one_error_line(stderr) == "error: gain must be finite, got nan"
