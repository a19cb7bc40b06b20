"""Writing a demo: every file and the report into one folder."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from ..outputs import output_folder, write_text
from .figures import write_figures
from .report import write_incomplete_report, write_report
from .settings import ACQUISITION_FILE, DELAY_FILE, DEMO_FILE

if TYPE_CHECKING:
    from .progress import DemoProgress
    from .result import DemoResult

__all__ = ["write_demo", "write_incomplete_demo"]


def write_demo(demo: DemoResult, folder: str | Path, *, progress: Callable[[str], None] | None = None) -> Path:
    """Write a demo's files and report into ``folder`` (:mod:`ttlqg.demo`); nothing is recomputed.

    Parameters
    ----------
    demo : DemoResult
        What :func:`ttlqg.demo.run_demo` returned.
    folder : str or Path
        Output folder (created). Telemetry already written there by the runs is kept.
    progress : callable, optional
        Called with a line of text as each stage starts.

    Returns
    -------
    Path
        The report.
    """

    say = progress or (lambda line: None)
    folder = output_folder(folder)
    telemetry = {ACQUISITION_FILE: demo.open_loop, DELAY_FILE: demo.delay_run}
    telemetry |= {run.file: run.result for run in demo.runs.values()}
    if demo.self_tuning is not None:
        telemetry[demo.self_tuning.file] = demo.self_tuning.result
    written = demo.telemetry_folder is not None and Path(demo.telemetry_folder).resolve() == folder.resolve()
    if not written:  # the runs wrote their telemetry here as they ran otherwise
        for name, result in telemetry.items():
            result.save(folder / name)
    demo.calibration.save(folder / "calibration.h5")
    demo.model.save(folder / "model.json")
    demo.identification.save(folder / "identification.h5")
    say("figures and report")
    start = time.perf_counter()
    figures = write_figures(demo, folder)
    demo.timings["figures"] = round(time.perf_counter() - start, 2)
    demo.save(folder / DEMO_FILE)  # everything in one file: DemoResult.load gives it back
    summary = demo.summary()
    write_text(folder / "summary.json", json.dumps(summary, indent=1) + "\n")
    report = write_report(demo, folder / "report.html", summary, figures=figures)
    say(f"report written to {report}")
    return report


def write_incomplete_demo(progress: DemoProgress, folder: str | Path) -> Path:
    """Write ``summary.json`` and ``report.html`` of a demo that stopped part-way (:mod:`ttlqg.demo.progress`).

    Both replace any earlier demo's in ``folder``, so that a complete result from before is
    never read beside this one; the telemetry the completed runs wrote is kept, and an
    earlier demo's ``demo.h5`` (the whole result of a complete run) is removed.

    Parameters
    ----------
    progress : DemoProgress
        :attr:`ttlqg.demo.DemoError.progress`.
    folder : str or Path
        The demo's output folder (created).

    Returns
    -------
    Path
        The report.
    """
    folder = output_folder(folder)
    (folder / DEMO_FILE).unlink(missing_ok=True)
    write_text(folder / "summary.json", json.dumps(progress.to_dict(), indent=1) + "\n")
    return write_incomplete_report(progress, folder / "report.html")
