"""The end-to-end demo (quick settings): files, report numbers against the telemetry, physics, rendering."""

from __future__ import annotations

import base64
import html
import json
import re
import shutil
import subprocess
from html.parser import HTMLParser

import numpy as np
import pytest

import ttlqg as tt
from ttlqg.demo import FIGURES, DemoSettings, injected_disturbance, measured_mean_square, run_demo, write_demo
from ttlqg.demo.result import CHECK_ALPHA, prediction_p_value
from ttlqg.demo.settings import ACQUISITION_FILE
from ttlqg.realtime import ExperimentResult

CONTROLLERS = ("openloop", "integrator", "lqg")


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """One quick demo for the whole module, offline: its physics does not depend on the host's load.

    (The real-time loop itself is tested by tests/test_realtime.py; its timing by
    benchmarks/bench_realtime.py.)
    """
    folder = tmp_path_factory.mktemp("demo")
    result = run_demo(DemoSettings.quick_settings(realtime=False), telemetry_folder=folder)
    _WRITTEN_BY_THE_RUNS.extend(sorted(p.name for p in folder.iterdir()))
    write_demo(result, folder)
    return result


_WRITTEN_BY_THE_RUNS: list[str] = []


def test_run_demo_writes_only_the_runs_telemetry_and_write_demo_the_rest(demo):
    """run_demo computes; its runs save their telemetry as they go (a failure keeps it); write_demo writes the rest."""
    runs = [run.file for run in demo.runs.values()] + [demo.self_tuning.file]
    assert _WRITTEN_BY_THE_RUNS == sorted(["openloop_acquisition.h5", "delay_steps.h5", *runs])
    assert tt.IdentificationResult.load(demo.telemetry_folder / "identification.h5") == demo.identification


def test_the_whole_result_saves_and_loads_with_the_same_summary_and_report(demo, tmp_path):
    """demo.h5 holds every part; the loaded result gives the same numbers and writes the report again."""
    from ttlqg.demo import DemoResult

    again = DemoResult.load(demo.telemetry_folder / "demo.h5")
    summary = json.loads(json.dumps(demo.summary()))
    assert json.loads(json.dumps(again.summary())) == summary
    report = write_demo(again, tmp_path)
    assert _parse(report).cells == _parse(demo.telemetry_folder / "report.html").cells


class _Report(HTMLParser):
    """Collects the data-key cells, the images and every link of a report."""

    def __init__(self):
        super().__init__()
        self.cells: dict[str, tuple[float, str]] = {}
        self.images: list[str] = []
        self.links: list[str] = []
        self._open: tuple[str, float] | None = None

    def handle_starttag(self, tag, attrs):
        attributes = dict(attrs)
        if "data-key" in attributes and "data-value" in attributes:
            self._open = (attributes["data-key"], float(attributes["data-value"]))
        if tag == "img":
            self.images.append(attributes.get("src", ""))
        for name in ("href", "src"):
            if name in attributes and tag != "img":
                self.links.append(attributes[name])

    def handle_data(self, data):
        if self._open is not None:
            key, value = self._open
            self.cells[key] = (value, data.strip())
            self._open = None


def _parse(path) -> _Report:
    parser = _Report()
    parser.feed(path.read_text(encoding="utf-8"))
    return parser


def test_demo_writes_every_file(demo):
    names = {p.name for p in demo.telemetry_folder.iterdir()}
    expected = {"report.html", "summary.json", "model.json", "calibration.h5", "openloop_acquisition.h5"}
    expected |= {"delay_steps.h5"} | {f"closed_loop_{key}.h5" for key in CONTROLLERS}
    expected |= {name for name, _, _ in FIGURES.values()}
    assert expected <= names
    model = tt.DisturbanceModel.load(demo.telemetry_folder / "model.json")
    assert model.fs == demo.fs and model.n_axes == 2


