r"""Closed-loop self-tuning, as on sky: identify from the loop's own telemetry, switch bumplessly.

No telescope opens its loop to tune (SPHERE's tip-tilt LQG and CANARY's regulators are
identified from closed-loop data and re-tuned periodically). :class:`SelfTuning` is a
controller that does the same on any loop ttlqg runs (:func:`ttlqg.simulate`,
:func:`ttlqg.replay`, :class:`~ttlqg.realtime.Experiment` offline and in real time,
``ttlqg run --self-tune``):

1. It starts with a running controller (an integrator by default) and keeps the last
   ``window`` seconds of its measurements :math:`y_k` and commands :math:`u_k`.
2. Every ``interval`` seconds (or on :meth:`SelfTuning.retune`) it reconstructs the
   pseudo-open loop, :math:`\mathrm{pol}_k = y_k - u_{k-d}` (ttlqg's convention, the
   corrector's position adds; :func:`ttlqg.pseudo_open_loop`), identifies a disturbance
   model from the window's head (:func:`ttlqg.identify`, adequacy scored at the loop's
   delay) and designs an LQG; on the same head it trains the long-memory predictive
   controller (:class:`ttlqg.Predictive`, history validated up to 512 lags)
   (:func:`design_from_closed_loop`).
3. It chooses as ``ttlqg tune`` chooses, where it can be checked: the candidates and the
   running controller are replayed on the window's pseudo-open loop and scored on its
   held-back tail (the last ``holdout`` of the window, which neither design saw). The
   best candidate (the LQG unless the predictive one beats it by ``improvement``) is
   switched in when its residual variance there is below the running controller's by
   ``improvement``; a window too short for a tail has the LQG alone, judged by the
   predicted variances on the identified plant (:func:`ttlqg.predicted_variance`). The
   model's adequacy verdict (:data:`ttlqg.ADEQUACY_LIMIT`) is reported, not a veto: a
   crowded spectrum the model's class misses still gets the predictive controller, and a
   model the verdict finds wanting can still be far better than the loop's integrator.
   Otherwise the running controller stays, and the refusal is logged with its reason.
4. The switch is bumpless: the new controller takes over with the state it would hold had
   it run all along, computed from the recent frames with the commands the loop really
   applied (:meth:`ttlqg.LQG.start_from` over the estimator's settling time; the
   predictive controller's finite history exactly, :meth:`ttlqg.Predictive.start_from`),
   so its first command continues the loop instead of restarting it from zero.

Every attempt is a :class:`TuningEvent` in :attr:`SelfTuning.events`: frame, decision,
reason, both predicted and the held-back variances (each candidate's and the running
controller's), adequacy and the model (JSON-ready),
which a real-time run saves in its telemetry metadata.

The design takes seconds. ``asynchronous=False`` (offline loops) computes it at the frame it
is due, so a seed gives the same run every time; ``asynchronous=True`` (real time) hands it
to a worker process in the idle scheduling class and keeps stepping the running controller;
the switch happens at the first frame after the design arrives.
"""

from __future__ import annotations

import contextlib
import logging
import numbers
import time
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .. import _validation as check
from .._lifetime import die_with_parent
from ..controllers import LQG, Controller, ControllerStateSpace, Integrator
from ..errors import ParameterError
from ..predictive import Predictive
from ..telemetry.checks import MIN_SAMPLES, check_sampling_frequency
from .closed_loop_design import DEFAULT_IMPROVEMENT, TuningDesign, TuningEvent, design_from_closed_loop

if TYPE_CHECKING:
    from ..identification import IdentifyOptions

__all__ = ["SelfTuning", "DEFAULT_INTERVAL"]

logger = logging.getLogger(__name__)

DEFAULT_INTERVAL = 20.0
"""Seconds between re-tunes (the issue's 10-30 s; on sky, how fast the turbulence changes)."""


DEFAULT_WORKER_NICE = 10
"""The design worker's niceness (0-19) once promoted out of the idle class (:class:`SelfTuning`)."""

DEFAULT_PROMOTE_AFTER = 3.0
"""Seconds a design may wait in the idle class before its worker is promoted to ``worker_nice``.

Measured on a 2-core VM: with a CPU idle, a design takes 0.3-0.7 s in the idle class and the
loop loses no frame to it; with a third process keeping a CPU busy, an idle-class worker
got no CPU at all (the design never came back), while at nice 10 it came 2 s after it was
due, and at nice 0 in 0.25 s."""


