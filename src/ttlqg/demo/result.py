"""What the demo measured: each run and the whole :class:`DemoResult`, with the report's numbers."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._version import __version__
from ..analysis import continuous_form_agreement
from ..controllers import Controller, DesignInputs, controller_class
from ..disturbance import AXIS_NAMES, DisturbanceModel
from ..identification import IdentificationResult
from ..markov_delay import MarkovDelay, MarkovDelayComparison
from ..models import StateSpace
from ..optics import BenchConfig, Calibration
from ..optics.align import AlignmentResult
from ..optics.budget import BenchChoice
from ..optics.linearity import LinearityResult
from ..persistence import Document, as_array
from ..realtime.delay import DelayEstimate
from ..realtime.telemetry import ExperimentResult
from ..spectra import empirical_rejection_transfer
from ..tuning.closed_loop_design import TuningEvent
from .settings import DemoSettings

__all__ = [
    "DemoResult",
    "ControllerRun",
    "SelfTuningRun",
    "measured_mean_square",
    "prediction_p_value",
    "CHECK_SIGMAS",
    "CHECK_ALPHA",
]

CHECK_SIGMAS = 3.0
"""How improbable a deviation a check tolerates, in Gaussian standard errors: two-sided
probability :data:`CHECK_ALPHA` for achieved against predicted, and at most this many of the
run's standard errors between achieved and the paired replay."""

CHECK_ALPHA = 0.0027
"""Two-sided probability below which achieved against predicted fails (3 sigma's): four
comparisons (two controllers, two axes), so a correct system fails one by chance about once in
90 demos."""


def prediction_p_value(
    achieved: NDArray, predicted: NDArray, run_stderr: NDArray, model_stderr: NDArray | None
) -> NDArray:
    """Two-sided probability of an achieved/predicted ratio at least this far from 1 on a correct system.

    The achieved variance is the mean square of one run, the predicted one in effect that of
    the open-loop realisation the model was identified from (filtered by the same
    controller): two independent mean squares of one process. Each is close to
    ``variance * chi2(nu) / nu`` with ``nu = 2 (variance / stderr)^2`` effective degrees of
    freedom (Satterthwaite: the mean and the variance matched), so their ratio follows
    Fisher's F(nu_run, nu_model); without a model error, chi2(nu_run) / nu_run. Unlike
    a symmetric allowance it keeps the right skew of a mean square that few independent
    samples make (a controller that lets lightly damped vibrations through).

    Parameters
    ----------
    achieved, predicted : ndarray, shape (n_axes,)
        Mean squares, units squared.
    run_stderr : ndarray, shape (n_axes,)
        The run's sampling standard error (:func:`ttlqg.variance_standard_error`).
    model_stderr : ndarray or None
        The prediction's own sampling error (the acquisition's), or None when unknown.

    Returns
    -------
    ndarray, shape (n_axes,)
    """
    import scipy.stats

    ratio = np.asarray(achieved, dtype=float) / np.asarray(predicted, dtype=float)
    nu_run = 2.0 * (np.asarray(predicted, dtype=float) / np.asarray(run_stderr, dtype=float)) ** 2
    if model_stderr is None:
        below = scipy.stats.chi2.cdf(ratio * nu_run, nu_run)
        above = scipy.stats.chi2.sf(ratio * nu_run, nu_run)
    else:
        nu_model = 2.0 * (np.asarray(predicted, dtype=float) / np.asarray(model_stderr, dtype=float)) ** 2
        below = scipy.stats.f.cdf(ratio, nu_run, nu_model)
        above = scipy.stats.f.sf(ratio, nu_run, nu_model)
    return np.minimum(1.0, 2.0 * np.minimum(below, above))


