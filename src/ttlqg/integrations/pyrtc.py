r"""ttlqg as a pyRTC predictor: ``predictor: {type: ttlqg}`` in a pyRTC loop's config.

pyRTC's predictive loop (:meth:`pyrtc.loop.Loop.predictive_integrator`) rebuilds each
controlled mode's pseudo-open loop every frame, ``pol_t = residual_t - applied_t`` (the
applied command is the one sent ``delay_frames`` iterations earlier), asks its predictor
for ``pol`` ``horizon`` frames ahead and commands the opposite. Importing this module
registers :class:`TtlqgPredictor` under the name ``ttlqg``. What it does:

``fit(pol_history)``
    identifies a ttlqg :class:`~ttlqg.DisturbanceModel` of tip and tilt (two modes, by
    default the first two) from the recorded modes with :func:`ttlqg.identify` (PSD fit,
    time-domain refinement and the adequacy verdict against a data-driven predictor), and
    either a one-axis ttlqg model of every other mode (``others: ttlqg``, the default:
    about 0.4 s of fitting a mode on a 2-core machine, and all modes then share one
    filter, cheaper a frame than pyRTC's ``ar_kalman``) or a pyRTC predictor of them
    (``others: ar_kalman``, any registered name, or a mapping with its options: for
    hundreds of modes, where a fit per mode takes minutes). The identification report goes to pyRTC's logger at INFO;
    an inadequate verdict or a fit flag at WARNING.
    Where the tip/tilt model's verdict says it predicts worse on held-back data than a
    data-driven predictor (by more than :data:`ttlqg.ADEQUACY_LIMIT`, at the horizon), it
    *chooses* rather than warns: tip and tilt then run ttlqg's data-driven predictor
    (:func:`ttlqg.fit_ridge_predictor`, the fit behind the prediction floor; ``choose:
    false`` keeps the model), and the log says so.
``update(pol)`` / ``predict()``
    the steady-state Kalman predictor of those models,
    :class:`~ttlqg.integrations.model_predictor.DisturbancePredictor` (or
    :class:`~ttlqg.integrations.model_predictor.WindowPredictor` where the data-driven one
    was chosen): a few products into preallocated buffers a frame (the delegated modes
    cost what their pyRTC predictor costs).

**The delay convention.** pyRTC's ``horizon`` (default ``delay_frames``) is the number
of frames between the measurement a command is computed from and the first measurement
it affects: ttlqg's loop delay ``d`` (:mod:`ttlqg.models`), so ``fit`` designs for
``d = horizon``; the predictor is then exactly :class:`ttlqg.LQG` at that delay, fed the
host's pseudo-open loop (tested against it).

Enabling it (pyRTC 2.1 has no plugin discovery, so the loop's class is named through this
module, which imports it, in every process that builds the loop)::

    loop:
      class_name: ttlqg.integrations.pyrtc.Loop
      functions: [predictive_integrator]
      predictor:
        type: ttlqg
        fs: 1000.0          # the loop's frame rate, Hz (required)
        delay_frames: 2     # pyRTC's; the horizon and ttlqg's delay
        fit_frames: 8192
        others: ttlqg       # or a pyRTC predictor: ar_kalman, {type: least_squares, order: 16}

then ``loop.fit_predictor()`` once the record is full, as for any pyRTC predictor.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pyrtc.logging_utils import get_logger
from pyrtc.loop import Loop
from pyrtc.predictive import ModalPredictor, make_predictor, register_predictor

from ..errors import ParameterError, ShapeError, TtlqgError
from ..identification import ADEQUACY_LIMIT, IdentificationResult, identify
from ..prediction import fit_ridge_predictor
from ..telemetry.checks import MIN_SAMPLES
from .model_predictor import DisturbancePredictor, PredictorBlock, WindowPredictor, _run_of

__all__ = ["TtlqgPredictor", "Loop", "PREDICTOR_NAME", "PYRTC_REPLAY", "WARM_UP"]

PREDICTOR_NAME = "ttlqg"
"""The name pyRTC's config gives as ``predictor.type``."""