def _low_priority(niceness: int) -> None:
    """Worker initialiser: its nice value, one BLAS thread, its imports done, then the idle scheduling class.

    In the idle class the worker runs only on a CPU the loop's processes leave idle, so it
    cannot delay a frame; the loop promotes it to ``niceness`` if a design waits too long
    (:meth:`SelfTuning._collect`). The identification's warnings stay off the terminal
    the loop reports on: each is also a flag of the model, which the event carries.
    """
    import logging
    import os

    die_with_parent()  # a design worker of a loop that is gone has nothing to design for
    logging.getLogger("ttlqg").setLevel(logging.ERROR)
    with contextlib.suppress(AttributeError, OSError):
        os.nice(niceness)  # what applies now, and after a promotion back to SCHED_OTHER
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    # The imports (seconds of CPU) before the idle class, not in it: they run before the
    # loop's frame 0, and in the idle class on a machine whose CPUs are both busy they got no
    # CPU at all (the worker's start timed out after 60 s).
    from ..identification import identify  # noqa: F401  (imported now, not when the first design is due)

    with contextlib.suppress(AttributeError, OSError):
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))


def _ready() -> int:
    """The worker's first task: its process id, so that it starts (and imports) before a design is due."""
    import os

    return os.getpid()


def _runs_realtime() -> bool:
    """True when the calling thread (the control loop's) runs at a real-time scheduling policy."""
    import os

    try:
        return os.sched_getscheduler(0) in (os.SCHED_FIFO, os.SCHED_RR)
    except (AttributeError, OSError):
        return False


def _promote(pid: int) -> bool:
    """Move a worker from the idle class to the normal one (its nice value stays); False if not allowed."""
    import os

    try:
        os.sched_setscheduler(pid, os.SCHED_OTHER, os.sched_param(0))
    except (AttributeError, OSError, ProcessLookupError):
        return False
    return True


MAX_WINDOW_FRAMES = 2_000_000
"""Most frames a re-tune identifies from: 1.8 million samples took ``identify`` 3 min 38 s
and 1.9 GB (issue 46), and the loop keeps the window twice (measurements and commands)."""