@dataclass
class ControllerRun:
    """One real-time closed-loop run.

    Attributes
    ----------
    key : str
        ``"openloop"``, ``"integrator"`` or ``"lqg"``.
    controller : Controller
        What ran.
    result : ExperimentResult
        Its telemetry.
    predicted : ndarray, shape (2,)
        Predicted measured-residual variance per axis (identified model, measured delay).
    file : str
        Name of its telemetry file in the demo's folder.
    settle : int
        Leading frames left out of the statistics.
    predicted_stderr : ndarray, shape (2,) or None
        Standard error of the achieved mean square about ``predicted`` for a run of this
        length (:func:`ttlqg.variance_standard_error`): how far one realisation may
        fall from the prediction by chance.
    model_stderr : ndarray, shape (2,) or None
        The prediction's own sampling error: the model was identified from one open-loop
        realisation of the acquisition's length, and estimates this controller's variance
        at best as well as that realisation's own mean square would
        (:func:`ttlqg.variance_standard_error` for the acquisition's frames).
    replayed : ndarray, shape (2,) or None
        The variance the same controller reaches when replayed (:func:`ttlqg.replay`,
        measured delay) on the paired open-loop run's measurements: the prediction
        for this realisation of the disturbance, free of its sampling fluctuation.
    """

    key: str
    controller: Controller
    result: ExperimentResult
    predicted: NDArray
    file: str
    settle: int = 0
    predicted_stderr: NDArray | None = None
    replayed: NDArray | None = None
    model_stderr: NDArray | None = None

    def to_dict(self) -> dict[str, Any]:
        """Every field; the controller as its kind and gains (it is rebuilt on the plant by :meth:`from_dict`)."""
        controller: dict[str, Any] = {"kind": self.key}
        if self.key == "integrator":
            controller |= {"gain": np.asarray(self.controller.gain).tolist(), "leak": float(self.controller.leak)}
        return {"key": self.key, "controller": controller, "result": self.result.to_dict(), "predicted": self.predicted,
                "file": self.file, "settle": self.settle, "predicted_stderr": self.predicted_stderr,
                "replayed": self.replayed, "model_stderr": self.model_stderr}  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict[str, Any], plant: StateSpace) -> ControllerRun:
        """Build from :meth:`to_dict` output; the LQG is designed again on ``plant`` (the same gains)."""
        spec = data["controller"]
        inputs = DesignInputs(plant.n_inputs, plant.delay, plant.fs, plant=plant, gain=spec.get("gain"),
                              leak=spec.get("leak", 1.0))  # fmt: skip
        controller = controller_class(spec["kind"]).design(inputs)

        def optional(name: str) -> NDArray | None:
            return None if data.get(name) is None else as_array(data[name], name)

        return cls(str(data["key"]), controller, ExperimentResult.from_dict(data["result"]),
                   as_array(data["predicted"], "predicted"), str(data["file"]), int(data["settle"]),
                   optional("predicted_stderr"), optional("replayed"), optional("model_stderr"))  # fmt: skip

    @property
    def residuals(self) -> NDArray:
        """Measured tip/tilt after the settling frames, dropped frames interpolated (for spectra)."""
        return self.result.interpolated_residuals()[self.settle :]

    @property
    def achieved(self) -> NDArray:
        """Mean square of the measured residual per axis, frames not dropped, after the settling frames."""
        return measured_mean_square(self.result, self.settle)

    @property
    def rms(self) -> NDArray:
        """Square root of :attr:`achieved`."""
        return np.sqrt(self.achieved)


def measured_mean_square(result: ExperimentResult, settle: int = 0) -> NDArray:
    """Mean square of a run's measured tip/tilt over frames not dropped, from frame ``settle`` on.

    Parameters
    ----------
    result : ExperimentResult
        The run.
    settle : int, optional
        Leading frames left out.

    Returns
    -------
    ndarray, shape (2,)
    """
    kept = result.kept
    kept[:settle] = False
    return np.mean(result.residuals[kept] ** 2, axis=0)