PYRTC_REPLAY = 64
"""Frames pyRTC 2.1's ``Loop.fit_predictor`` feeds a freshly fitted predictor (the record's
last 64) before swapping it in: :meth:`TtlqgPredictor.fit` warms up on the frames before them."""

WARM_UP = 2048
"""Frames of the record a fit runs its predictor over before the replay (longer than the
data-driven predictor's longest window, 512 lags, and the Kalman filter's settling)."""

logger = get_logger("pyrtc.predictive.ttlqg")

_OTHERS_TTLQG = "ttlqg"


@register_predictor(PREDICTOR_NAME)
class TtlqgPredictor(ModalPredictor):
    """ttlqg's identification and Kalman predictor behind pyRTC's :class:`~pyrtc.predictive.ModalPredictor`.

    Parameters
    ----------
    num_modes : int
        Modes the loop controls (pyRTC passes it).
    horizon : int, optional
        Frames ahead (pyRTC: default its ``delay_frames``); ttlqg's loop delay. Default 2.
    fs : float
        The loop's frame rate in Hz (required: the model's vibrations are in Hz).
    tip_tilt_modes : sequence of int, optional
        The modes identified jointly as tip and tilt (one or two). Default ``(0, 1)``, or
        ``(0,)`` for a one-mode loop.
    others : str or mapping, optional
        The other modes: ``"ttlqg"`` (a one-axis ttlqg model each), or a registered pyRTC
        predictor's name, or a mapping with ``type`` and that predictor's options.
        Default ``"ttlqg"``.
    n_vibrations : int or "auto", optional
        :func:`ttlqg.identify`'s vibrations per axis. Default ``"auto"``.
    ar_order : int or "auto", optional
        :func:`ttlqg.identify`'s atmosphere AR order. Default 2.
    identify_options : mapping, optional
        Further keyword arguments of :func:`ttlqg.identify` (``band``, ``refine``...).
    choose : bool, optional
        Where the tip/tilt model's adequacy verdict at the horizon says it predicts worse
        than a data-driven predictor by more than :data:`ttlqg.ADEQUACY_LIMIT` (on
        held-back data), run ttlqg's data-driven predictor
        (:func:`ttlqg.fit_ridge_predictor`, up to 512 lags) for tip and tilt instead.
        Default True.

    Attributes
    ----------
    identification : IdentificationResult or None
        The tip/tilt identification of the last :meth:`fit` (report, verdict, flags).
    filter : DisturbancePredictor or None
        The model-based predictor the last fit designed (None when no mode has a model).
    choice : str
        What predicts tip and tilt since the last fit: ``"model"`` or ``"data-driven"``.
    """

    def __init__(
        self,
        num_modes: int,
        horizon: int = 2,
        *,
        fs: float | None = None,
        tip_tilt_modes: Sequence[int] | None = None,
        others: str | Mapping[str, Any] = _OTHERS_TTLQG,
        n_vibrations: int | str = "auto",
        ar_order: int | str = 2,
        identify_options: Mapping[str, Any] | None = None,
        choose: bool = True,
    ) -> None:
        super().__init__(num_modes, horizon)
        if fs is None or not np.isfinite(float(fs)) or float(fs) <= 0:
            raise ParameterError(f"predictor.fs must be the loop's frame rate in Hz (> 0), got {fs!r}")
        self.fs = float(fs)
        default = (0, 1) if self.num_modes >= 2 else (0,)
        modes = tuple(int(mode) for mode in (default if tip_tilt_modes is None else tip_tilt_modes))
        if not 1 <= len(modes) <= 2 or len(set(modes)) != len(modes) or not all(0 <= m < self.num_modes for m in modes):
            raise ParameterError(
                f"predictor.tip_tilt_modes must be one or two distinct modes in [0, {self.num_modes}), got {modes}"
            )
        self.tip_tilt_modes = modes
        self.other_modes = tuple(mode for mode in range(self.num_modes) if mode not in modes)
        self.others = self._others_config(others)
        self.n_vibrations = n_vibrations
        self.ar_order = ar_order
        self.identify_options = dict(identify_options or {})
        self.choose = bool(choose)
        self.identification: IdentificationResult | None = None
        self.filter: DisturbancePredictor | None = None
        self.choice = ""
        self._parts: tuple[DisturbancePredictor | WindowPredictor, ...] = ()
        self._delegate: ModalPredictor | None = None
        self._other_index = np.array(self.other_modes, dtype=np.intp)
        self._other_run = _run_of(self._other_index) if self.other_modes else None
        self._last = np.zeros(self.num_modes)
        self._out = np.zeros(self.num_modes)
        self.reset()

    def _others_config(self, others: str | Mapping[str, Any]) -> str | dict[str, Any]:
        if isinstance(others, str) and others.lower() == _OTHERS_TTLQG:
            return _OTHERS_TTLQG
        conf = {"type": others} if isinstance(others, str) else dict(others)
        name = str(conf.get("type", "")).lower()
        if name in (PREDICTOR_NAME, ""):
            raise ParameterError(f"predictor.others must be 'ttlqg' or another pyRTC predictor's type, got {others!r}")
        conf["type"] = name
        conf["horizon"] = self.horizon
        if self.other_modes:  # an unknown name is refused now, not at the first fit
            make_predictor(conf, len(self.other_modes))
        return conf

    def _identify(self, series: NDArray, names: tuple[str, ...]) -> IdentificationResult:
        options = {"n_vibrations": self.n_vibrations, "ar_order": self.ar_order, **self.identify_options}
        options.setdefault("adequacy_delays", tuple(sorted({1, self.horizon})))
        try:
            return identify(series, self.fs, axis_names=names, **options)
        except TtlqgError as error:  # said in pyRTC's terms: what to do is in the loop, not in a file
            raise ParameterError(
                f"ttlqg could not identify {', '.join(names)} from the recorded pseudo-open loop: {error}. In pyRTC, "
                "record again (loop.configure_predictor(loop._predictor_conf) clears the record, e.g. after a "
                "calibration) or fit a clean stretch: loop.fit_predictor(loop.recorded_pol()[start:])"
            ) from error

    def fit(self, pol_history: Any) -> TtlqgPredictor:
        """Identify the models from ``(num_frames, num_modes)`` POL data and design the predictor; returns ``self``.

        The predictor's state is then the one the record leaves up to its last
        :data:`PYRTC_REPLAY` frames, which pyRTC's ``fit_predictor`` replays next (called
        directly, replay them, or :meth:`reset` and start afresh).

        Raises
        ------
        ValueError
            (pyRTC's) the history's shape, or fewer than 256 frames (ttlqg's
            identification minimum); ttlqg's typed errors (ValueError subclasses) for
            data it cannot identify (non-finite, constant).
        """
        history = self._history(pol_history, MIN_SAMPLES)
        names = ("tip", "tilt")[: len(self.tip_tilt_modes)]
        found = self._identify(history[:, self.tip_tilt_modes], names)
        logger.info("ttlqg identification of modes %s on %d frames at %g Hz, horizon %d:\n%s",
                    self.tip_tilt_modes, history.shape[0], self.fs, self.horizon, found.report())  # fmt: skip
        for name, verdict, flags in zip(names, found.adequacy, found.flags, strict=True):
            if verdict and max(verdict.values()) > ADEQUACY_LIMIT:
                ratios = ", ".join(f"{v:.3g} at delay {d}" for d, v in sorted(verdict.items()))
                logger.warning("ttlqg: the %s model predicts %s x worse than a data-driven predictor (held-back data)",
                               name, ratios)  # fmt: skip
            if flags:
                logger.warning("ttlqg: the %s fit is flagged: %s", name, ", ".join(flags))
        tip_tilt = history[:, self.tip_tilt_modes]
        verdict = max((axis.get(self.horizon, 0.0) for axis in found.adequacy), default=0.0)
        blocks, parts = [], []
        if self.choose and verdict > ADEQUACY_LIMIT:
            # The model leaves performance on the table on held-back data: choose, do not veto.
            window = WindowPredictor(fit_ridge_predictor(tip_tilt, self.horizon), self.tip_tilt_modes, self.num_modes)
            parts.append(window)
            self.choice = "data-driven"
            logger.warning("ttlqg: modes %s use ttlqg's data-driven predictor (%d lags): the model predicted %.3g x "
                           "worse on held-back data at delay %d (choose: false keeps the model)",
                           self.tip_tilt_modes, window.predictor.order, verdict, self.horizon)  # fmt: skip
        else:
            blocks.append(PredictorBlock(found.model, self.tip_tilt_modes, tuple(tip_tilt.mean(axis=0))))
            self.choice = "model"
        delegate = None
        if self.other_modes and self.others == _OTHERS_TTLQG:
            for mode in self.other_modes:
                one = self._identify(history[:, [mode]], (f"mode {mode}",))
                blocks.append(PredictorBlock(one.model, (mode,), (float(history[:, mode].mean()),)))
            logger.info("ttlqg: one-axis models of modes %s identified", list(self.other_modes))
        elif self.other_modes:
            delegate = make_predictor(self.others, len(self.other_modes)).fit(history[:, self.other_modes])
            logger.info("ttlqg: modes %s left to pyRTC's %s predictor", list(self.other_modes), delegate.name)
        self.filter = DisturbancePredictor(blocks, self.num_modes, self.horizon) if blocks else None
        self._parts = tuple(part for part in (self.filter, *parts) if part is not None)
        self._delegate = delegate
        self.identification = found
        variance = sum(part.error_variance() for part in self._parts)[list(self.tip_tilt_modes)]
        logger.info("ttlqg: predicted residual RMS of %s: %s (%s)", names,
                    ", ".join(f"{v**0.5:.4g}" for v in variance), self.choice)  # fmt: skip
        self.fitted = True
        self.reset()
        # Start from the state the record leaves, not from zero: a window of hundreds of
        # lags would otherwise predict from zeros for hundreds of frames. pyRTC's
        # fit_predictor then replays the record's last PYRTC_REPLAY frames, so the warm-up
        # stops that many frames short of the end and the replay continues it seamlessly.
        for pol in history[max(0, history.shape[0] - PYRTC_REPLAY - WARM_UP) : history.shape[0] - PYRTC_REPLAY]:
            self.update(pol)
        return self

    def update(self, pol: Any) -> None:
        """Take the newest ``(num_modes,)`` POL vector (before a fit: kept, for persistence)."""
        if not self._parts:
            try:
                np.copyto(self._last, pol, casting="same_kind")
            except (ValueError, TypeError) as error:
                raise ShapeError(f"pol must have shape ({self.num_modes},), got {np.shape(pol)}") from error
            return
        for part in self._parts:  # pyRTC's float32 modes, cast into each part's buffer
            part.update(pol)
        if self._delegate is not None:
            if self._other_run is not None:
                self._delegate.update(pol[self._other_run])
            else:  # scattered modes: one gather (pyRTC's predictors allocate in any case)
                self._delegate.update(np.asarray(pol)[self._other_index])

    def predict(self) -> NDArray:
        """The POL ``horizon`` frames ahead, every mode (before a fit: the last POL, as pyRTC's persistence).

        A read-only view of an internal buffer, valid until the next call.
        """
        if not self._parts:
            np.copyto(self._out, self._last)
            return self._readonly
        for part in self._parts:
            part.predict(out=self._out)
        if self._delegate is not None:
            if self._other_run is not None:
                self._out[self._other_run] = self._delegate.predict()
            else:
                self._out.put(self._other_index, self._delegate.predict())
        return self._readonly

    def __getstate__(self) -> dict:
        return {key: value for key, value in self.__dict__.items() if key != "_readonly"}

    def __setstate__(self, state: dict) -> None:  # copies and pickles keep the view on their own buffer
        self.__dict__.update(state)
        self._readonly = self._out.view()
        self._readonly.setflags(write=False)

    def reset(self) -> None:
        """Zero the online state; the fitted models are kept."""
        self._last[:] = 0.0
        self._out[:] = 0.0
        self._readonly = self._out.view()
        self._readonly.setflags(write=False)
        for part in self._parts:
            part.reset()
        if self._delegate is not None:
            self._delegate.reset()
