r"""pyRTC's synthetic Shack-Hartmann loop in one process: pyRTC's controllers and ttlqg's on one disturbance.

The system is pyRTC's own (:mod:`pyrtc.hardware.synthetic_systems`): its
:class:`~pyrtc.hardware.synthetic_systems.SyntheticSHWFS` renders a spot grid from the
modal disturbance minus the corrector, pyRTC's :class:`~pyrtc.slopes_process.SlopesProcess`
measures the slopes, pyRTC's :class:`~pyrtc.loop.Loop` closes the loop through its
shared-memory streams and writes the corrector stream the sensor reads. What ttlqg
changes, on its side of pyRTC's API:

* **Frame-locked time.** pyRTC's sensor evaluates its drifting sinusoids at the wall
  clock, so two runs never see the same disturbance. :class:`_FrameLockedSHWFS` evaluates
  them at ``frame / fs`` and adds a seeded tip/tilt series (lines and atmosphere from a
  :class:`~ttlqg.DisturbanceModel`) on the first two modes: every controller meets the
  same disturbance and the same read noise, frame for frame.
* **Stepped, not threaded.** Each frame calls the components in the order their threads
  would run them (expose, slopes, loop), so the loop delay is exact: the sensor sees the
  command computed from the previous frame (``delay = 1``), or one held ``delay - 1`` more
  frames.
* **The interaction matrix** is measured by push-pull on the stepped system, as
  :meth:`pyrtc.loop.Loop.compute_im` would on a threaded one, then inverted by pyRTC's
  :meth:`~pyrtc.loop.Loop.compute_cm`.

:func:`compare_controllers` runs pyRTC's integrator (its best gain on a grid), its
``ar_kalman`` and ``least_squares`` predictors and ttlqg's, each fitted on the same
recorded pseudo-open loop (``train_frames``) and scored on the next ``score_frames``, by
the true tip/tilt residual (the sensor's disturbance minus the corrector, without its
noise). The cost of each loop step is timed too.
"""

from __future__ import annotations

import itertools
import logging
import os
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pyrtc.hardware.synthetic_systems import SyntheticSHWFS, SyntheticWFC
from pyrtc.loop import Loop
from pyrtc.slopes_process import SlopesProcess
from pyrtc.streams import clear_shms

from .. import _validation as check
from ..controllers import OpenLoop
from ..disturbance import DisturbanceModel
from ..errors import ParameterError
from ..simulate import simulate
from . import pyrtc as plugin

__all__ = [
    "SyntheticCase",
    "ControllerScore",
    "CaseComparison",
    "SyntheticLoop",
    "compare_controllers",
    "loop_config",
    "CONTROLLERS",
]

logger = logging.getLogger(__name__)

CONTROLLERS = ("integrator", "ar_kalman", "least_squares", plugin.PREDICTOR_NAME)
"""What :func:`compare_controllers` runs: pyRTC's integrator and predictors, and ttlqg's."""

_SUBAPERTURE_PIXELS = 8
_RUN_IDS = itertools.count()


@dataclass(frozen=True)
class SyntheticCase:
    """One disturbance for the synthetic loop.

    Attributes
    ----------
    name : str
        Label in tables.
    tip_tilt : DisturbanceModel
        Two axes, simulated (seeded) and added to modes 0 and 1, in pyRTC's modal units.
    native_amplitude : float
        pyRTC's own drifting sinusoids (its ``disturbance_amplitude``; 0 for none).
    has_vibration : bool
        Whether the case holds lines (the issue's target differs with and without).
    """

    name: str
    tip_tilt: DisturbanceModel
    native_amplitude: float = 0.0
    has_vibration: bool = True


@dataclass(frozen=True)
class ControllerScore:
    """One controller's run on one case.

    Attributes
    ----------
    controller : str
        One of :data:`CONTROLLERS`.
    rms : tuple of float
        True tip and tilt residual RMS over the scored frames (pyRTC modal units).
    options : dict
        What was run (the integrator's gain, the predictor's options).
    step_us : tuple of float
        The loop step's wall time (``Loop`` method, predictor included): median and 99th
        percentile, microseconds.
    """

    controller: str
    rms: tuple[float, ...]
    options: dict[str, Any] = field(default_factory=dict)
    step_us: tuple[float, float] = (0.0, 0.0)

    @property
    def total(self) -> float:
        """Tip and tilt together: the RMS of the residual's length."""
        return float(np.sqrt(np.sum(np.square(self.rms))))


