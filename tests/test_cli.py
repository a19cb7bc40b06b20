"""The ``ttlqg`` command: each command's output and files, and its error contract.

Every error is one ``error:`` line on stderr and exit status 2 (usage errors too), no
traceback unless ``--debug``; no output ever replaces an input; ``--help`` answers
without importing the numerical stack.
"""

from __future__ import annotations

import hashlib
import importlib
import io
import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tests.data_paths import KECK_CENTROIDS, KECK_COMMANDS, KECK_POL, SEAL_OPEN_LOOP, requires_shared_data

import ttlqg as tt
import ttlqg.tuning.evaluation  # replay binds identify at import: before, not under, a test's patch of it
from ttlqg import optics as op
from ttlqg import realtime as rt
from ttlqg.cli import cli
from ttlqg.controller_file import save_controller
from ttlqg.optics import BenchConfig

FS = 100.0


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


def test_cli_bench_commands(tmp_path):
    from click.testing import CliRunner

    from ttlqg.cli import cli

    runner = CliRunner()
    result = runner.invoke(cli, ["bench", "linearity", "--out", str(tmp_path), "--amplitude", "0.4"])
    assert result.exit_code == 0, result.output
    for name in ("alignment.png", "alignment.h5", "calibration.h5", "linearity.png", "linearity.json", "setup.h5"):
        assert (tmp_path / name).stat().st_size > 1000, name
    assert "linear range" in result.output and "best flat" in result.output
    setup = op.BenchSetup.load(tmp_path / "setup.h5")
    assert setup.linearity is not None and setup.linearity.amplitudes.max() == pytest.approx(0.4)
    np.testing.assert_array_equal(op.AlignmentResult.load(tmp_path / "alignment.h5").best_flat,
                                  setup.alignment.best_flat)  # fmt: skip
    result = CliRunner().invoke(cli, ["run", "--controller", "integrator", "--duration", "0.1", "--offline",
                                      "--detector-pixels", "96"])  # fmt: skip
    assert result.exit_code == 2 and "not one of the validated sizes [320, 240, 160, 128, 64]" in result.output
    bad = tmp_path / "bad.json"
    bad.write_text('{"pinhole_offset": 1.0}')
    result = runner.invoke(cli, ["bench", "align", "--config", str(bad), "--out", str(tmp_path)])
    assert result.exit_code == 2 and result.output.startswith("error: ") and "pinhole_offset" in result.output


def test_cli_run_prints_the_summary_of_its_telemetry_file(tmp_path, small_bench_json):
    from click.testing import CliRunner

    from ttlqg.cli import cli

    output, figures = tmp_path / "run.h5", tmp_path / "timing"
    arguments = ["run", "--controller", "integrator", "--gain", "0.5", "--schedule", "step:tip=0.05,start=5"]
    arguments += ["--duration", "1", "--config", small_bench_json, "--offline", "-o", str(output)]
    result = CliRunner().invoke(cli, [*arguments, "--plot-timing", str(figures)])
    assert result.exit_code == 0, result.output
    loaded = rt.ExperimentResult.load(output)
    assert loaded.reason == "completed" and loaded.arrays["frame"].size == 50
    assert f"rms tip {loaded.rms[0]:.4g}, tilt {loaded.rms[1]:.4g} rad" in result.output
    assert "dropped 0/50 frames" in result.output
    # Offline, the latency is the simulated read-out plus this host's compute time: said so.
    assert "offline: those times are the simulated read-out plus this machine's own compute" in " ".join(
        result.output.split()
    )
    # The step reaches the sensor whole, then is corrected: over the last 20 frames the
    # mean residual is within 4 standard errors of the sensor noise (~0.002 rad) of zero.
    assert loaded.residuals[5, 0] == pytest.approx(0.05, abs=0.01)
    assert abs(loaded.residuals[-20:, 0].mean()) < 0.002
    assert all((figures / name).stat().st_size > 0 for name in ("schedule.png", "delays.png", "drops.png"))