@dataclass
class SelfTuningRun:
    """The self-tuning run: its re-tunes, the controller it ended with, its telemetry and its file.

    Attributes
    ----------
    events : list of TuningEvent
        Every re-tune of the loop (:attr:`ttlqg.SelfTuning.events`).
    running : str
        The name of the controller running at the end.
    result : ExperimentResult
        Its run, on the disturbance of the other closed-loop runs.
    file : str
        Name of its telemetry file in the demo's folder.
    settle : int
        Frames left out after the start and after a switch in its statistics.
    """

    events: list[TuningEvent]
    running: str
    result: ExperimentResult
    file: str
    settle: int = 0

    def to_dict(self) -> dict[str, Any]:
        """Every field (the events as :meth:`TuningEvent.to_dict`)."""
        return {"events": [e.to_dict() for e in self.events], "running": self.running,
                "result": self.result.to_dict(), "file": self.file, "settle": self.settle}  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SelfTuningRun:
        """Build from :meth:`to_dict` output."""
        return cls([TuningEvent.from_dict(e) for e in data["events"]], str(data["running"]),
                   ExperimentResult.from_dict(data["result"]), str(data["file"]), int(data["settle"]))  # fmt: skip

    @property
    def first_switch(self) -> int | None:
        """The frame of the first switch, or None."""
        return next((e.frame for e in self.events if e.accepted), None)

    def summary(self, lqg: ControllerRun) -> dict[str, Any]:
        """Its numbers, JSON-ready: re-tunes, and the residual before and after the first switch.

        ``after_over_lqg`` pairs the frames after the switch with the same frames of the LQG
        run designed from the open-loop acquisition (same disturbance, same schedule).
        """
        residuals = self.result.interpolated_residuals()
        switch = self.first_switch
        out: dict[str, Any] = {
            "events": [e.to_dict() for e in self.events],
            "switches": [e.frame for e in self.events if e.accepted],
            "running": self.running,
            "dropped": self.result.n_dropped,
            "dropped_by_cause": self.result.drops_by_cause(),
            "file": self.file,
        }
        if switch is not None:
            before = np.mean(residuals[self.settle : switch] ** 2, axis=0)
            after = np.mean(residuals[switch + self.settle :] ** 2, axis=0)
            paired = np.mean(lqg.result.interpolated_residuals()[switch + self.settle :] ** 2, axis=0)
            out.update(
                rms_before=np.sqrt(before).tolist(),
                rms_after=np.sqrt(after).tolist(),
                lqg_rms_same_frames=np.sqrt(paired).tolist(),
                after_over_lqg=(after / paired).tolist(),
            )
        return out


