"""The paper's experiment (section 4) end to end on the simulated FAST bench: ``ttlqg demo``.

1. Bench start-up: alignment by grid search, calibration, linearity check.
2. Open-loop acquisition (offline, the paper's 100 s) with an injected atmosphere plus
   vibrations, and identification of the disturbance model.
3. The loop delay, measured in real time with a random step sequence
   (:mod:`ttlqg.realtime.delay`), used in the LQG design.
4. Closed-loop runs in real time on the same disturbance schedule (a realisation the
   identification never saw): open loop, integrator (per-axis gains chosen by predicted
   variance, with a 6 dB gain margin), LQG.
5. Residual RMS, improvement ratios, predicted vs achieved variance, dropped frames,
   latency.

:func:`run_demo` computes and returns a :class:`DemoResult`, which holds every run and
the numbers the report shows; it writes nothing but, when asked, each run's telemetry
as it runs (so a run that fails leaves it). :func:`write_demo` writes the rest into one
folder: figures, the model and its identification, the calibration, ``summary.json``
and ``report.html``.

A demo that stops part-way raises :class:`DemoError`, whose ``progress``
(:class:`DemoProgress`) says what completed, what did not run and why it stopped;
:func:`write_incomplete_demo` writes its ``summary.json`` (``"complete": false``) and a
``report.html`` that says so in its title.

The modules: :mod:`.settings` (what runs), :mod:`.progress` (what has run so far),
:mod:`.run` (:func:`run_demo`), :mod:`.result` (what it measured, and the report's
numbers), :mod:`ttlqg.demo.figures`, :mod:`.report` (the HTML) and :mod:`.files`
(:func:`write_demo`). Each depends only on those before it.
"""

from __future__ import annotations

from .figures import FIGURES, write_figures
from .files import write_demo, write_incomplete_demo
from .progress import DemoProgress
from .report import write_incomplete_report, write_report
from .result import ControllerRun, DemoResult, SelfTuningRun, measured_mean_square
from .run import run_demo
from .settings import ACQUISITION_FILE, DELAY_FILE, DEMO_FILE, DemoError, DemoSettings, injected_disturbance

__all__ = [
    "DemoSettings",
    "DemoError",
    "DemoResult",
    "ControllerRun",
    "SelfTuningRun",
    "injected_disturbance",
    "measured_mean_square",
    "run_demo",
    "write_demo",
    "write_report",
    "write_incomplete_demo",
    "write_incomplete_report",
    "DemoProgress",
    "write_figures",
    "FIGURES",
    "ACQUISITION_FILE",
    "DELAY_FILE",
    "DEMO_FILE",
]