def test_cli_run_exits_non_zero_with_the_reason_and_keeps_the_telemetry(tmp_path, small_bench_json, monkeypatch):
    from click.testing import CliRunner

    import ttlqg.cli

    class FailsAtFrame10(tt.Integrator):
        def step(self, y):
            self.steps = getattr(self, "steps", 0) + 1
            if self.steps == 10:
                raise RuntimeError("actuator driver lost")
            return super().step(y)

    # The command builds its controller from the registry when it runs: patch the kind there.
    monkeypatch.setitem(importlib.import_module("ttlqg.controllers")._KINDS, "integrator", FailsAtFrame10)
    output = tmp_path / "failed.h5"
    arguments = ["run", "--controller", "integrator", "--schedule", "sine:amplitude=0.02,frequency=2"]
    result = CliRunner().invoke(
        ttlqg.cli.cli, [*arguments, "--duration", "1", "--config", small_bench_json, "--offline", "-o", str(output)]
    )
    assert result.exit_code == 2  # failed, with its telemetry saved
    last_line = result.output.strip().splitlines()[-1]
    assert last_line == "error: the run ended early: controller raised RuntimeError at frame 9: actuator driver lost"
    loaded = rt.ExperimentResult.load(output)
    assert loaded.arrays["frame"].size == 9  # frames 0-8 completed and saved
    assert loaded.reason.startswith("controller raised RuntimeError")


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2, reason="needs 2 CPUs")
def test_cli_run_in_real_time_pinned_restores_the_affinity(small_bench_json):
    from click.testing import CliRunner

    from ttlqg.cli import cli

    before = os.sched_getaffinity(0)
    arguments = ["run", "--controller", "integrator", "--schedule", "sine:amplitude=0.02,frequency=2"]
    result = CliRunner().invoke(cli, [*arguments, "--duration", "1", "--config", small_bench_json, "--pin-cpus"])
    assert result.exit_code == 0, result.output
    assert "real time" in result.output and "/50 frames" in result.output
    assert os.sched_getaffinity(0) == before


def test_cli_run_self_tune_prints_each_re_tune(tmp_path):
    from click.testing import CliRunner

    from ttlqg import realtime as rt
    from ttlqg.cli import cli
    from ttlqg.optics import BenchConfig

    config = tmp_path / "bench.json"
    BenchConfig(seed=12, pupil_pixels=24, detector_pixels=128, frame_rate=50.0).save(config)
    output = tmp_path / "run.h5"
    arguments = ["run", "--self-tune", "--tune-interval", "8", "--schedule", "noise:tip=0.005,tilt=0.005"]
    arguments += ["--duration", "17", "--config", str(config), "--offline", "-o", str(output)]
    result = CliRunner().invoke(cli, arguments)
    assert result.exit_code == 0, result.output
    events = rt.ExperimentResult.load(output).metadata["controller"]["self_tuning"]
    assert len(events) == 2
    printed = " ".join(result.output.split())  # the terminal wraps long lines
    for event in events:
        assert f"re-tune at frame {event['frame']}: " in printed and " ".join(event["reason"].split()) in printed
    refused = CliRunner().invoke(cli, ["run", "--duration", "1", "--config", str(config), "--offline"])
    assert refused.exit_code == 2 and "give one of --controller or --controller-file" in refused.output