@dataclass(frozen=True)
class CaseComparison:
    """Every controller on one case."""

    case: str
    has_vibration: bool
    delay: int
    fs: float
    scores: tuple[ControllerScore, ...]

    def score(self, controller: str) -> ControllerScore:
        """The score of ``controller``."""
        for score in self.scores:
            if score.controller == controller:
                return score
        have = [score.controller for score in self.scores]
        raise ParameterError(f"no controller {controller!r} in this comparison; have {have}")

    def best_pyrtc(self) -> ControllerScore:
        """The best of pyRTC's own controllers (by tip and tilt together)."""
        return min((s for s in self.scores if s.controller != plugin.PREDICTOR_NAME), key=lambda s: s.total)

    def ttlqg_ratio(self) -> float:
        """ttlqg's total residual over the best of pyRTC's (< 1: ttlqg better)."""
        return self.score(plugin.PREDICTOR_NAME).total / self.best_pyrtc().total

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready."""
        return {"case": self.case, "has_vibration": self.has_vibration, "delay": self.delay, "fs": self.fs,
                "scores": [{"controller": s.controller, "rms": list(s.rms), "total": s.total, "options": s.options,
                            "step_us": list(s.step_us)} for s in self.scores]}  # fmt: skip


class _FrameLockedSHWFS(SyntheticSHWFS):
    """pyRTC's synthetic SHWFS with time counted in frames and a tip/tilt series added (module docstring)."""

    def configure(self, fs: float, added: NDArray | None, delay: int) -> None:
        self.fs = fs
        self.added = added
        self.commands: deque[NDArray] = deque(maxlen=delay)
        self.calibrating = False

    def _modal_disturbance(self, elapsed_seconds: float) -> NDArray:
        if self.calibrating:
            return np.zeros(self.num_modes, dtype=np.float32)
        disturbance = super()._modal_disturbance(self.frame_counter / self.fs)
        if self.added is not None:
            disturbance[: self.added.shape[1]] += self.added[self.frame_counter % self.added.shape[0]]
        return disturbance

    def _current_correction(self) -> NDArray:
        latest = super()._current_correction().copy()
        if self.calibrating:
            return latest
        self.commands.append(latest)
        return self.commands[0]