@dataclass
class DemoResult(Document):
    """Everything the demo measured (:mod:`ttlqg.demo`); :meth:`summary` is the report's table.

    ``save("demo.h5")`` keeps all of it in one file (every run's telemetry as datasets);
    :meth:`load` gives back a result whose :meth:`summary` is the same, and from which
    the report can be written again (:func:`ttlqg.demo.write_demo`).
    """

    SCHEMA = "ttlqg.demo"
    WHAT = "demo result"

    settings: DemoSettings
    alignment: AlignmentResult
    calibration: Calibration
    linearity: LinearityResult
    injected: DisturbanceModel
    open_loop: ExperimentResult
    identification: IdentificationResult
    delay: DelayEstimate
    delay_run: ExperimentResult
    plant: StateSpace
    runs: dict[str, ControllerRun]
    timings: dict[str, float]
    started_utc: str
    telemetry_folder: Path | None = None
    bench_choice: BenchChoice | None = None
    self_tuning: SelfTuningRun | None = None
    delay_modes: MarkovDelay | None = None
    delay_modes_comparison: MarkovDelayComparison | None = None

    @property
    def model(self) -> DisturbanceModel:
        """The model identified from the open-loop acquisition (``identification.model``)."""
        return self.identification.model

    def to_dict(self) -> dict[str, Any]:
        """Header and every part's own document; the plant as the delay it was designed for."""
        return {
            **self.header(),
            "settings": self.settings.to_dict(),
            "alignment": self.alignment.to_dict(),
            "calibration": self.calibration.to_dict(),
            "linearity": self.linearity.to_dict(),
            "injected": self.injected.to_dict(),
            "open_loop": self.open_loop.to_dict(),
            "identification": self.identification.to_dict(),
            "delay": self.delay.to_dict(),
            "delay_run": self.delay_run.to_dict(),
            "plant_delay": float(self.plant.delay),
            "runs": {key: run.to_dict() for key, run in self.runs.items()},
            "timings": dict(self.timings),
            "started_utc": self.started_utc,
            "telemetry_folder": None if self.telemetry_folder is None else str(self.telemetry_folder),
            "bench_choice": None if self.bench_choice is None else self.bench_choice.to_dict(),
            "self_tuning": None if self.self_tuning is None else self.self_tuning.to_dict(),
            "delay_modes": None if self.delay_modes is None else self.delay_modes.to_dict(),
            "delay_modes_comparison": (
                None if self.delay_modes_comparison is None else self.delay_modes_comparison.to_dict()
            ),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> DemoResult:
        """Build from :meth:`to_dict` output (or a file's); the plant is the identified model at its delay."""
        cls.check(data)
        identification = IdentificationResult.from_dict(data["identification"])
        plant = identification.model.to_statespace(delay=float(data["plant_delay"]))
        choice, tuning, folder = data.get("bench_choice"), data.get("self_tuning"), data.get("telemetry_folder")
        comparison = data.get("delay_modes_comparison")
        return cls(
            DemoSettings.from_dict(data["settings"]),
            AlignmentResult.from_dict(data["alignment"]),
            Calibration.from_dict(data["calibration"]),
            LinearityResult.from_dict(data["linearity"]),
            DisturbanceModel.from_dict(data["injected"]),
            ExperimentResult.from_dict(data["open_loop"]),
            identification,
            DelayEstimate.from_dict(data["delay"]),
            ExperimentResult.from_dict(data["delay_run"]),
            plant,
            {key: ControllerRun.from_dict(run, plant) for key, run in data["runs"].items()},
            {key: float(value) for key, value in data["timings"].items()},
            str(data["started_utc"]),
            None if folder is None else Path(folder),
            None if choice is None else BenchChoice.from_dict(choice),
            None if tuning is None else SelfTuningRun.from_dict(tuning),
            None if data.get("delay_modes") is None else MarkovDelay.from_dict(data["delay_modes"]),
            None if comparison is None else MarkovDelayComparison.from_dict(comparison),
        )

    def _delay_modes_summary(self) -> dict[str, Any] | None:
        """The delay modes the step run's timestamps showed and, where there are several, what each LQG would do."""
        if self.delay_modes is None:
            return None
        chain = self.delay_modes
        summary: dict[str, Any] = {
            "delays": list(chain.delays),
            "shares": chain.stationary.tolist(),
            "transition": chain.transition.tolist(),
            "standard_errors": None if chain.standard_errors is None else chain.standard_errors.tolist(),
            "config": dict(chain.config),
            "comparison": None,
        }
        table = self.delay_modes_comparison
        if table is not None:
            bound = float(table.bound.sum())
            summary["comparison"] = {
                "bound": bound,
                # None: not mean-square stable on these modes (JSON has no infinity).
                "rows": [
                    {"name": name, "variance": _finite(row.sum()), "ratio_to_bound": _finite(row.sum() / bound)}
                    for name, row in zip(table.names, table.analytic, strict=True)
                ],
                "best_fixed": table.names[table.best_fixed],
                "mode_dependent_gain": table.gain("mode-dependent"),
            }
        return summary

    @property
    def bench(self) -> BenchConfig:
        """The bench that ran (the requested one, or the one chosen to fit the machine)."""
        return self.bench_choice.config if self.bench_choice is not None else self.settings.bench

    @property
    def fs(self) -> float:
        """Frame rate in Hz."""
        return float(self.bench.frame_rate)

    def bench_description(self) -> str:
        """Which bench ran and why, in one sentence (the report's lead paragraph)."""
        c = self.bench
        size = f"{c.detector_pixels} x {c.detector_pixels} {c.fidelity} bench"
        if not self.settings.realtime:
            return f"a {size}, every run offline"
        if self.bench_choice is None:
            return f"the requested {size} (not fitted to the machine)"
        return self.bench_choice.describe()

    def notch_depths(self) -> list[dict[str, Any]]:
        """Closed-loop / open-loop PSD (dB) at each injected vibration, per controller."""
        reference = self.runs["openloop"].residuals
        rejection = {
            key: empirical_rejection_transfer(self.runs[key].residuals, reference, self.fs)
            for key in ("integrator", "lqg")
        }
        rows = []
        for axis_index, axis in enumerate(self.injected.axes):
            for vibration in axis.vibrations:
                row: dict[str, Any] = {"axis": axis.name, "frequency": vibration.frequency}
                for key, (freqs, ratio) in rejection.items():
                    near = np.abs(freqs - vibration.frequency) <= max(2 * (freqs[1] - freqs[0]), 0.3)
                    row[key] = float(10 * np.log10(np.min(ratio[near, axis_index])))
                rows.append(row)
        return rows

    def summary(self) -> dict[str, Any]:
        """The numbers of the report, JSON-ready."""
        controllers = {}
        for key, run in self.runs.items():
            latency = run.result.latency_percentiles()
            n = int(run.result.arrays["frame"].size)
            controllers[key] = {
                "name": run.controller.name,
                "rms": run.rms.tolist(),
                "achieved_variance": run.achieved.tolist(),
                "predicted_variance": run.predicted.tolist(),
                "achieved_over_predicted": (run.achieved / run.predicted).tolist(),
                "predicted_variance_stderr": None if run.predicted_stderr is None else run.predicted_stderr.tolist(),
                "model_variance_stderr": None if run.model_stderr is None else run.model_stderr.tolist(),
                "prediction_p_value": None if run.predicted_stderr is None
                else prediction_p_value(run.achieved, run.predicted, run.predicted_stderr, run.model_stderr).tolist(),
                "replayed_variance": None if run.replayed is None else run.replayed.tolist(),
                "achieved_over_replayed": None if run.replayed is None else (run.achieved / run.replayed).tolist(),
                "dropped": run.result.n_dropped,
                "dropped_by_cause": run.result.drops_by_cause(),
                "frames": n,
                "exposure_to_command_frames": latency["exposure_to_command"],
                "exposure_to_measurement_frames": latency["exposure_to_measurement"],
                "file": run.file,
                "reason": run.result.reason,
                # The bench process's own cost over budget before this run (recorded, not refused).
                "budget_warning": run.result.budget_warning,
            }
        rms = {key: np.array(value["rms"]) for key, value in controllers.items()}
        settle = next(iter(self.runs.values())).settle
        lqg_ratio = {key: (rms[key] / rms["lqg"]).tolist() for key in ("openloop", "integrator")}
        closed = [self.runs[key] for key in ("integrator", "lqg")]

        def every(condition: Callable[[ControllerRun], NDArray]) -> bool:
            """The condition holds on both axes of the integrator and of the LQG run."""
            return bool(all(np.all(condition(run)) for run in closed))

        checks = {
            "lqg_below_integrator": bool(np.all(rms["lqg"] < rms["integrator"])),
            # The rules (the report says them): achieved/predicted no less probable than
            # CHECK_ALPHA as the ratio of two independent mean squares (prediction_p_value);
            # the paired replay, which shares the run's disturbance realisation, within
            # CHECK_SIGMAS of the run's own standard errors (an upper bound on its scatter).
            "achieved_consistent_with_predicted": every(
                lambda run: prediction_p_value(run.achieved, run.predicted, run.predicted_stderr, run.model_stderr)
                >= CHECK_ALPHA
            ),
            "achieved_consistent_with_replay": every(
                lambda run: np.abs(run.achieved - run.replayed) <= CHECK_SIGMAS * run.predicted_stderr
            ),
        }
        notches = self.notch_depths()
        checks["vibrations_notched_by_lqg"] = bool(all(row["lqg"] <= -10.0 for row in notches))
        return {
            "complete": True,  # a demo that stopped part-way writes DemoProgress.to_dict(): False
            "software_version": __version__,
            "started_utc": self.started_utc,
            "fs": self.fs,
            "units": "rad rms (mirror command units); variances in rad^2",
            "axis_names": list(AXIS_NAMES),
            "controllers": controllers,
            "improvement": {"over_lqg": lqg_ratio},
            "integrator_gain": np.asarray(self.runs["integrator"].controller.gain).tolist(),
            "delay": self.delay.to_dict(),
            "delay_used_frames": float(self.plant.delay),
            "delay_modes": self._delay_modes_summary(),
            "settle_frames": settle,
            "checks": checks,
            "notch_depth_db": notches,
            "linear_range": self.linearity.linear_range().tolist(),
            "best_flat": self.calibration.best_flat.tolist(),
            "timings_s": self.timings,
            "settings": self.settings.to_dict(),
            "bench": self.bench.to_dict(),
            "bench_description": self.bench_description(),
            "bench_choice": None if self.bench_choice is None else self.bench_choice.to_dict(),
            "self_tuning": None if self.self_tuning is None else self.self_tuning.summary(self.runs["lqg"]),
            "continuous_form": continuous_form_agreement(self.model),
        }


def _finite(value: float) -> float | None:
    """``value`` as a float, or None where it is not finite (a file's JSON has no infinity)."""
    value = float(value)
    return value if np.isfinite(value) else None