def test_demo_command_rejects_bad_options():
    result = CliRunner().invoke(cli, ["demo", "--n-vibrations", "many"])
    assert result.exit_code == 2 and "must be a non-negative integer or 'auto'" in result.output


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    content=st.one_of(
        st.builds(  # a well-formed CSV of random values (some constant, some huge): it must get past the reader
            lambda seed, scale, rows: "\n".join(
                f"{a:.9g},{b:.9g}" for a, b in np.random.default_rng(seed).standard_normal((rows, 2)) * scale
            ).encode(),
            st.integers(0, 1000),
            st.sampled_from([1.0, 0.0, 1e-200, 1e200]),
            st.sampled_from([400, 300, 20]),
        ),
        st.binary(max_size=400),
        st.just(b""),
    ),
    args=st.sampled_from(
        [["--fs", "100"], ["--fs", "0"], ["--fs", "nan"], ["--fs", "100", "--ar-order", "-3"], ["--fs", "1e400"]]
    ),
)
def test_the_identify_command_ends_in_a_result_or_one_error_line(tmp_path_factory, content, args):
    folder = Path(tmp_path_factory.mktemp("cli"))
    path = folder / "x.csv"
    path.write_bytes(content)
    result = CliRunner().invoke(cli, ["identify", str(path), "--no-refine", *args, "-o", str(folder / "m.json")])
    assert result.exit_code in (0, 2), result.output
    assert "Traceback" not in result.stderr
    if result.exit_code == 2:
        lines = [line for line in result.stderr.splitlines() if line.strip()]
        assert lines[-1].startswith("error: ")
    assert path.read_bytes() == content


def test_the_tune_file_runs_in_replay_and_on_the_bench(broad_humps, tmp_path):
    data, fs = broad_humps
    telemetry = tmp_path / "x.npy"
    np.save(telemetry, data)
    result = CliRunner().invoke(cli, ["tune", str(telemetry), "--fs", f"{fs:g}", "--delay", "1", "--no-refine",
                                      "-o", str(tmp_path / "c.json")])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "(chosen)" in result.output
    replayed = CliRunner().invoke(cli, ["replay", str(telemetry), "--fs", f"{fs:g}", "--delay", "1", "--no-refine",
                                        "--controller-file", str(tmp_path / "c.json")])  # fmt: skip
    assert replayed.exit_code == 0, replayed.output
    assert "file" in replayed.output
    # On the bench: a controller file for the bench's rate runs like any other controller.
    bench = tmp_path / "bench.json"
    BenchConfig(pupil_pixels=30, detector_pixels=160, frame_rate=50.0, exposure=0.01, readout_time=0.005).save(bench)
    save_controller(tmp_path / "i.json", tt.Integrator(0.3), delay=1, fs=50.0)
    run = CliRunner().invoke(cli, ["run", "--controller-file", str(tmp_path / "i.json"), "--duration", "1",
                                   "--config", str(bench), "--offline", "-o", str(tmp_path / "run.h5")])  # fmt: skip
    assert run.exit_code == 0, run.output
    assert tt.realtime.ExperimentResult.load(tmp_path / "run.h5").arrays["frame"].size == 50
    wrong = CliRunner().invoke(cli, ["run", "--controller-file", str(tmp_path / "c.json"), "--duration", "1",
                                     "--config", str(bench), "--offline"])  # fmt: skip
    assert wrong.exit_code == 2 and "the loop runs at 50 Hz" in wrong.stderr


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


def test_an_unexpected_exception_is_one_error_line_and_debug_shows_the_traceback(telemetry, monkeypatch):
    def broken(*args, **kwargs):
        raise KeyError("surprise")

    monkeypatch.setattr(importlib.import_module("ttlqg.identification"), "identify", broken)
    code, stderr = _run("identify", str(telemetry), "--fs", "100")
    assert code == 2 and "KeyError" in _one_error_line(stderr)
    debug = CliRunner().invoke(cli, ["--debug", "identify", str(telemetry), "--fs", "100"])
    assert debug.exit_code == 2 and "Traceback" in debug.output and "KeyError: 'surprise'" in debug.output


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
    """Lazy imports (what makes `ttlqg --help` fast): importing the CLI loads no scipy or matplotlib."""
    code = "import sys, ttlqg.cli; print(sorted(m for m in ('scipy', 'matplotlib') if m in sys.modules))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert done.stdout.strip() == "[]"