class SyntheticLoop:
    """pyRTC's synthetic SHWFS loop, built in this process and stepped frame by frame.

    Parameters
    ----------
    n_modes : int
        Modes of the corrector (and of the sensor's disturbance), >= 2.
    fs : float
        Frame rate in Hz (the disturbance's time base).
    delay : int
        Loop delay in frames, >= 1: a command computed from frame ``k`` first acts on
        frame ``k + delay``.
    added : ndarray, shape (n_frames, 2), optional
        Added to modes 0 and 1 at each frame (repeating past its end).
    native_amplitude : float, optional
        pyRTC's own drifting sinusoids. Default 0.
    loop_conf : mapping, optional
        pyRTC loop config (``gain``, ``predictor``...).
    seed : int, optional
        The sensor's read-noise seed. Default 7.
    read_noise : float, optional
        Read noise per pixel (counts), pyRTC's ``read_noise``. Default 4.
    regions : int, optional
        Sub-apertures across. Default 4.
    """

    def __init__(self, n_modes: int, fs: float, delay: int, *, added: NDArray | None = None,
                 native_amplitude: float = 0.0, loop_conf: Mapping[str, Any] | None = None, seed: int = 7,
                 read_noise: float = 4.0, regions: int = 4) -> None:  # fmt: skip
        check.count(n_modes, "n_modes", minimum=2)
        check.count(delay, "delay", minimum=1)
        self.delay = delay
        tag = f"ttlqg{os.getpid()}x{next(_RUN_IDS)}"
        streams = {name: f"{tag}_{name}" for name in ("wfs", "wfs_raw", "signal", "signal_2d", "wfc", "wfc_2d")}
        self._streams = tuple(streams.values())
        size = regions * _SUBAPERTURE_PIXELS
        self._components: list[Any] = []
        try:
            self.wfc = self._keep(SyntheticWFC({"name": f"{tag}-wfc", "num_actuators": n_modes, "num_modes": n_modes,
                "output_streams": {"wfc": streams["wfc"], "wfc_2d": streams["wfc_2d"]}}))  # fmt: skip
            self.wfs = self._keep(_FrameLockedSHWFS({"name": f"{tag}-wfs", "width": size, "height": size,
                "frame_rate_hz": 0, "sub_ap_spacing": _SUBAPERTURE_PIXELS, "num_modes": n_modes, "seed": seed,
                "read_noise": read_noise, "disturbance_amplitude": native_amplitude,
                "input_streams": {"wfc": streams["wfc"]},
                "output_streams": {"wfs": streams["wfs"], "wfs_raw": streams["wfs_raw"]}}))  # fmt: skip
            self.wfs.configure(fs, added, delay)
            self.wfs.calibrating = True
            self.wfs.expose()  # the sensor's stream must exist before the slopes process opens it
            self.slopes = self._keep(SlopesProcess({"type": "SHWFS", "signal_type": "slopes",
                "sub_ap_spacing": _SUBAPERTURE_PIXELS, "sub_ap_offset_x": 0, "sub_ap_offset_y": 0,
                "image_noise": 0.0, "input_streams": {"wfs": streams["wfs"]},
                "output_streams": {"signal": streams["signal"], "signal_2d": streams["signal_2d"]}}))  # fmt: skip
            conf = {"gain": 0.3, **dict(loop_conf or {})}
            self.loop = self._keep(Loop({**conf, "input_streams": {"signal": streams["signal"]},
                                         "output_streams": {"wfc": streams["wfc"]}}))  # fmt: skip
            self._calibrate()
        except BaseException:
            self.close()
            raise
        self.wfs.calibrating = False
        self.wfs.frame_counter = 0
        self.n_modes = n_modes

    def _keep(self, component: Any) -> Any:
        self._components.append(component)
        return component

    def _measure(self, command: NDArray) -> NDArray:
        self.loop.write_stream("wfc", command.astype(self.loop.wfc_dtype))
        self.wfs.expose()
        self.slopes.compute_signal()
        return np.asarray(self.loop.read_stream("signal", block=False), dtype=float).ravel().copy()

    def _calibrate(self, poke: float = 0.05) -> None:
        """Push-pull interaction matrix on the stepped system, then pyRTC's control matrix."""
        n = self.loop.num_modes
        columns = []
        for mode in range(n):
            command = np.zeros(n)
            command[mode] = poke
            columns.append((self._measure(command) - self._measure(-command)) / (2 * poke))
        self.loop.im = np.array(columns, dtype=self.loop.signal_dtype).T.reshape(self.loop.im.shape)
        self.loop.compute_cm()
        self._measure(np.zeros(n))
        self.loop.flatten()

    def step(self, method: str) -> float:
        """One frame: expose, slopes, the loop's ``method``; returns the loop step's duration in seconds."""
        self.wfs.expose()
        self.slopes.compute_signal()
        start = time.perf_counter()
        getattr(self.loop, method)()
        return time.perf_counter() - start

    def residual(self) -> NDArray:
        """True modal residual of the last exposure (disturbance minus corrector), no noise."""
        disturbance = np.asarray(self.wfs.last_modal_disturbance, dtype=float)
        return disturbance - np.asarray(self.wfs.last_correction, dtype=float)

    def close(self) -> None:
        """Close every component and remove its shared-memory streams (nothing is left in /dev/shm)."""
        for component in reversed(self._components):
            try:
                component.close()
            except Exception:  # a failed close must not hide the error that led here
                logger.warning("closing %s failed", type(component).__name__, exc_info=True)
        self._components.clear()
        clear_shms(self._streams)

    def __enter__(self) -> SyntheticLoop:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def loop_config(controller: str, options: Mapping[str, Any], *, fs: float, delay: int,
                train_frames: int) -> tuple[dict[str, Any], str]:  # fmt: skip
    """pyRTC's loop config for one of :data:`CONTROLLERS`, and the ``Loop`` method that runs it.

    Parameters
    ----------
    controller : str
        One of :data:`CONTROLLERS`.
    options : mapping
        The integrator's ``gain``, or the predictor's own options.
    fs : float
        Frame rate in Hz (ttlqg's predictor needs it).
    delay : int
        Loop delay in frames (pyRTC's ``delay_frames``).
    train_frames : int
        Frames recorded for the fit (pyRTC's ``fit_frames``).

    Returns
    -------
    config : dict
        The ``loop`` section (a predictor blends at gain 0.3 before its fit).
    method : str
        ``"standard_integrator"`` or ``"predictive_integrator"``.
    """
    if controller == "integrator":
        return {"gain": float(options["gain"])}, "standard_integrator"
    predictor = {"type": controller, "delay_frames": delay, "fit_frames": train_frames, **options}
    if controller == plugin.PREDICTOR_NAME:
        predictor.setdefault("fs", fs)
    return {"gain": 0.3, "predictor": predictor}, "predictive_integrator"


