"""What a demo has done so far: each stage's state, the runs it completed, and why it stopped.

:func:`ttlqg.demo.run_demo` keeps a :class:`DemoProgress` as it goes. When a stage fails,
the :class:`~ttlqg.demo.DemoError` it raises carries the progress, and
:func:`ttlqg.demo.write_incomplete_demo` writes ``summary.json`` and ``report.html`` from
it: what completed (with each run's numbers and dropped frames by cause), what did not
run, and the stage that failed with its reason. Such a summary says ``"complete": false``
at its top and its report says so in its title, so a partial result is never read as a
complete one.
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from .._version import __version__

if TYPE_CHECKING:
    from ..realtime.telemetry import ExperimentResult
    from .settings import DemoSettings

__all__ = ["DemoProgress", "STAGES", "COMPLETED", "FAILED", "NOT_RUN", "RUNNING"]

STAGES = (
    "bench start-up",
    "acquisition and identification",
    "delay measurement",
    "closed-loop runs",
    "self-tuning run",
)
"""The demo's stages in the order they run (the last only with ``self_tune``)."""
COMPLETED, FAILED, NOT_RUN, RUNNING = "completed", "failed", "not run", "running"
"""A stage's states."""


@dataclass
class DemoProgress:
    """The state of a demo as it runs (module docstring).

    Attributes
    ----------
    settings : DemoSettings
        What the demo runs.
    started_utc : str
        When it started (ISO 8601, UTC).
    stages : dict of str to dict
        Per stage of :data:`STAGES` that the settings run: ``status`` (one of
        :data:`COMPLETED`, :data:`RUNNING`, :data:`FAILED`, :data:`NOT_RUN`), ``seconds``
        (once it ended) and ``lines`` (what the demo said during it).
    runs : dict of str to dict
        Every real-time or offline run that completed: its controller, file, RMS per
        axis, frames, dropped frames by cause and any budget warning.
    bench : dict
        The bench the runs used (:meth:`BenchConfig.to_dict`), and ``bench_choice`` how it
        was chosen (:meth:`BenchChoice.to_dict`) where it was fitted to the machine.
    failed_stage, error : str or None
        The stage that failed and why (None while nothing failed).
    """

    settings: DemoSettings
    started_utc: str = field(
        default_factory=lambda: datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    )
    stages: dict[str, dict[str, Any]] = field(default_factory=dict)
    runs: dict[str, dict[str, Any]] = field(default_factory=dict)
    bench: dict[str, Any] = field(default_factory=dict)
    bench_choice: dict[str, Any] | None = None
    failed_stage: str | None = None
    error: str | None = None

    def __post_init__(self) -> None:
        names = STAGES if self.settings.self_tune else STAGES[:-1]
        for name in names:
            self.stages.setdefault(name, {"status": NOT_RUN, "seconds": None, "lines": []})
        self.bench = self.bench or self.settings.bench.to_dict()

    @property
    def current(self) -> str | None:
        """The stage running now, if any."""
        return next((name for name, stage in self.stages.items() if stage["status"] == RUNNING), None)

    @property
    def complete(self) -> bool:
        """True when every stage completed."""
        return all(stage["status"] == COMPLETED for stage in self.stages.values())

    def begin(self, stage: str) -> None:
        """``stage`` starts."""
        if stage not in self.stages:
            raise KeyError(f"unknown demo stage {stage!r}; the stages are {list(self.stages)}")
        self.stages[stage]["status"] = RUNNING

    def note(self, line: str) -> None:
        """A line the demo said, kept with the stage running."""
        current = self.current
        if current is not None:
            self.stages[current]["lines"].append(line)

    def complete_stage(self, stage: str, seconds: float) -> None:
        """``stage`` ended well after ``seconds``."""
        self.stages[stage].update(status=COMPLETED, seconds=round(float(seconds), 2))

    def timings(self) -> dict[str, float]:
        """Seconds each completed stage took, in stage order (:attr:`ttlqg.demo.DemoResult.timings`)."""
        return {name: stage["seconds"] for name, stage in self.stages.items() if stage["status"] == COMPLETED}

    def record_run(self, key: str, name: str, result: ExperimentResult, file: str | None) -> None:
        """A run that completed: its numbers, kept whatever happens after."""
        rms = result.rms.tolist() if result.kept.any() else [None, None]  # JSON has no NaN
        self.runs[key] = {
            "name": name,
            "file": file,
            "offline": bool(result.metadata.get("offline", True)),
            "rms": rms,
            "frames": int(result.arrays["frame"].size),
            "dropped": int(result.n_dropped),
            "dropped_by_cause": result.drops_by_cause(),
            "budget_warning": result.budget_warning,
            "reason": result.reason,
        }

    def fail(self, error: BaseException) -> str:
        """The running stage failed with ``error``: record it and return the one-line reason."""
        stage = self.current or next(iter(self.stages))
        self.stages[stage]["status"] = FAILED
        self.failed_stage = stage
        self.error = " ".join(str(error).split()) or type(error).__name__
        return f"the demo stopped in its {stage} stage: {self.error}"

    def to_dict(self) -> dict[str, Any]:
        """The incomplete demo's ``summary.json``: ``complete`` first, then what ran and why it stopped."""
        return {
            "complete": self.complete,
            "failed_stage": self.failed_stage,
            "error": self.error,
            "software_version": __version__,
            "started_utc": self.started_utc,
            "stages": {name: dict(stage) for name, stage in self.stages.items()},
            "runs": self.runs,
            "settings": self.settings.to_dict(),
            "bench": self.bench,
            "bench_choice": self.bench_choice,
        }