def test_report_is_self_contained_and_embeds_every_figure(demo):
    report = _parse(demo.telemetry_folder / "report.html")
    assert len(report.images) == len(FIGURES)
    for source in report.images:
        assert source.startswith("data:image/png;base64,")
        assert base64.b64decode(source.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    text = (demo.telemetry_folder / "report.html").read_text(encoding="utf-8")
    assert not re.search(r"(src|href)=['\"]?(https?:)?//", text), "the report must not reach the network"


def test_summary_table_holds_the_numbers_of_the_result_files(demo):
    """Every number of the summary table, recomputed from the HDF5 files, the model JSON and summary.json."""
    cells = _parse(demo.telemetry_folder / "report.html").cells
    summary = json.loads((demo.telemetry_folder / "summary.json").read_text())
    settle = summary["settle_frames"]
    model = tt.DisturbanceModel.load(demo.telemetry_folder / "model.json")
    plant = model.to_statespace(delay=summary["delay_used_frames"])
    n_acquisition = ExperimentResult.load(demo.telemetry_folder / ACQUISITION_FILE).arrays["frame"].size
    for key in CONTROLLERS:
        result = ExperimentResult.load(demo.telemetry_folder / f"closed_loop_{key}.h5")
        assert result.completed
        achieved = measured_mean_square(result, settle)
        parameters = result.metadata["controller"]
        if key == "openloop":
            controller = tt.OpenLoop(2)
        elif key == "integrator":
            controller = tt.Integrator(parameters["gain"], parameters["leak"])
        else:
            controller = tt.LQG(plant)
        predicted = tt.predicted_variance(plant, controller)
        for a, axis in enumerate(("tip", "tilt")):
            value, shown = cells[f"{key}.rms.{axis}"]
            assert value == pytest.approx(np.sqrt(achieved[a]), rel=1e-12)
            assert shown == f"{np.sqrt(achieved[a]):.4g}"
            value, shown = cells[f"{key}.achieved_over_predicted.{axis}"]
            assert value == pytest.approx(achieved[a] / predicted[a], rel=1e-9)
            assert shown.split()[0] == f"{achieved[a] / predicted[a]:.3f}"
            # +-: the run's sampling error and the model's (the acquisition's, for this controller), combined.
            n_kept = int(np.count_nonzero(result.kept[settle:]))
            errors = [tt.variance_standard_error(plant, controller, n)[a] for n in (n_kept, n_acquisition)]
            assert shown.split()[-1] == f"{np.hypot(*errors) / predicted[a]:.2f}"
            value, _ = cells[f"{key}.predicted_rms.{axis}"]
            assert value == pytest.approx(np.sqrt(predicted[a]), rel=1e-9)
            if key != "openloop":  # replayed on the paired open-loop run's measurements
                open_loop = ExperimentResult.load(demo.telemetry_folder / "closed_loop_openloop.h5")
                replayed = tt.replay(open_loop.interpolated_residuals(), {key: controller}, plant.delay)[key]
                expected = achieved[a] / np.mean(replayed.residuals[settle:, a] ** 2)
                assert cells[f"{key}.achieved_over_replayed.{axis}"][0] == pytest.approx(expected, rel=1e-9)
        value, shown = cells[f"{key}.dropped"]
        assert value == result.n_dropped and shown.split(" (")[0] == f"{result.n_dropped}/{result.arrays['frame'].size}"
        assert summary["controllers"][key]["dropped_by_cause"] == result.drops_by_cause()
        latency = result.latency_percentiles()["exposure_to_command"]
        for name, expected in zip(("p50", "p99", "max"), latency, strict=True):
            assert cells[f"{key}.latency.{name}"][0] == pytest.approx(expected, rel=1e-12)
    lqg_rms = np.sqrt(measured_mean_square(ExperimentResult.load(demo.telemetry_folder / "closed_loop_lqg.h5"), settle))
    for key in ("openloop", "integrator"):
        saved = ExperimentResult.load(demo.telemetry_folder / f"closed_loop_{key}.h5")
        other = np.sqrt(measured_mean_square(saved, settle))
        for a, axis in enumerate(("tip", "tilt")):
            assert cells[f"improvement.{key}.{axis}"][0] == pytest.approx(other[a] / lqg_rms[a], rel=1e-12)
    assert cells["delay.frames"][0] == pytest.approx(summary["delay"]["frames"])


def test_report_says_which_bench_ran_and_why(demo):
    text = (demo.telemetry_folder / "report.html").read_text(encoding="utf-8")
    lead = re.search(r"<span id='bench-choice'>Bench: ([^<]*)</span>", text)
    assert lead is not None
    bench = demo.bench
    assert lead.group(1).startswith(f"a {bench.detector_pixels} x {bench.detector_pixels} fourier bench")
    assert "offline" in lead.group(1) and "offline" in text
    summary = json.loads((demo.telemetry_folder / "summary.json").read_text())
    assert summary["bench"]["detector_pixels"] == bench.detector_pixels
    assert summary["bench_description"] == demo.bench_description()


def test_demo_fitted_to_the_machine_records_its_choice(monkeypatch, tmp_path):
    """With fit_to_machine the demo runs the chosen bench and its report names it and the reason."""
    from ttlqg.demo import run as demo_module
    from ttlqg.optics.budget import BenchChoice, FrameCost

    chosen = tt.optics.BenchConfig(pupil_pixels=16, detector_pixels=64)
    tried = [{"detector_pixels": 128, "fidelity": "fourier", "shortfall": "a frame takes 9.00 ms (p99)"}]

    def fake_fit(config, **_):
        return BenchChoice(chosen, config, FrameCost(1e-3, 2e-3, 2e-3, 1e-4, 40), [*tried, {"shortfall": None}])

    monkeypatch.setattr(demo_module, "choose_bench", fake_fit)
    settings = DemoSettings.quick_settings()  # stopped before the acquisition, below
    captured = {}

    def stop_after_choice(*args, **kwargs):
        captured["config"] = args[0]
        raise RuntimeError("stop here")

    monkeypatch.setattr(demo_module, "SimulatedBench", stop_after_choice)
    with pytest.raises(RuntimeError, match="stop here"):
        run_demo(settings)
    assert captured["config"] == chosen  # every stage runs on the chosen bench
    choice = fake_fit(settings.bench)
    assert "does not keep up on this machine (a frame takes 9.00 ms (p99))" in choice.describe()


def test_quick_demo_physics(demo):
    """LQG beats the integrator, notches every vibration, and its variance is near the prediction."""
    summary = demo.summary()
    runs = summary["controllers"]
    assert np.all(np.array(runs["lqg"]["rms"]) < np.array(runs["integrator"]["rms"]))
    assert np.all(np.array(runs["integrator"]["rms"]) < np.array(runs["openloop"]["rms"]))
    for row in summary["notch_depth_db"]:
        assert row["lqg"] < -10.0, row
    # The bench's command lands before the next exposure; the mirror's 1.5 ms lag moves
    # a few percent of the response one frame later.
    assert 1.0 < summary["delay"]["frames"] < 1.2
    found = [[v.frequency for v in axis.vibrations] for axis in demo.model.axes]
    for index, axis in enumerate(injected_disturbance(demo.fs).axes):
        for vibration in axis.vibrations:
            assert min(abs(np.array(found[index]) - vibration.frequency)) < 0.3
    # 8 s runs offline: the LQG residual is nearly white (about 4% standard error on its
    # variance); a broken loop (no prediction, a wrong delay) is off by factors of 2-10.
    # The full demo reports the 10% comparison in real time.
    ratio = np.array(runs["lqg"]["achieved_over_predicted"])
    assert np.all(np.abs(ratio - 1) < 0.6), ratio
    replayed = np.array(runs["lqg"]["achieved_over_replayed"])
    assert np.all(np.abs(replayed - 1) < 0.6), replayed
    # The checks are the stated rule (the rule itself, not its outcome).
    p_values = np.array([runs[key]["prediction_p_value"] for key in ("integrator", "lqg")])
    assert np.all((0 < p_values) & (p_values <= 1))
    assert summary["checks"]["achieved_consistent_with_predicted"] == bool(np.all(p_values >= CHECK_ALPHA))


def test_the_prediction_p_value_is_the_ratio_of_two_mean_squares():
    """Simulated mean squares of a chi-square shape: the p-value is uniform, and ~0.27% fall below CHECK_ALPHA."""
    rng = np.random.default_rng(4)
    nu_run, nu_model, n = 60.0, 200.0, 40_000
    achieved = rng.chisquare(nu_run, n) / nu_run
    model = rng.chisquare(nu_model, n) / nu_model
    stderr = np.sqrt(2.0 / np.array([nu_run, nu_model]))
    p = prediction_p_value(achieved, model, np.full(n, stderr[0]) * model, np.full(n, stderr[1]) * model)
    # Uniform on (0, 1]: its deciles (each 10% +- 0.5% at n = 40000, 3 sigma's).
    counts = np.histogram(p, bins=10, range=(0, 1))[0] / n
    np.testing.assert_allclose(counts, 0.1, atol=0.005)
    assert abs(np.mean(p < CHECK_ALPHA) - CHECK_ALPHA) < 0.0015
    # A ratio at the median is the most probable; a doubled variance is not (nu = 60 and 200).
    assert prediction_p_value(np.array([1.0]), np.array([1.0]), np.array([0.18]), np.array([0.1]))[0] > 0.9
    assert prediction_p_value(np.array([2.0]), np.array([1.0]), np.array([0.18]), np.array([0.1]))[0] < 1e-3


def _browser() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        path = shutil.which(name)
        if path:
            return path
    return None


def test_report_renders_in_headless_chromium(demo, tmp_path):
    browser = _browser()
    if browser is None:
        pytest.skip("no Chromium found (.ci/run installs Debian's chromium package where it can)")
    url = (demo.telemetry_folder / "report.html").resolve().as_uri()
    flags = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", f"--user-data-dir={tmp_path}"]
    dom = subprocess.run(
        [*flags, "--virtual-time-budget=10000", "--dump-dom", url], capture_output=True, text=True, timeout=120
    )
    assert dom.returncode == 0, dom.stderr[-2000:]
    loaded = re.search(r'data-figures-loaded="(\d+)/(\d+)"', dom.stdout)
    assert loaded is not None, "the report's load script did not run"
    assert int(loaded.group(1)) == int(loaded.group(2)) == len(FIGURES)
    assert "summary-table" in dom.stdout
    screenshot = tmp_path / "first_screen.png"
    shot = subprocess.run(
        [*flags, "--window-size=1280,1000", f"--screenshot={screenshot}", url], capture_output=True, timeout=120
    )
    assert shot.returncode == 0 and screenshot.stat().st_size > 10_000


def test_demo_stops_when_the_disturbance_exceeds_the_linear_range():
    from ttlqg.demo import DemoError
    from ttlqg.demo.run import _check_linear_range

    class Narrow:
        def linear_range(self):
            return np.array([0.05, 0.3])

    with pytest.raises(DemoError, match=r"linearity check failed: the tip linear range 0\.05 rad"):
        _check_linear_range(Narrow(), injected_disturbance(100.0))


def test_report_has_the_self_tuning_run(demo):
    """The self-tuning run: its telemetry holds the re-tunes the summary and the report show."""
    summary = json.loads((demo.telemetry_folder / "summary.json").read_text())
    tuning = summary["self_tuning"]
    saved = ExperimentResult.load(demo.telemetry_folder / tuning["file"])
    events = saved.metadata["controller"]["self_tuning"]
    assert events and [e["frame"] for e in events] == [e["frame"] for e in tuning["events"]]
    assert tuning["switches"] == [e["frame"] for e in events if e["accepted"]]
    text = (demo.telemetry_folder / "report.html").read_text(encoding="utf-8")
    assert "id='self-tuning'" in text and "id='figure-self_tuning'" in text
    for event in events:
        assert html.escape(event["reason"]) in text
    if tuning["switches"]:
        switch = tuning["switches"][0]
        settle = summary["settle_frames"]
        after = np.mean(saved.interpolated_residuals()[switch + settle :] ** 2, axis=0)
        np.testing.assert_allclose(np.sqrt(after), tuning["rms_after"], rtol=1e-12)


def test_report_shows_the_model_in_continuous_time_agreeing_with_its_discrete_form(demo):
    summary = json.loads((demo.telemetry_folder / "summary.json").read_text())
    form = summary["continuous_form"]
    text = (demo.telemetry_folder / "report.html").read_text(encoding="utf-8")
    assert "The model in continuous time" in text
    if not form["available"]:  # a model with a residual: the report says why there is no continuous form
        assert "residual" in form["reason"] and "No continuous-time form" in text
        return
    if form["exact"]:  # at the demo's rate the two forms are one process
        assert max(axis["autocovariance_error"] for axis in form["axes"]) < 1e-6
        assert form["lqg_variance_ratio"] == pytest.approx(1.0, abs=1e-6)
    else:  # a line the embedding could only approach: the report states by how much
        assert "closest valid" in text and form["lqg_variance_ratio"] < 1.05


def test_report_shows_the_delay_modes_of_the_step_run(demo):
    from ttlqg.realtime import estimate_delay_modes

    summary = json.loads((demo.telemetry_folder / "summary.json").read_text())
    modes = summary["delay_modes"]
    again = estimate_delay_modes(demo.delay_run, base_delay=summary["delay_used_frames"])
    assert modes["delays"] == list(again.delays)
    np.testing.assert_allclose(modes["shares"], again.stationary, rtol=1e-12)
    text = (demo.telemetry_folder / "report.html").read_text(encoding="utf-8")
    assert "which command each exposure saw" in text
    if len(modes["delays"]) == 1:
        assert modes["comparison"] is None and "the delay does not jump" in text
    else:
        assert "below the best fixed-delay design" in text and modes["comparison"]["mode_dependent_gain"] >= 0


class _FailingLQG(tt.Integrator):
    """Stands in for the demo's LQG and fails at its first step: a run that ends part-way."""

    def __init__(self, plant):
        super().__init__(0.3)
        self.name = "failing LQG"

    def step(self, y):
        raise RuntimeError("a fault injected at the first step")


@pytest.fixture(scope="module")
def stopped_demo(tmp_path_factory):
    """An offline demo whose LQG run fails: the error, its progress and the folder they were written to."""
    from ttlqg.demo import DemoError, write_incomplete_demo
    from ttlqg.demo import run as demo_module

    folder = tmp_path_factory.mktemp("stopped")
    (folder / "demo.h5").write_bytes(b"an earlier complete demo's result")
    settings = DemoSettings.quick_settings(realtime=False, self_tune=False, open_loop_seconds=10.0,
                                           closed_loop_seconds=2.0)  # fmt: skip
    patch = pytest.MonkeyPatch()
    patch.setattr(demo_module, "LQG", _FailingLQG)
    try:
        with pytest.raises(DemoError) as caught:
            run_demo(settings, telemetry_folder=folder)
    finally:
        patch.undo()
    write_incomplete_demo(caught.value.progress, folder)
    return caught.value, folder


def test_a_demo_that_stops_part_way_says_what_completed_and_why(stopped_demo):
    error, folder = stopped_demo
    assert "closed-loop runs stage" in str(error) and "a fault injected at the first step" in str(error)
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["complete"] is False and summary["failed_stage"] == "closed-loop runs"
    statuses = {name: stage["status"] for name, stage in summary["stages"].items()}
    assert statuses == {"bench start-up": "completed", "acquisition and identification": "completed",
                        "delay measurement": "completed", "closed-loop runs": "failed"}  # fmt: skip
    assert list(summary["runs"]) == ["acquisition", "delay", "openloop", "integrator"]  # the LQG's never completed
    for key in ("openloop", "integrator"):
        run = summary["runs"][key]
        saved = ExperimentResult.load(folder / run["file"])  # its telemetry, kept
        assert run["frames"] == saved.arrays["frame"].size and run["dropped"] == saved.n_dropped
        kept = saved.residuals[saved.kept]
        np.testing.assert_allclose(run["rms"], np.sqrt(np.mean(kept**2, axis=0)), rtol=1e-12)
        assert set(run["dropped_by_cause"]) == {"startup", "bench", "loop", "host"}
    assert not (folder / "demo.h5").exists()  # an earlier complete result is not left beside this one
    report = (folder / "report.html").read_text(encoding="utf-8")
    assert "INCOMPLETE" in report.split("</title>")[0]
    cells = _parse(folder / "report.html").cells
    assert cells["runs.integrator.rms.tip"][0] == summary["runs"]["integrator"]["rms"][0]
    assert "runs.lqg.rms.tip" not in cells


def test_the_incomplete_report_renders_in_headless_chromium(stopped_demo, tmp_path):
    browser = _browser()
    if browser is None:
        pytest.skip("no Chromium found (.ci/run installs Debian's chromium package where it can)")
    _, folder = stopped_demo
    flags = [browser, "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={tmp_path}"]
    dom = subprocess.run([*flags, "--dump-dom", (folder / "report.html").resolve().as_uri()],
                         capture_output=True, text=True, timeout=120)  # fmt: skip
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert 'data-complete="false"' in dom.stdout and 'data-failed-stage="closed-loop runs"' in dom.stdout
    assert 'data-status="failed"' in dom.stdout and "did not finish" in dom.stdout


def test_the_demo_command_writes_the_incomplete_report_and_fails(stopped_demo, monkeypatch, tmp_path):
    """`ttlqg demo` that stops: one error line, exit 2, and the incomplete summary and report in --out."""
    from click.testing import CliRunner

    import ttlqg.demo
    from ttlqg.cli import cli

    error, _ = stopped_demo

    def stops(*args, **kwargs):
        raise error

    monkeypatch.setattr(ttlqg.demo, "run_demo", stops)
    result = CliRunner().invoke(cli, ["demo", "--quick", "--out", str(tmp_path / "out")])
    assert result.exit_code == 2
    errors = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "closed-loop runs stage" in errors[0]
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["complete"] is False
    assert (tmp_path / "out" / "report.html").exists()


def test_a_re_tune_without_an_adequacy_says_why_in_the_report():
    """The self-tuning table showed "-, -" for a verdict not computed; it says what is missing, with a note."""
    from ttlqg.demo.report import _adequacy_cell

    assert _adequacy_cell([1.012, None]) == "1.012, n/a"
    assert _adequacy_cell(None) == "no model" and _adequacy_cell([]) == "no model"
    assert "-" not in _adequacy_cell([None, None])