def _run(case: SyntheticCase, added: NDArray, controller: str, options: Mapping[str, Any], *, n_modes: int, fs: float,
         delay: int, train_frames: int, score_frames: int, seed: int) -> ControllerScore:  # fmt: skip
    loop_conf, method = loop_config(controller, options, fs=fs, delay=delay, train_frames=train_frames)
    with SyntheticLoop(n_modes, fs, delay, added=added, native_amplitude=case.native_amplitude,
                       loop_conf=loop_conf, seed=seed) as system:  # fmt: skip
        for _ in range(train_frames):
            system.step(method)
        if method == "predictive_integrator":
            system.loop.fit_predictor()
        settle = max(64, 4 * delay)
        times = np.empty(score_frames)
        residual = np.empty((score_frames, 2))
        for _ in range(settle):
            system.step(method)
        for k in range(score_frames):
            times[k] = system.step(method)
            residual[k] = system.residual()[:2]
    rms = tuple(float(v) for v in np.sqrt(np.mean(np.square(residual - residual.mean(axis=0)), axis=0)))
    step = (float(np.median(times) * 1e6), float(np.percentile(times, 99) * 1e6))
    return ControllerScore(controller, rms, dict(options), step)


def compare_controllers(cases: Sequence[SyntheticCase], *, n_modes: int = 6, delay: int = 1,
                        train_frames: int = 4096, score_frames: int = 4096, seed: int = 1,
                        integrator_gains: Sequence[float] = (0.2, 0.35, 0.5, 0.7),
                        predictor_options: Mapping[str, Mapping[str, Any]] | None = None,
                        ) -> list[CaseComparison]:  # fmt: skip
    """Close pyRTC's synthetic loop with each controller on each case (module docstring).

    Parameters
    ----------
    cases : sequence of SyntheticCase
        The disturbances; their ``tip_tilt`` models share one ``fs`` (the loop's rate).
    n_modes : int, optional
        Corrector modes (tip and tilt are 0 and 1; the rest carry pyRTC's own disturbance,
        and ttlqg gives each a one-axis model). Default 6.
    delay : int, optional
        Loop delay in frames (pyRTC's ``delay_frames``). Default 1.
    train_frames, score_frames : int, optional
        Frames recorded for the fit, then scored. Default 4096 each.
    seed : int, optional
        Seeds the tip/tilt series and the read noise; every controller gets the same.
    integrator_gains : sequence of float, optional
        The integrator's gains; its best on the scored frames is kept (the strongest
        integrator, chosen in-sample, so the comparison flatters pyRTC).
    predictor_options : mapping, optional
        Per predictor name, options for its pyRTC config (``least_squares``: ``order``...).

    Returns
    -------
    list of CaseComparison
    """
    check.count(train_frames, "train_frames", minimum=256)
    check.count(score_frames, "score_frames", minimum=64)
    if not cases:
        raise ParameterError("cases must hold at least one SyntheticCase")
    options = {name: dict(value) for name, value in (predictor_options or {}).items()}
    results = []
    for case in cases:
        if case.tip_tilt.n_axes != 2:
            raise ParameterError(f"case {case.name!r}: tip_tilt must have two axes, got {case.tip_tilt.n_axes}")
        fs = case.tip_tilt.fs
        total = train_frames + score_frames + 64 + 4 * delay + 16
        # The model's disturbance without its measurement noise: the sensor adds its own.
        added = simulate(case.tip_tilt.to_statespace(delay=1), {"open": OpenLoop(2)}, total, seed=seed)
        added = added["open"].noiseless_residuals.astype(np.float32)
        run = dict(n_modes=n_modes, fs=fs, delay=delay, train_frames=train_frames, score_frames=score_frames, seed=seed)
        integrators = [_run(case, added, "integrator", {"gain": gain}, **run) for gain in integrator_gains]
        scores = [min(integrators, key=lambda s: s.total)]
        for name in CONTROLLERS[1:]:
            scores.append(_run(case, added, name, options.get(name, {}), **run))
        results.append(CaseComparison(case.name, case.has_vibration, delay, fs, tuple(scores)))
        logger.info("%s: %s", case.name, ", ".join(f"{s.controller} {s.total:.4g}" for s in scores))
    return results