def test_replay_of_constant_data_is_an_error_line(tmp_path):
    path = tmp_path / "c.npy"
    np.save(path, np.ones((3000, 2)))
    code, stderr = _run("replay", str(path), "--fs", "100", "--delay", "1")
    assert code == 2 and "constant" in _one_error_line(stderr)


def test_replay_refuses_a_delay_the_data_cannot_support_before_any_fit(tmp_path, monkeypatch):
    """``--delay 500`` on 600 samples designed a 1000-state LQG for 231 s before failing."""

    def never(*args, **kwargs):
        raise AssertionError("identify ran before the delay was checked")

    monkeypatch.setattr(importlib.import_module("ttlqg.identification"), "identify", never)
    path = tmp_path / "short.npy"
    np.save(path, np.random.default_rng(0).standard_normal((600, 2)))
    code, stderr = _run("replay", str(path), "--fs", "100", "--delay", "500")
    assert code == 2 and "delay must be at most 15 frames" in _one_error_line(stderr)


def test_empty_and_looping_files_are_named_errors(tmp_path):
    (tmp_path / "empty.npy").write_bytes(b"")
    code, stderr = _run("identify", str(tmp_path / "empty.npy"), "--fs", "100")
    assert code == 2 and "empty.npy" in _one_error_line(stderr)
    (tmp_path / "a").symlink_to(tmp_path / "b")
    (tmp_path / "b").symlink_to(tmp_path / "a")
    with pytest.raises(tt.TelemetryFormatError, match="symbolic links"):
        tt.read_telemetry(tmp_path / "a")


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


EXAMPLE_SERIES = Path(__file__).resolve().parent.parent / "examples" / "data" / "synthetic_openloop_100hz.npy"


def test_every_identification_option_reaches_replay_from_the_command_line(tmp_path):
    output = tmp_path / "replay.json"
    arguments = ["replay", str(EXAMPLE_SERIES), "--fs", "100", "--delay", "1", "--no-refine", "--n-vibrations", "2",
                 "--identify-option", "holdout=0.3", "--identify-option", "units=mas",
                 "--identify-option", "adequacy_delays=[1, 3]", "-o", str(output)]  # fmt: skip
    result = CliRunner().invoke(cli, arguments)
    assert result.exit_code == 0, result.output
    scores = json.loads(output.read_text())["scores"]
    options = scores["config"]["identify"]
    assert options["holdout"] == 0.3 and options["adequacy_delays"] == [1, 3] and options["n_vibrations"] == 2
    assert scores["model"]["units"] == "mas" and options["refine"] is False


@pytest.mark.parametrize(
    ("option", "message"),
    [
        ("refine=false", "use --refine/--no-refine for it"),
        ("holdot=0.3", "unknown option 'holdot'"),
        ("holdout", "must be NAME=VALUE"),
        ("holdout=0.9", r"holdout must be in \[0, 0.5\]"),
    ],
)
def test_a_bad_identification_option_is_refused_before_the_file_is_read(tmp_path, option, message):
    missing = tmp_path / "missing.npy"  # never opened: the options are checked first
    for command in ("identify", "replay", "tune"):
        arguments = [command, str(missing), "--fs", "100", "--identify-option", option]
        if command != "identify":
            arguments += ["--delay", "1", "-o", str(tmp_path / "out.json")]
        result = CliRunner().invoke(cli, arguments)
        assert result.exit_code == 2, (command, result.output)
        last = result.output.strip().splitlines()[-1]
        assert last.startswith("error: --identify-option") and re.search(message, last), last