class SelfTuning:
    """A controller that re-tunes itself from its own closed-loop telemetry (module docstring).

    Parameters
    ----------
    fs : float
        Frame rate in Hz.
    delay : float
        Loop delay in frames, ``>= 1`` (the measured one, fractional or whole; the
        pseudo-open loop and the design use it).
    initial : Controller, optional
        The controller the loop starts with. Default ``Integrator(0.3)`` on ``n_axes`` axes.
    n_axes : int, optional
        Axes, when ``initial`` is not given. Default 2.
    interval : float, optional
        Seconds between re-tunes (:data:`DEFAULT_INTERVAL`); ``inf`` for on demand only
        (:meth:`retune`).
    window : float, optional
        Seconds of telemetry each re-tune identifies from. Default ``interval`` (capped at
        60 s when ``interval`` is infinite).
    improvement : float, optional
        Predicted improvement a design needs to be switched in (:data:`DEFAULT_IMPROVEMENT`).
    identify_options : IdentifyOptions or mapping, optional
        How each re-tune identifies (:func:`ttlqg.identify`'s defaults when not given).
    asynchronous : bool, optional
        Design in a worker process while the loop runs (real time); default False (offline:
        the design is computed at the frame it is due).
    worker_nice : int, optional
        The worker's niceness, 0-19, once promoted (:data:`DEFAULT_WORKER_NICE`).
    promote_after : float, optional
        Seconds a design may wait in the idle class before the worker is promoted (at once
        when the loop runs at a real-time priority, which no normal process can delay)
        (:data:`DEFAULT_PROMOTE_AFTER`): on a machine whose CPUs are all busy the idle
        class would never run it.
    name : str, optional
        Label used in results.

    See Also
    --------
    ttlqg.design_from_closed_loop : one re-tune: the pseudo-open loop, identification, the switch rule.
    ttlqg.realtime.Experiment : where it runs in real time (``asynchronous=True``).

    Examples
    --------
    Replayed offline on a series with a vibration, starting from an integrator:

    >>> import numpy as np, ttlqg as tt
    >>> rng = np.random.default_rng(0)
    >>> t = np.arange(4000) / 100.0
    >>> data = np.column_stack([np.sin(2 * np.pi * 9 * t), np.cos(2 * np.pi * 14 * t)])
    >>> data = data + 0.1 * rng.standard_normal(data.shape)
    >>> options = tt.IdentifyOptions(n_vibrations=1)
    >>> tuning = tt.SelfTuning(100.0, 1, initial=tt.Integrator(0.3), interval=15.0, identify_options=options)
    >>> run = tt.replay(data, {"self-tuning": tuning}, 1)["self-tuning"]
    >>> [event.accepted for event in tuning.events]
    [True, False]
    """

    def __init__(
        self,
        fs: float,
        delay: float,
        *,
        initial: Controller | None = None,
        n_axes: int = 2,
        interval: float = DEFAULT_INTERVAL,
        window: float | None = None,
        improvement: float = DEFAULT_IMPROVEMENT,
        identify_options: IdentifyOptions | Mapping[str, Any] | None = None,
        asynchronous: bool = False,
        worker_nice: int = DEFAULT_WORKER_NICE,
        promote_after: float = DEFAULT_PROMOTE_AFTER,
        name: str = "self-tuning",
    ):
        self.fs = check_sampling_frequency(fs)
        self.delay = check.real_scalar(delay, "delay")
        if not 1.0 <= self.delay <= 1000.0:
            raise ParameterError(f"delay must be in [1, 1000] frames (a loop acts on a later frame), got {delay!r}")
        if initial is None:
            initial = Integrator(0.3, n_inputs=check.count(n_axes, "n_axes", minimum=1))
        self.initial = initial
        if self.initial.n_inputs != self.initial.n_measurements:
            raise ParameterError(
                f"initial must command every axis it measures, got {self.initial.n_inputs} commands "
                f"for {self.initial.n_measurements} measurements"
            )
        if isinstance(interval, bool) or not isinstance(interval, numbers.Real) or not float(interval) > 0:
            raise ParameterError(f"interval must be > 0 seconds (inf for on demand only), got {interval!r}")
        interval = float(interval)
        self.interval = interval
        if window is None:
            window = interval if np.isfinite(interval) else 60.0
        self.window = check.positive(window, "window")
        self.improvement = check.real_scalar(improvement, "improvement")
        if not 0.0 <= self.improvement < 1.0:
            raise ParameterError(f"improvement must be in [0, 1), got {improvement!r}")
        from ..identification import IdentifyOptions  # deferred: see design_from_closed_loop

        given = identify_options if identify_options is not None else IdentifyOptions()
        self.identify_options = given if isinstance(given, IdentifyOptions) else IdentifyOptions(**given)
        self.asynchronous = bool(asynchronous)
        self.worker_nice = check.count(worker_nice, "worker_nice")
        if self.worker_nice > 19:
            raise ParameterError(f"worker_nice must be in 0..19, got {worker_nice!r}")
        self.promote_after = check.positive(promote_after, "promote_after")
        self.promotions = 0
        self._worker: Any = None  # the ready future, holding the worker's pid
        self._submitted = 0.0
        self.name = name
        self._interval_frames = round(interval * self.fs) if np.isfinite(interval) else None
        if self._interval_frames is not None and self._interval_frames < 1:  # 0 frames: a re-tune every frame, forever
            raise ParameterError(f"interval must be at least one frame ({1 / self.fs:.3g} s at {self.fs:g} Hz; inf for "
                                 f"on demand only), got {interval:g} s")  # fmt: skip
        if not self.window * self.fs <= MAX_WINDOW_FRAMES:  # before any allocation: 1e9 s asked for 1.46 TiB
            raise ParameterError(
                f"window must hold at most {MAX_WINDOW_FRAMES} frames ({MAX_WINDOW_FRAMES / self.fs:.4g} s at "
                f"{self.fs:g} Hz: an identification of that many samples takes minutes and gigabytes), "
                f"got {self.window:g} s"
            )
        self._window_frames = round(self.window * self.fs)
        shortest = MIN_SAMPLES + int(np.ceil(self.delay))
        if self._window_frames < shortest:
            raise ParameterError(
                f"window must hold at least {shortest} frames to identify from ({shortest / self.fs:.3g} s at "
                f"{self.fs:g} Hz), got {self.window:g} s ({self._window_frames} frames)"
            )
        # The history also holds the frames a design waits for in a worker, and the warm start's.
        self._capacity = self._window_frames + max(round(5 * self.fs), 1000)
        p = self.initial.n_measurements
        self._y = np.full((self._capacity, p), np.nan)
        self._u = np.zeros((self._capacity, p))
        self._executor: Any = None
        self._clear()

    # ------------------------------------------------------------------ Controller protocol

    @property
    def n_inputs(self) -> int:
        """Commands per frame."""
        return self.initial.n_inputs

    @property
    def n_measurements(self) -> int:
        """Measurements per frame."""
        return self.initial.n_measurements

    @property
    def controller(self) -> Controller:
        """The controller running now."""
        return self._running

    def reset(self) -> None:
        """Back to the initial controller, with no history and no events.

        Asynchronous: the design worker is started here, before the loop's first frame, so
        that its imports are done by the time the first design is due.
        """
        self._clear()
        if self.asynchronous:
            self.start_worker()

    def _clear(self) -> None:
        self.initial.reset()
        self._running: Controller = self.initial
        self._frame = -1
        self._y[:] = np.nan
        self._u[:] = 0.0
        self._due = self._interval_frames
        self._requested = False
        self._pending: tuple[int, TuningDesign] | None = None
        self._future: tuple[int, Any] | None = None
        self.events: list[TuningEvent] = []

    def step(self, y: NDArray) -> NDArray:
        """Record ``y_k``, return ``u_k`` (from the running controller, or the new one taking over)."""
        self._frame += 1
        k = self._frame
        self._y[k % self._capacity] = y
        self._collect()
        if self._pending is not None:
            command = self._take_over()
        else:
            command = self._running.step(y)
        self._u[k % self._capacity] = command
        self._schedule()
        return command

    __call__ = step

    def predict(self) -> NDArray:
        """A frame without measurement: the running controller's prediction (a switch waits for a measurement)."""
        self._frame += 1
        k = self._frame
        self._y[k % self._capacity] = np.nan
        predict = getattr(self._running, "predict", None)
        command = predict() if predict is not None else self._u[(k - 1) % self._capacity]
        self._u[k % self._capacity] = command
        self._collect()
        self._schedule()
        return command

    def state_space(self) -> ControllerStateSpace:
        """The running controller's realisation (the self-tuning loop as a whole is not linear)."""
        return self._running.state_space()

    # ------------------------------------------------------------------ tuning

    def retune(self) -> None:
        """Re-tune after the next frame, whatever the interval (on demand)."""
        self._requested = True

    def switch(self, controller: LQG | Predictive, reason: str = "switched on request") -> None:
        """Hand the loop to ``controller`` bumplessly at the next measured frame.

        ``controller`` takes over from the loop's recent frames and the commands really
        applied (:meth:`ttlqg.LQG.start_from`, :meth:`ttlqg.Predictive.start_from`), so its
        first command continues the loop.
        """
        if not isinstance(controller, LQG | Predictive):
            raise ParameterError(
                f"controller must be a ttlqg.LQG or a ttlqg.Predictive (it takes over from the loop's recent "
                f"frames), got {type(controller).__name__}"
            )
        if (controller.n_inputs, controller.n_measurements) != (self.n_inputs, self.n_measurements):
            raise ParameterError(
                f"controller must have {self.n_inputs} commands and {self.n_measurements} measurements, "
                f"got {controller.n_inputs} and {controller.n_measurements}"
            )
        self._pending = (self._frame, TuningDesign(True, reason, controller))

    def _history(self, frames: int, end: int) -> tuple[NDArray, NDArray]:
        """Measurements and commands of frames ``end - frames + 1 .. end`` (oldest first)."""
        frames = min(frames, end + 1, self._capacity)
        index = np.arange(end - frames + 1, end + 1) % self._capacity
        return self._y[index].copy(), self._u[index].copy()

    def _schedule(self) -> None:
        """Start a re-tune after this frame when one is due and none is under way."""
        k = self._frame
        due = self._due is not None and k + 1 >= self._due
        if not (due or self._requested) or self._pending is not None or self._future is not None:
            return
        if due:
            self._due = k + 1 + self._interval_frames
        if k + 1 < self._window_frames and not self._requested:
            return  # not a full window yet: the next interval will have one
        self._requested = False
        residuals, commands = self._history(self._window_frames, k)
        arguments = (residuals, commands, self.fs, self.delay, self._running)
        options = {"improvement": self.improvement, "identify_options": self.identify_options}
        if not self.asynchronous:
            self._decide(k, design_from_closed_loop(*arguments, **options))
            return
        self.start_worker()
        self._submitted = time.monotonic()
        self._future = (k, self._executor.submit(design_from_closed_loop, *arguments, **options))

    def start_worker(self, *, wait: bool = False, timeout: float = 60.0) -> None:
        """Start the design worker (asynchronous mode): one spawned process, idle class, its imports done.

        :class:`~ttlqg.realtime.Experiment` calls it with ``wait=True`` before a real-time run,
        so that the worker's start-up is over before frame 0.
        """
        if self._executor is not None:
            if wait and self._worker is not None:
                self._worker.result(timeout=timeout)
            return
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self._executor = ProcessPoolExecutor(
            max_workers=1,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_low_priority,
            initargs=(self.worker_nice,),
        )
        self._worker = self._executor.submit(_ready)  # the process starts with its first task: now
        if wait:
            self._worker.result(timeout=timeout)

    def _collect(self) -> None:
        """Take a design a worker finished; promote a worker the idle class has left waiting too long."""
        if self._future is None:
            return
        if not self._future[1].done():
            waited = time.monotonic() - self._submitted
            ready = self._worker is not None and self._worker.done()
            # A loop at a real-time priority preempts any normal process whenever it wants its
            # CPU: the worker cannot delay a frame from the normal class, so it goes there at
            # once instead of waiting in the idle class behind whatever else keeps a CPU busy.
            patience = 0.0 if _runs_realtime() else self.promote_after
            if not self.promotions and waited > patience and ready:  # once: it stays promoted
                if _promote(self._worker.result()):
                    self.promotions += 1
                    logger.info("self-tuning worker promoted from the idle class after %.1f s", waited)
                else:
                    self.promote_after = float("inf")  # not allowed here: stop asking
            return
        requested, future = self._future
        self._future = None
        try:
            design = future.result()
        except Exception as error:  # the worker's failure refuses the switch; the loop goes on
            design = TuningDesign(False, f"the design failed in its worker: {type(error).__name__}: {error}")
        self._decide(requested, design)

    def _decide(self, requested: int, design: TuningDesign) -> None:
        if design.accepted:
            self._pending = (requested, design)  # taken over at the next measured frame
            return
        self._log(requested, self._frame, design, self._running.name)

    def _take_over(self) -> NDArray:
        """The new controller's first command, from its estimate over the recent frames."""
        requested, design = self._pending
        self._pending = None
        new = design.controller
        k = self._frame
        # Frames for the zero start to fade to 1e-4 of the state: far below its estimation error.
        frames = min(new.settling_frames(1e-4), self._capacity - 1, k + 1)
        # One window, a frame longer: each measurement with the command issued the frame before it.
        measured, issued = self._history(frames + 1, k)
        if measured.shape[0] == frames:  # the loop's first frame is in it: no command before that
            issued = np.vstack([np.zeros((1, self.n_inputs)), issued])
        else:
            measured = measured[1:]
        command = new.start_from(measured, issued[:-1])
        self._running = new
        self._log(requested, k, design, new.name)
        return command

    def _log(self, requested: int, frame: int, design: TuningDesign, running: str) -> None:
        self.events.append(
            TuningEvent(
                requested=requested,
                frame=frame,
                accepted=design.accepted,
                reason=design.reason,
                controller=running,
                predicted_new=design.predicted_new,
                predicted_running=design.predicted_running,
                adequacy=design.adequacy,
                model=design.model,
                frames_used=design.frames_used,
                frames_filled=design.frames_filled,
                seconds=design.seconds,
                held_back_new=design.held_back_new,
                held_back_running=design.held_back_running,
                held_back_designs=design.held_back_designs,
            )
        )

    def __getstate__(self) -> dict:
        """A copy (or a pickle) has no worker: its designs would land in the original's."""
        state = self.__dict__.copy()
        state.update(_executor=None, _worker=None, _future=None)
        return state

    def close(self) -> None:
        """Stop the design worker (asynchronous mode); the loop can go on with what it has."""
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor = None
            self._worker = None

    def __repr__(self) -> str:
        return (
            f"SelfTuning(fs={self.fs:g}, delay={self.delay:g}, interval={self.interval:g} s, "
            f"running={self._running.name!r}, switches={sum(e.accepted for e in self.events)})"
        )
