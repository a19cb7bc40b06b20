"""The demo's HTML report: one self-contained file (figures embedded as PNG data URIs, no network).

:func:`write_report` writes ``report.html``: the summary table first (RMS per
axis and controller, achieved over predicted variance, dropped frames, latency), the
checks, then each figure with a caption that says what to look for, the identified and
injected models, the measured delay, the configuration, software version and run date.

Every number in the summary table is a ``<td>`` carrying ``data-key`` (for example
``lqg.rms.tip``) and ``data-value`` (full precision), so a test can read the table back
and compare it with the telemetry files. An inline script counts the figures the browser
decoded and writes ``data-figures-loaded="n/N"`` on ``<body>``.
"""

from __future__ import annotations

import base64
import html
import json
import platform
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .._version import __version__
from ..disturbance import AXIS_NAMES
from ..identification.report import plus_minus
from ..outputs import write_text
from .figures import FIGURES
from .result import CHECK_ALPHA, CHECK_SIGMAS

if TYPE_CHECKING:
    from .progress import DemoProgress
    from .result import DemoResult

__all__ = ["write_report", "write_incomplete_report"]


def write_report(
    demo: DemoResult,
    path: str | Path,
    summary: dict[str, Any] | None = None,
    *,
    figures: dict[str, Path] | None = None,
) -> Path:
    """Write the self-contained HTML report of a demo run (module docstring).

    Parameters
    ----------
    demo : DemoResult
        The run.
    path : str or Path
        The HTML file; the files section lists the files beside it.
    summary : dict, optional
        ``demo.summary()`` if already computed.
    figures : dict of str to Path, optional
        The PNG files of :func:`write_figures`, embedded; without them the report has no
        figures section.

    Returns
    -------
    Path
    """
    summary = summary or demo.summary()
    path = Path(path)
    parts = [
        _head(demo),
        _summary_section(summary),
        _checks_section(summary),
        _self_tuning_section(summary),
        _figures_section(figures or {}),
        _model_section(demo),
        _continuous_section(summary),
        _delay_section(summary),
        _configuration_section(demo, summary),
        _files_section(path.parent),
        "</main></body></html>\n",
    ]
    write_text(path, "\n".join(parts))
    return path


# ---------------------------------------------------------------------------- sections

_STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 0; color: #1d2125; background: #fafafa; }
main { max-width: 1150px; margin: 0 auto; padding: 1.2em 2em 4em; }
h1 { font-size: 1.6em; margin-bottom: 0.2em; } h2 { margin-top: 1.8em; border-bottom: 1px solid #ccd; }
p.lead { color: #445; margin-top: 0; }
table { border-collapse: collapse; margin: 0.6em 0; font-size: 0.92em; background: white; }
th, td { border: 1px solid #ccd; padding: 0.28em 0.6em; text-align: right; }
th { background: #eef0f4; } td.name, th.name { text-align: left; }
td.pass { color: #176b2c; font-weight: 600; } td.fail { color: #a31515; font-weight: 600; }
figure { margin: 1.4em 0; background: white; border: 1px solid #dde; padding: 0.6em; }
figure img { max-width: 100%; height: auto; display: block; margin: 0 auto; }
figcaption { font-size: 0.92em; color: #334; margin-top: 0.4em; } figcaption b { color: #111; }
details { margin: 0.6em 0; } pre { background: #f1f2f5; padding: 0.6em; overflow-x: auto; font-size: 0.85em; }
.small { font-size: 0.88em; color: #556; }
"""

_SCRIPT = """
window.addEventListener("load", function () {
  var images = document.querySelectorAll("figure img");
  var loaded = 0;
  images.forEach(function (img) { if (img.complete && img.naturalWidth > 0) { loaded += 1; } });
  document.body.setAttribute("data-figures-loaded", loaded + "/" + images.length);
});
"""


def _head(demo: DemoResult) -> str:
    s = demo.settings
    mode = "quick demo" if s.quick else "demo"
    # A bench process that measured itself over budget before a run: recorded there, said here.
    warnings = "".join(
        f"<span class='budget-warning'>Before the {html.escape(run.controller.name)} run: "
        f"{html.escape(warning)}.</span> "
        for run in demo.runs.values()
        if (warning := run.result.budget_warning)
    )
    return (
        "<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
        f"<title>ttlqg {mode}: LQG tip-tilt control on the simulated FAST bench</title>"
        f"<style>{_STYLE}</style><script>{_SCRIPT}</script></head>\n<body><main>"
        f"<h1>LQG tip-tilt control on the simulated FAST bench</h1>"
        f"<p class='lead'>ttlqg {html.escape(__version__)} {mode}, run {html.escape(demo.started_utc)} on "
        f"{html.escape(platform.node())}: the experiment of the SEAL paper (section 4) on a "
        f"{demo.bench.detector_pixels}&times;{demo.bench.detector_pixels} simulated bench at {demo.fs:g} Hz. "
        f"<span id='bench-choice'>Bench: {html.escape(demo.bench_description())}.</span> "
        f"{warnings}"
        f"Open loop {s.open_loop_seconds:g} s (offline) for identification, then "
        f"{s.closed_loop_seconds:g} s per controller {'in real time' if s.realtime else 'offline'} "
        "on the same disturbance, a realisation "
        "the identification never saw. Units: radians RMS of wavefront phase (mirror command units).</p>"
    )


def _cell(key: str, value: float, text: str | None = None) -> str:
    shown = text if text is not None else f"{value:.4g}"
    return f"<td data-key='{key}' data-value='{value!r}'>{shown}</td>"


def _dropped_cell(key: str, run: dict[str, Any]) -> str:
    """A run's dropped frames out of its frames, with the causes that dropped any (``data-key``: ``key.dropped``)."""
    causes = ", ".join(f"{name} {count}" for name, count in run["dropped_by_cause"].items() if count)
    shown = f"{run['dropped']}/{run['frames']}" + (f" ({html.escape(causes)})" if causes else "")
    return _cell(f"{key}.dropped", run["dropped"], shown)


def _summary_section(summary: dict[str, Any]) -> str:
    rows = []
    for key, run in summary["controllers"].items():
        cells = [f"<td class='name'>{html.escape(run['name'])}</td>"]
        for a, axis in enumerate(AXIS_NAMES):
            cells.append(_cell(f"{key}.rms.{axis}", run["rms"][a]))
        for a, axis in enumerate(AXIS_NAMES):
            cells.append(_cell(f"{key}.predicted_rms.{axis}", float(np.sqrt(run["predicted_variance"][a]))))
        for a, axis in enumerate(AXIS_NAMES):
            ratio = run["achieved_over_predicted"][a]
            spread = _total_stderr(run, a) / run["predicted_variance"][a]
            cells.append(_cell(f"{key}.achieved_over_predicted.{axis}", ratio, f"{ratio:.3f} &plusmn; {spread:.2f}"))
        for a, axis in enumerate(AXIS_NAMES):
            if run["achieved_over_replayed"] is None:
                cells.append("<td>&mdash;</td>")
                continue
            ratio = run["achieved_over_replayed"][a]
            cells.append(_cell(f"{key}.achieved_over_replayed.{axis}", ratio, f"{ratio:.3f}"))
        cells.append(_dropped_cell(key, run))
        latency = run["exposure_to_command_frames"]
        for name, value in zip(("p50", "p99", "max"), latency, strict=True):
            cells.append(_cell(f"{key}.latency.{name}", value, f"{value:.2f}"))
        rows.append("<tr>" + "".join(cells) + "</tr>")
    improvement = summary["improvement"]["over_lqg"]
    gain_rows = "".join(
        f"<tr><td class='name'>{html.escape(summary['controllers'][key]['name'])} / LQG</td>"
        + "".join(
            _cell(f"improvement.{key}.{axis}", improvement[key][a], f"{improvement[key][a]:.2f}")
            for a, axis in enumerate(AXIS_NAMES)
        )
        + "</tr>"
        for key in ("openloop", "integrator")
    )
    return (
        "<h2 id='summary'>Summary</h2>"
        "<table id='summary-table'><thead><tr><th class='name' rowspan='2'>controller</th>"
        "<th colspan='2'>residual RMS (rad)</th><th colspan='2'>predicted RMS (rad)</th>"
        "<th colspan='2'>achieved / predicted variance</th><th colspan='2'>achieved / replayed variance</th>"
        "<th rowspan='2'>dropped frames</th>"
        "<th colspan='3'>exposure to command (frames)</th></tr>"
        "<tr>"
        + "<th>tip</th><th>tilt</th>" * 4
        + "<th>p50</th><th>p99</th><th>max</th></tr></thead><tbody>"
        + "".join(rows)
        + "</tbody></table>"
        "<p class='small'>&plusmn;: the prediction's standard error, relative: one run's sampling error, from "
        "the predicted closed-loop PSD (lightly damped vibrations hold few independent samples, so a "
        "controller that lets them through varies from run to run far more than one that removes them), "
        "combined with the model's own, which was identified from one open-loop realisation and is taken as "
        "that realisation's sampling error for the same controller (a lower bound: no fit is more precise "
        "than the data it is fitted to). "
        "RMS over the frames not dropped, after the first "
        f"{summary['settle_frames']} frames of each run (the loop settling), of the measured residual "
        "(measurement noise included, as the prediction). Predicted: Lyapunov solution of the closed loop on the "
        "identified "
        f"model with the measured delay ({summary['delay_used_frames']:g} frames). Integrator gains "
        f"{', '.join(f'{g:.2f}' for g in summary['integrator_gain'])} (tip, tilt), chosen per axis by "
        "predicted variance with a 6 dB gain margin. Replayed: the same controller closed in simulation "
        "on the paired open-loop run's measurements (same disturbance realisation, measured delay), which "
        "removes the realisation's own fluctuation from the comparison; what remains is the bench's "
        "real-time behaviour (dropped frames, timing) and the model's errors.</p>"
        "<table id='improvement-table'><thead><tr><th class='name'>RMS ratio</th><th>tip</th><th>tilt</th></tr>"
        "</thead><tbody>" + gain_rows + "</tbody></table>"
    )


def _total_stderr(run: dict[str, Any], axis: int) -> float:
    """The prediction's standard error on ``axis``: the run's and the model's combined (either may be missing)."""
    parts = [run.get(name) for name in ("predicted_variance_stderr", "model_variance_stderr")]
    return float(np.hypot(*(0.0 if part is None else part[axis] for part in parts)))


def _integrator_scatter(summary: dict[str, Any]) -> str:
    """The integrator's relative standard error of the predicted variance, in words, for this run's length."""
    run = summary["controllers"]["integrator"]
    seconds = summary["settings"]["closed_loop_seconds"]
    if run["predicted_variance_stderr"] is None:
        return f"for the integrator in {seconds:g} s"
    share = max(_total_stderr(run, a) / v for a, v in enumerate(run["predicted_variance"]))
    return f"up to {100 * share:.0f}% for the integrator in these {seconds:g} s runs"


def _checks_section(summary: dict[str, Any]) -> str:
    labels = {
        "lqg_below_integrator": "LQG residual RMS below the integrator's on both axes",
        "achieved_consistent_with_predicted": "achieved variance consistent with predicted (two-sided probability "
        f"at least {CHECK_ALPHA:g}, the run's sampling and the model's), integrator and LQG, both axes",
        "achieved_consistent_with_replay": f"achieved variance within {CHECK_SIGMAS:g} of the run's standard errors "
        "of the paired replay, integrator and LQG, both axes",
        "vibrations_notched_by_lqg": "every injected vibration rejected by at least 10 dB by the LQG",
    }
    rows = "".join(
        f"<tr><td class='name'>{html.escape(labels[key])}</td>"
        f"<td class='{'pass' if ok else 'fail'}' data-key='check.{key}'>{'yes' if ok else 'no'}</td></tr>"
        for key, ok in summary["checks"].items()
    )
    notches = "".join(
        f"<tr><td class='name'>{row['axis']}</td><td>{row['frequency']:g}</td>"
        + _cell(f"notch.{row['axis']}.{row['frequency']:g}.integrator", row["integrator"], f"{row['integrator']:.1f}")
        + _cell(f"notch.{row['axis']}.{row['frequency']:g}.lqg", row["lqg"], f"{row['lqg']:.1f}")
        + "</tr>"
        for row in summary["notch_depth_db"]
    )
    return (
        "<h2 id='checks'>Checks</h2><table><tbody>" + rows + "</tbody></table>"
        "<table id='notch-table'><thead><tr><th class='name'>axis</th><th>injected vibration (Hz)</th>"
        "<th>integrator rejection (dB)</th><th>LQG rejection (dB)</th></tr></thead><tbody>"
        + notches
        + "</tbody></table><p class='small'>Rejection: the lowest measured closed-loop over open-loop PSD "
        "within two bins of the vibration's frequency. The analytic prediction is an average over "
        "realisations of the disturbance: an integrator lets the lightly damped vibrations through, and "
        "their slowly wandering amplitudes make one run's variance scatter by the standard error shown "
        f"beside each ratio in the summary ({_integrator_scatter(summary)}), and the model identified "
        "from one realisation of them carries the same kind of error. The rule: achieved and predicted "
        "are two independent mean squares of one process, each close to a chi-square with "
        "2 (variance / standard error)<sup>2</sup> degrees of freedom, so their ratio follows Fisher's F; "
        f"the check passes when every ratio's two-sided probability is at least {CHECK_ALPHA:g} (3 sigma's: "
        "a correct system fails one of the four comparisons by chance about once in 90 demos); "
        "the paired replay, on this run's own open-loop measurements, shares the run's realisation, "
        "isolates the real-time loop, and is held to the same number of the run's own standard errors, "
        "an upper bound on its scatter.</p>"
    )


def _self_tuning_section(summary: dict[str, Any]) -> str:
    tuning = summary.get("self_tuning")
    if tuning is None:
        return ""
    settings = summary["settings"]
    rows = "".join(
        f"<tr><td>{e['frame'] / summary['fs']:.2f}</td><td>{'switched' if e['accepted'] else 'kept'}</td>"
        f"<td>{html.escape(e['controller'])}</td><td>{e['frames_used']}</td>"
        f"<td>{_adequacy_cell(e['adequacy'])}</td>"
        f"<td>{html.escape(e['reason'])}</td></tr>"
        for e in tuning["events"]
    )
    if "after_over_lqg" in tuning:
        ratio = tuning["after_over_lqg"]
        outcome = (
            f"After its first switch the residual RMS went from {tuning['rms_before'][0]:.4f} / "
            f"{tuning['rms_before'][1]:.4f} to <b data-key='self_tuning.rms_after'>{tuning['rms_after'][0]:.4f} / "
            f"{tuning['rms_after'][1]:.4f} rad</b> (tip / tilt); over the same frames the LQG designed from the "
            f"open-loop acquisition had {tuning['lqg_rms_same_frames'][0]:.4f} / "
            f"{tuning['lqg_rms_same_frames'][1]:.4f} rad, a variance ratio of {ratio[0]:.3f} / {ratio[1]:.3f}."
        )
    else:
        outcome = "No re-tune was switched in: the integrator ran the whole run (the reasons are in the table)."
    return (
        "<h2 id='self-tuning'>Self-tuning from closed loop</h2>"
        f"<p>The closed-loop run again, on the same disturbance, starting from the integrator: every "
        f"{settings['tune_interval_seconds']:g} s the loop rebuilt the pseudo-open loop from its own measurements and "
        "commands, identified a model from its first 80% and designed an LQG, trained the long predictive controller "
        "on the same frames, and switched to the better of the two only when, replayed beside the running controller, "
        "it left less residual on the held-back last 20% by the margin (the adequacy verdict reported, not a veto), "
        "bumplessly (the new controller's state rebuilt from the recent frames). "
        f"{outcome} Dropped frames: {tuning['dropped']}.</p>"
        "<table><thead><tr><th>time (s)</th><th>decision</th><th>running after</th><th>frames identified</th>"
        "<th>adequacy per axis*</th><th>reason</th></tr></thead><tbody>" + rows + "</tbody></table>"
        "<p class='note'>* The model's prediction error over a data-driven AR predictor's on held-back frames of "
        "the window, at the loop's delay (1: as good as any linear predictor). n/a: the window was too short to "
        "hold frames back for that axis; no model: the window gave none.</p>"
    )


def _adequacy_cell(adequacy: list[float | None] | None) -> str:
    """A re-tune's adequacy per axis, with what a missing one means (the column's note)."""
    if not adequacy:
        return "no model"
    return ", ".join("n/a" if a is None else f"{a:.3f}" for a in adequacy)


def _figures_section(figures: dict[str, Path]) -> str:
    blocks = ["<h2 id='figures'>Figures</h2>"]
    for number, (key, (_, title, caption)) in enumerate(FIGURES.items(), start=1):
        figure_path = figures.get(key)
        if figure_path is None:
            continue
        encoded = base64.b64encode(Path(figure_path).read_bytes()).decode("ascii")
        blocks.append(
            f"<figure id='figure-{key}'><img alt='{html.escape(title)}' src='data:image/png;base64,{encoded}'>"
            f"<figcaption><b>Figure {number}. {html.escape(title)}.</b> {html.escape(caption)}</figcaption></figure>"
        )
    return "\n".join(blocks)


def _model_section(demo: DemoResult) -> str:
    blocks = ["<h2 id='model'>Identified disturbance model</h2>"]
    cfg = demo.model.config
    blocks.append(
        f"<p class='small'>From {cfg.get('n_samples', '?')} open-loop frames, n_vibrations="
        f"{html.escape(str(demo.settings.identify.n_vibrations))}, AR order {demo.settings.identify.ar_order}; "
        "uncertainties are "
        "one standard error. The injected values are shown beside (the bench's own measurement noise is not "
        "injected: it is the noise the identification finds).</p>"
    )
    for axis, truth in zip(demo.model.axes, demo.injected.axes, strict=True):
        rows = []
        for v in axis.vibrations:
            nearest = min(truth.vibrations, key=lambda t: abs(t.frequency - v.frequency), default=None)
            injected = (
                f"{nearest.frequency:g} Hz, {nearest.damping:g}, {nearest.sigma:.4g}"
                if nearest is not None and abs(nearest.frequency - v.frequency) < 1.0
                else "&mdash;"
            )
            note = "" if v.damping_determined else " (narrower than the PSD resolution)"
            rows.append(
                f"<tr><td>{plus_minus(v.frequency, v.frequency_stderr, 5)}</td>"
                f"<td>{plus_minus(v.damping, v.damping_stderr)}{note}</td>"
                f"<td>{plus_minus(v.sigma, v.sigma_stderr)}</td><td>{v.variance(demo.fs) ** 0.5:.4g}</td>"
                f"<td class='name'>{injected}</td></tr>"
            )
        atmosphere = axis.atmosphere
        atm_text = "none"
        if atmosphere is not None:
            errors = atmosphere.coefficients_stderr or (None,) * len(atmosphere.coefficients)
            coefficients = ", ".join(plus_minus(c, e) for c, e in zip(atmosphere.coefficients, errors, strict=True))
            atm_text = f"a = ({coefficients}), sigma = {plus_minus(atmosphere.sigma, atmosphere.sigma_stderr)}"
        true_atm = truth.atmosphere
        true_text = "none" if true_atm is None else f"a = {true_atm.coefficients}, sigma = {true_atm.sigma:g}"
        fit = "" if axis.fit is None else f" Fit: log-PSD RMS {axis.fit.log_psd_rms:.3f} over {axis.fit.n_bins} bins."
        blocks.append(
            f"<h3>{html.escape(axis.name)}</h3><table><thead><tr><th>frequency (Hz)</th><th>damping</th>"
            "<th>sigma (rad)</th><th>vibration RMS (rad)</th><th class='name'>injected (Hz, damping, sigma)</th>"
            "</tr></thead><tbody>"
            + ("".join(rows) or "<tr><td colspan='5'>no vibration found</td></tr>")
            + "</tbody></table>"
            f"<p class='small'>Atmosphere AR: {atm_text} (injected {html.escape(true_text)}). Measurement noise "
            f"sigma {plus_minus(axis.noise_sigma, axis.noise_sigma_stderr)} rad.{fit}</p>"
        )
    return "\n".join(blocks)


def _continuous_section(summary: dict[str, Any]) -> str:
    form = summary.get("continuous_form")
    head = "<h2 id='continuous'>The model in continuous time</h2>"
    if not form:
        return ""
    if not form["available"]:
        return head + f"<p class='small'>No continuous-time form: {html.escape(form['reason'])}.</p>"
    rows = []
    for axis in form["axes"]:
        parts = ", ".join(
            f"{c['kind']} " + ("exact" if c["exact"] else f"closest valid ({100 * c['mismatch']:.2g}% off)")
            for c in axis["components"]
        )
        rows.append(
            f"<tr><td class='name'>{html.escape(axis['name'])}</td><td>{axis['autocovariance_error']:.2e}</td>"
            f"<td class='name'>{html.escape(parts) or 'noise only'}</td></tr>"
        )
    return head + (
        "<p class='small'>Each component of the identified model read as the sampling of a continuous-time process "
        f"({form['sampling']} sampling; <code>ttlqg.continuous</code>), then discretised again at the demo's rate "
        "by the matrix exponential and Van Loan's method: the largest difference of the two forms' "
        "autocovariances over 200 lags, relative to the variance, and how each component embedded. The LQG "
        "designed on the continuous form's discretisation has "
        f"{form['lqg_variance_ratio']:.6f} times the variance of the one designed on the model (both on the "
        "model). This form is what takes the model to another frame rate (<code>ttlqg resample</code>) and what "
        "the timing-aware LQG steps by (<code>ttlqg run --frame-times measured</code>).</p>"
        "<table><thead><tr><th class='name'>axis</th><th>autocovariance difference</th>"
        "<th class='name'>components</th></tr></thead><tbody>" + "".join(rows) + "</tbody></table>"
    )


def _delay_section(summary: dict[str, Any]) -> str:
    delay = summary["delay"]
    response = np.array(delay["response"])
    rows = "".join(
        f"<tr><td>{j}</td><td>{response[j, 0]:.4f}</td><td>{response[j, 1]:.4f}</td></tr>"
        for j in range(response.shape[0])
    )
    return (
        "<h2 id='delay'>Loop delay</h2>"
        f"<p>Measured in real time from a random step sequence: <b data-key='delay.frames' "
        f"data-value='{delay['frames']!r}'>{delay['frames']:.3f} &plusmn; {delay['stderr']:.3f} frames</b> "
        f"(tip {delay['per_axis'][0]:.3f}, tilt {delay['per_axis'][1]:.3f}; static gain "
        f"{delay['gain'][0]:.3f}, {delay['gain'][1]:.3f}). The LQG and the predictions use "
        f"{summary['delay_used_frames']:g} frames: one whole frame (the command lands before the next "
        "exposure) plus the share of the response one frame later (the mirror still settling).</p>"
        "<table><thead><tr><th>lag (frames)</th><th>tip h</th><th>tilt h</th></tr></thead><tbody>"
        + rows
        + "</tbody></table>"
        + _delay_modes_paragraph(summary.get("delay_modes"))
    )


def _delay_modes_paragraph(modes: dict[str, Any] | None) -> str:
    """The delay modes of the step run's timestamps; with several, what each LQG would do on them."""
    if modes is None:
        return ""
    cells = "".join(
        f"<tr><td>{d:g}</td><td data-key='delay_modes.shares.{i}' data-value='{p!r}'>{100 * p:.2f}%</td></tr>"
        for i, (d, p) in enumerate(zip(modes["delays"], modes["shares"], strict=True))
    )
    counted = modes["config"]
    text = (
        "<p>The same run's timestamps (which command each exposure saw: the newest written before it began) "
        f"give the delay modes below ({counted['frames_with_mode']} frames with a delay, "
        f"{counted['frames_without_mode']} without).</p>"
        "<table><thead><tr><th>delay (frames)</th><th>share of frames</th></tr></thead><tbody>" + cells
        + "</tbody></table>"
    )
    comparison = modes.get("comparison")
    if comparison is None:
        return text + "<p>One mode: the delay does not jump, and the fixed-delay LQG is the one to run.</p>"
    rows = "".join(
        f"<tr><td class='name'>{html.escape(row['name'])}</td>"
        + (
            "<td>not mean-square stable</td><td></td></tr>"
            if row["variance"] is None
            else f"<td>{row['variance']:.4g}</td><td>{row['ratio_to_bound']:.3f}</td></tr>"
        )
        for row in comparison["rows"]
    )
    return (
        text
        + "<p>The delay jumps between modes. Residual variance on these modes (true residual, both axes, exact: "
        "the coupled Lyapunov equations), against a bound no causal controller beats even if told every future "
        f"mode ({comparison['bound']:.4g}): the mode-dependent LQG (ttlqg run --controller markov-lqg "
        f"--delay-model) is <b data-key='delay_modes.mode_dependent_gain' "
        f"data-value='{comparison['mode_dependent_gain']!r}'>{100 * comparison['mode_dependent_gain']:.1f}%</b> "
        f"below the best fixed-delay design ({html.escape(comparison['best_fixed'])}).</p>"
        "<table><thead><tr><th class='name'>controller</th><th>variance</th><th>/ bound</th></tr></thead><tbody>"
        + rows
        + "</tbody></table>"
    )


def _configuration_section(demo: DemoResult, summary: dict[str, Any]) -> str:
    timings = "".join(
        f"<tr><td class='name'>{html.escape(stage)}</td><td>{seconds:.1f}</td></tr>"
        for stage, seconds in summary["timings_s"].items()
    )
    return (
        "<h2 id='configuration'>Configuration</h2>"
        f"<p>ttlqg {html.escape(__version__)}, Python {platform.python_version()}, numpy {np.__version__}, "
        f"run started {html.escape(demo.started_utc)} (UTC) on {html.escape(platform.node())}.</p>"
        "<table><thead><tr><th class='name'>stage</th><th>seconds</th></tr></thead><tbody>"
        + timings
        + "</tbody></table><details><summary>demo settings and bench configuration</summary><pre>"
        + html.escape(json.dumps(summary["settings"], indent=1))
        + "</pre></details>"
    )


def _files_section(folder: Path) -> str:
    names = sorted(p.name for p in folder.iterdir() if p.is_file() and p.suffix in (".h5", ".json", ".png"))
    items = "".join(f"<li><a href='{html.escape(n)}'>{html.escape(n)}</a></li>" for n in names)
    return (
        "<h2 id='files'>Files</h2><p class='small'>Beside this report: telemetry (HDF5, "
        "<code>ttlqg.realtime.ExperimentResult.load</code>), the identified model (JSON, "
        "<code>DisturbanceModel.load</code>) and its identification (<code>IdentificationResult.load</code>: "
        "the spectrum and the fits), the calibration, <code>summary.json</code> with every "
        "number above, and PNG copies of the figures.</p><ul>" + items + "</ul>"
    )


def write_incomplete_report(progress: DemoProgress, path: str | Path) -> Path:
    """Write the report of a demo that stopped part-way: what completed, what did not, and why.

    The title and the first paragraph say that the demo is incomplete; ``<body>`` carries
    ``data-complete="false"`` and the failed stage (``data-failed-stage``). Each completed
    run's numbers are ``<td>`` cells with ``data-key`` (``runs.lqg.rms.tip``, for example),
    as in the full report.

    Parameters
    ----------
    progress : DemoProgress
        What the demo had done (:attr:`ttlqg.demo.DemoError.progress`).
    path : str or Path
        The HTML file.

    Returns
    -------
    Path
    """
    path = Path(path)
    classes = {"completed": "pass", "failed": "fail"}
    stage_rows = "".join(
        f"<tr data-stage='{html.escape(name)}' data-status='{html.escape(stage['status'])}'>"
        f"<td class='name'>{html.escape(name)}</td>"
        f"<td class='{classes.get(stage['status'], '')}'>{html.escape(stage['status'])}</td>"
        f"<td>{'' if stage['seconds'] is None else format(stage['seconds'], '.1f')}</td></tr>"
        for name, stage in progress.stages.items()
    )
    said = "\n".join(f"[{name}] {line}" for name, stage in progress.stages.items() for line in stage["lines"])
    run_rows = []
    for key, run in progress.runs.items():
        rms = [
            _cell(f"runs.{key}.rms.{axis}", value, "n/a" if value is None else None)
            for axis, value in zip(AXIS_NAMES, run["rms"], strict=True)
        ]
        warning = run.get("budget_warning")
        run_rows.append(
            f"<tr><td class='name'>{html.escape(run['name'])}</td>{''.join(rms)}{_dropped_cell(f'runs.{key}', run)}"
            f"<td class='name small'>{html.escape(warning) if warning else ''}</td></tr>"
        )
    runs_table = (
        "<table><thead><tr><th class='name'>run</th><th>rms tip</th><th>rms tilt</th><th>dropped (by cause)</th>"
        "<th class='name'>bench budget</th></tr></thead><tbody>" + "".join(run_rows) + "</tbody></table>"
        if run_rows
        else "<p>No run completed.</p>"
    )
    choice = progress.bench_choice
    bench = progress.bench
    described = choice["description"] if choice else (
        f"the requested {bench['detector_pixels']} x {bench['detector_pixels']} {bench['fidelity']} bench"
    )
    files = sorted({run["file"] for run in progress.runs.values() if run.get("file")} | {"summary.json"})
    items = "".join(f"<li><a href='{html.escape(n)}'>{html.escape(n)}</a></li>" for n in files)
    failed = progress.failed_stage or ""
    parts = [
        "<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'>"
        "<title>ttlqg demo: INCOMPLETE, stopped part-way</title>"
        f"<style>{_STYLE} .banner {{ background: #fde8e8; border: 1px solid #a31515; padding: 0.8em; }}</style>"
        f"</head>\n<body data-complete='false' data-failed-stage='{html.escape(failed)}'><main>",
        "<h1>ttlqg demo: incomplete</h1>",
        f"<p class='banner' id='incomplete'><b>This demo did not finish.</b> It stopped in its "
        f"<b>{html.escape(failed)}</b> stage: <span id='error'>{html.escape(progress.error or '')}</span>. "
        "Only what is listed as completed below ran to its end; nothing here is a result of the full "
        "experiment, and no comparison of the controllers is drawn from it.</p>",
        f"<p class='lead'>ttlqg {html.escape(__version__)}, started {html.escape(progress.started_utc)} on "
        f"{html.escape(platform.node())}. Bench: {html.escape(described)}.</p>",
        "<h2 id='stages'>Stages</h2><table><thead><tr><th class='name'>stage</th><th>status</th><th>seconds</th>"
        "</tr></thead><tbody>" + stage_rows + "</tbody></table>",
        "<h2 id='runs'>Completed runs</h2>" + runs_table,
        "<details><summary>what the demo said, by stage</summary><pre>"
        + html.escape(said)
        + "</pre></details>",
        "<h2 id='files'>Files</h2><p class='small'>Written by this demo before it stopped (telemetry: "
        "<code>ttlqg.realtime.ExperimentResult.load</code>).</p><ul>" + items + "</ul>",
        "<details><summary>demo settings</summary><pre>"
        + html.escape(json.dumps(progress.settings.to_dict(), indent=1))
        + "</pre></details></main></body></html>\n",
    ]
    write_text(path, "\n".join(parts))
    return path