def test_cli_run_takes_the_bench_from_a_file_resized_and_with_another_fidelity(tmp_path):
    """--bench-config, then --detector-pixels (the pupil scaled with it) and --fidelity, as the run's metadata says."""
    example = Path(__file__).resolve().parents[1] / "examples" / "bench_config.json"
    assert BenchConfig.load(example).frame_rate == 1000.0  # the documented example is a valid bench
    output = tmp_path / "run.h5"
    result = CliRunner().invoke(cli, ["run", "--controller", "integrator", "--duration", "0.1", "--offline",
                                      "--bench-config", str(example), "--detector-pixels", "128",
                                      "-o", str(output)])  # fmt: skip
    assert result.exit_code == 0, result.output
    config = rt.ExperimentResult.load(output).metadata["config"]
    assert (config["frame_rate"], config["detector_pixels"], config["pupil_pixels"]) == (1000.0, 128, 24)
    assert config["fidelity"] == "fourier"
    from ttlqg.cli.bench import _bench_config

    chosen = _bench_config(BenchConfig(), example, None, "quadratic")
    assert (chosen.fidelity, chosen.detector_pixels, chosen.exposure) == ("quadratic", 64, 5e-4)
    result = CliRunner().invoke(cli, ["run", "--controller", "integrator", "--duration", "0.1", "--offline",
                                      "--detector-pixels", "96"])  # fmt: skip
    assert result.exit_code == 2 and "not one of the validated sizes [320, 240, 160, 128, 64]" in result.output
    bad = tmp_path / "bad.json"
    bad.write_text('{"frame_rte": 1000}')
    result = CliRunner().invoke(cli, ["run", "--controller", "integrator", "--duration", "0.1", "--offline",
                                      "--bench-config", str(bad)])  # fmt: skip
    assert result.exit_code == 2
    assert "unknown bench configuration keys ['frame_rte']" in result.output


def test_run_help_lists_every_schedule_kind_with_its_defaults():
    """Each kind parse_schedule reads is in ``ttlqg run --help``, spelled as SCHEDULE_KINDS spells it, and parses."""
    from ttlqg.cli import cli
    from ttlqg.realtime.schedules import SCHEDULE_KINDS

    shown = CliRunner().invoke(cli, ["run", "--help"], terminal_width=200)
    assert shown.exit_code == 0
    text = " ".join(shown.output.split())
    for kind, spelled in SCHEDULE_KINDS.items():
        assert spelled in text, kind
        if kind != "file":  # the file's path is the user's
            rt.parse_schedule(spelled)
    with pytest.raises(tt.ParameterError, match="use one of none, step, impulse, sine, noise, file"):
        rt.parse_schedule("chirp:amplitude=1")


def _commands() -> list[list[str]]:
    import click

    from ttlqg.cli import cli

    names: list[list[str]] = []
    for name, command in cli.commands.items():
        names += [[name, sub] for sub in command.commands] if isinstance(command, click.Group) else [[name]]
    return names


def test_every_command_s_help_answers_without_the_numerical_stack():
    """``--help`` imports neither scipy nor matplotlib, numba or h5py (``run --help`` imported scipy: 0.8 s)."""
    code = textwrap.dedent("""
        import json, sys
        from ttlqg.cli import cli
        for args in json.loads(sys.argv[1]):
            try:
                cli([*args, "--help"], prog_name="ttlqg", standalone_mode=False)
            except SystemExit:
                pass
        print("imported:" + ",".join(m for m in ("scipy", "matplotlib", "numba", "h5py") if m in sys.modules))
    """)
    shown = subprocess.run([sys.executable, "-c", code, json.dumps(_commands())], capture_output=True, text=True,
                           timeout=120, check=True)  # fmt: skip
    assert shown.stdout.strip().splitlines()[-1] == "imported:"


def test_run_help_lists_the_controllers_the_registry_offers():
    from ttlqg.cli import cli
    from ttlqg.cli.app import BENCH_CONTROLLER_KINDS
    from ttlqg.realtime.bench_run import bench_kinds

    assert BENCH_CONTROLLER_KINDS == bench_kinds()
    shown = CliRunner().invoke(cli, ["run", "--help"], terminal_width=200)
    assert "[" + "|".join(bench_kinds()) + "]" in shown.output


def test_a_warning_is_printed_once(tmp_path):
    """Logged by the identification and returned with the replay's result: one ``warning:`` line, not two."""
    rng = np.random.default_rng(0)
    t = np.arange(6000) / 100.0
    line = 0.01 * np.sin(2 * np.pi * 19.94 * t) + 0.001 * rng.standard_normal(t.size)  # a line no PSD bin resolves
    walk = 0.001 * rng.standard_normal(t.size) + np.cumsum(1e-4 * rng.standard_normal(t.size))
    np.save(tmp_path / "line.npy", np.stack([line, walk], axis=1))
    ran = subprocess.run([sys.executable, "-m", "ttlqg.cli", "replay", str(tmp_path / "line.npy"), "--fs", "100",
                          "--delay", "1"], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert ran.returncode == 0, ran.stderr
    warned = [text for text in ran.stderr.splitlines() if "warning" in text.lower()]
    assert any("sharp line at 19.9" in text for text in warned), ran.stderr
    assert all(text.startswith("warning: ") for text in warned)  # one style
    starts = [text[:60] for text in warned]
    assert len(starts) == len(set(starts))  # each once


def test_the_delay_modes_table_leaves_a_mode_never_seen_empty_and_says_what_its_columns_are():
    from rich.console import Console

    from ttlqg.cli.tables import delay_modes_table
    from ttlqg.markov_delay import MarkovDelay

    chain = MarkovDelay((1.09, 2.09), np.array([[1.0, 0.0], [0.5, 0.5]]))  # mode 2 is never entered
    assert chain.stationary[1] < 1e-12
    console = Console(width=200, record=True)
    console.print(delay_modes_table(chain))
    text = console.export_text()
    assert "0 (never seen)" in text and "never left" in text and "inf" not in text
    assert "The loop's delay modes: mean delay 1.090 frames" in text and "mean run: frames a mode lasts" in text


def test_the_demo_says_what_the_delay_modes_mean():
    from ttlqg.demo.run import delay_modes_sentence

    one = delay_modes_sentence((1.09, 2.09), (1.0, 0.0), None)
    assert "2.09" not in one and "the mode-dependent LQG is the fixed design" in one
    assert "no better than" in delay_modes_sentence((1.0, 2.0), (0.9, 0.1), -0.00002)  # never "-0.0% below"
    assert "12.5% below" in delay_modes_sentence((1.0, 2.0), (0.9, 0.1), 0.125)


def test_the_readme_examples_write_only_under_out():
    """The README's commands leave the repository's root clean: every output option points under ``out/``."""
    readme = (Path(__file__).parents[1] / "README.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```bash\n(.*?)```", readme, flags=re.S)
    targets = re.findall(r"(?:^|\s)(?:-o|--output|--plot|--plot-timing|--out)\s+(\S+)", "\n".join(blocks))
    assert targets
    bench_folders = {"DIR"}  # a placeholder the text explains
    stray = [t for t in targets if not t.startswith("out/") and t not in bench_folders]
    assert not stray, stray
    assert "out/" in (Path(__file__).parents[1] / ".gitignore").read_text().split()


def test_the_demo_table_folds_in_a_narrow_terminal_instead_of_cutting_and_says_its_latency_unit():
    from rich.console import Console

    from ttlqg.cli.tables import demo_table

    run = {"name": "integrator", "rms": [0.00123, 0.00456], "achieved_over_predicted": [1.012, 0.987],
           "dropped": 3, "frames": 3000, "exposure_to_command_frames": [0.81, 1.02]}  # fmt: skip
    summary = {"delay_used_frames": 1.09, "controllers": {"integrator": run, "lqg": {**run, "name": "lqg"}}}
    for width in (80, 60):  # at 60 rich's default cuts cells ("…"); these fold
        console = Console(width=width, record=True, file=io.StringIO())
        console.print(demo_table(summary, 100.0))
        text = console.export_text()
        assert "…" not in text, width
        assert width < 80 or ("(frames)" in text and "achieved" in text and "predicted" in text)
