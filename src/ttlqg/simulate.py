"""Closed-loop simulation on shared noise, and replay of recorded open-loop telemetry.

Both follow the timing convention of :mod:`ttlqg.models`: at frame ``k`` the residual
``y_k`` is measured, the controller returns ``u_k``, and ``u_k`` first shows in the
residual ``delay`` frames later. Every controller of one call sees the same noise (a
paired comparison, as in the paper's section 2.4).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from . import _validation as check
from .analysis import check_controller, check_loop
from .controllers import Controller
from .errors import ParameterError, ShapeError
from .models import StateSpace, covariance_factor, split_delay
from .persistence import Document, as_array

__all__ = ["SimulationResult", "replay", "simulate", "simulate_timed", "MIN_ACTING_SAMPLES"]

MIN_ACTING_SAMPLES = 16
"""Fewest samples a replay's commands must act on (after the delay): fewer hold no statistics worth a number."""


@dataclass(frozen=True)
class SimulationResult(Document):
    """One controller's closed-loop run.

    Attributes
    ----------
    name : str
        The controller's label (the key it was given under).
    residuals : ndarray, shape (n_steps, n_outputs)
        Measured residuals ``y_k``, noise included, in units.
    commands : ndarray, shape (n_steps, n_inputs)
        Commands ``u_k``, absolute corrector positions, in units.
    noiseless_residuals : ndarray or None, shape (n_steps, n_outputs)
        ``y_k - v_k``, the residual without measurement noise (None in a replay
        without added noise, where the recorded series already holds its noise).
    """

    SCHEMA = "ttlqg.simulation"
    WHAT = "simulation result"

    name: str
    residuals: NDArray
    commands: NDArray
    noiseless_residuals: NDArray | None = None

    def to_dict(self) -> dict[str, Any]:
        """Header and every field (``save`` to ``.h5`` for the arrays)."""
        return {**self.header(), "name": self.name, "residuals": self.residuals, "commands": self.commands,
                "noiseless_residuals": self.noiseless_residuals}  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SimulationResult:
        """Build from :meth:`to_dict` output (or a file's)."""
        cls.check(data)
        noiseless = data.get("noiseless_residuals")
        return cls(str(data["name"]), as_array(data["residuals"], "residuals", ndim=2),
                   as_array(data["commands"], "commands", ndim=2),
                   None if noiseless is None else as_array(noiseless, "noiseless_residuals", ndim=2))  # fmt: skip

    @property
    def rms(self) -> NDArray:
        """Root mean square of each residual, in units."""
        return np.sqrt(np.mean(self.residuals**2, axis=0))

    @property
    def variance(self) -> NDArray:
        """Mean square of each residual, in units squared (comparable to predicted variance)."""
        return np.mean(self.residuals**2, axis=0)


def simulate(
    plant: StateSpace,
    controllers: Mapping[str, Controller],
    n_steps: int,
    seed: int | np.random.Generator | None = None,
    *,
    initial_state: str | ArrayLike = "stationary",
    timing: Any = None,
    modes: ArrayLike | None = None,
) -> dict[str, SimulationResult]:
    r"""Run every controller in closed loop on the same process and measurement noise.

    .. math::

        y_k = C x_k + v_k, \quad u_k = \mathrm{controller}(y_k), \quad
        x_{k+1} = A x_k + B u_k + w_k.

    Parameters
    ----------
    plant : StateSpace
        Strictly proper plant (``D = 0``), e.g. ``model.with_delay(1)``.
    controllers : mapping of str to Controller
        Controllers by name; each is :meth:`reset` before its run.
    n_steps : int
        Number of frames, ``>= 1``.
    seed : int or numpy.random.Generator, optional
        Source of the noise (and of the initial state).
    initial_state : {"stationary", "zero"} or array_like, optional
        ``"stationary"`` (default) draws ``x_0`` from the open-loop stationary
        distribution when ``A`` is stable (zero otherwise), so no burn-in is needed.
    timing : FrameTiming, optional
        The frames' measured intervals and drops (:class:`ttlqg.FrameTiming`); then
        ``plant`` is a :class:`ttlqg.TimedPlant` (a continuous disturbance, exact over each
        interval) and the run is :func:`simulate_timed`'s, ``n_steps`` its
        frames.
    modes : array_like of int, optional
        For a :class:`ttlqg.JumpPlant` (a delay that jumps between modes): each frame's
        mode, instead of a sequence drawn from its chain. The run is then
        :func:`ttlqg.simulate_markov_delay`'s (which also returns the modes).

    Returns
    -------
    dict of str to SimulationResult
        In the order of ``controllers``.
    """
    n_steps = check.frame_count(n_steps, "n_steps", minimum=1)
    from .timing import TimedPlant  # the continuous-time machinery loads only when asked for

    # A ttlqg.JumpPlant (its module builds on this one, so it is recognised by what it does).
    run_jumps = getattr(plant, "simulate_jumps", None)
    if run_jumps is not None:
        if timing is not None or not (isinstance(initial_state, str) and initial_state == "stationary"):
            raise ParameterError("a JumpPlant runs from the stationary state on the nominal frames (no timing)")
        return run_jumps(controllers, n_steps, seed, modes=modes)[0]
    if modes is not None:
        raise ParameterError("modes are for a ttlqg.JumpPlant (a delay that jumps between modes)")

    if timing is not None or isinstance(plant, TimedPlant):
        if timing is None or not isinstance(plant, TimedPlant):
            raise ParameterError(
                "a timing needs a ttlqg.TimedPlant (a continuous disturbance with its delay), and a TimedPlant a "
                "timing (ttlqg.FrameTiming): give both"
            )
        if timing.n_frames != n_steps:
            raise ParameterError(f"n_steps={n_steps} must equal the timing's {timing.n_frames} frames")
        return simulate_timed(plant, controllers, timing, seed)
    if not isinstance(controllers, Mapping) or not controllers:
        raise ParameterError("controllers must be a non-empty mapping from name to controller")
    for name, controller in controllers.items():
        check_loop(plant, controller, name=f"controller {name!r}")
    rng = np.random.default_rng(seed)
    x0 = _initial_state(plant, initial_state, rng)
    process = _gaussian(plant.W, n_steps, rng)
    noise = _gaussian(plant.V, n_steps, rng)
    transition = np.ascontiguousarray(np.hstack([plant.A, plant.B]))
    C = np.ascontiguousarray(plant.C)
    n = plant.n_states
    results = {}
    for name, controller in controllers.items():
        controller.reset()
        residuals = np.empty((n_steps, plant.n_outputs))
        commands = np.empty((n_steps, plant.n_inputs))
        state_and_command = np.zeros(n + plant.n_inputs)
        state_and_command[:n] = x0
        state = state_and_command[:n]
        next_state = np.empty(n)
        for k in range(n_steps):
            y = residuals[k]
            np.matmul(C, state, out=y)
            y += noise[k]
            u = controller.step(y)
            commands[k] = u
            state_and_command[n:] = u
            np.matmul(transition, state_and_command, out=next_state)
            next_state += process[k]
            state[:] = next_state
        results[name] = SimulationResult(name, residuals, commands, residuals - noise)
    return results


def replay(
    open_loop: ArrayLike,
    controllers: Mapping[str, Controller],
    delay: float,
    *,
    noise_sigma: ArrayLike | None = None,
    seed: int | np.random.Generator | None = None,
) -> dict[str, SimulationResult]:
    r"""Close the loop on a recorded open-loop series: :math:`y_k = ol_k + u_{k-d} (+ n_k)`.

    Commands are absolute corrector positions in the units of the series and add to
    it (the corrector cancels ``ol`` with ``u = -ol``); ``u_{k-d} = 0`` for ``k < d``.
    This is how controllers are judged on real telemetry. A fractional delay
    ``d + alpha`` applies :math:`(1 - \alpha) u_{k-d} + \alpha u_{k-d-1}`, as
    :meth:`ttlqg.StateSpace.with_delay` models it.

    Parameters
    ----------
    open_loop : array_like, shape (n_samples,) or (n_samples, n_axes)
        Open-loop measurements (for example pseudo-open-loop), in units.
    controllers : mapping of str to Controller
        Controllers by name, each taking and returning ``n_axes`` values.
    delay : float
        Loop delay ``>= 1`` in frames.
    noise_sigma : array_like, shape (n_axes,), optional
        Standard deviation of extra white measurement noise per axis (same draw for
        every controller). None adds nothing.
    seed : int or numpy.random.Generator, optional
        Source of the extra noise.

    Returns
    -------
    dict of str to SimulationResult
        In the order of ``controllers``.
    """
    data = check.as_series(open_loop, "open_loop", min_length=1)
    total = check.positive(delay, "delay")
    if total < 1.0:
        raise ParameterError(f"delay must be >= 1 frame, got {total:g}")
    d, alpha = split_delay(total)
    n_samples, n_axes = data.shape
    if not isinstance(controllers, Mapping) or not controllers:
        raise ParameterError("controllers must be a non-empty mapping from name to controller")
    if n_samples - d < MIN_ACTING_SAMPLES:
        raise ShapeError(
            f"open_loop has {n_samples} samples for delay={total:g}: a replay needs at least "
            f"{MIN_ACTING_SAMPLES} samples that a command acts on ({d + MIN_ACTING_SAMPLES} in all)"
        )
    for name, controller in controllers.items():
        # The one compatibility check (axes, design delay, a stable loop around the delay).
        check_controller(controller, n_axes=n_axes, delay=total, name=f"controller {name!r}", against="open_loop")
    added = None
    if noise_sigma is not None:
        sigma = check.as_finite(noise_sigma, "noise_sigma").reshape(-1)
        if sigma.size not in (1, n_axes) or np.any(sigma < 0):
            raise ParameterError(f"noise_sigma must be >= 0 with shape ({n_axes},), got {sigma.tolist()}")
        added = np.random.default_rng(seed).standard_normal((n_samples, n_axes)) * sigma
    measured = data if added is None else data + added
    results = {}
    for name, controller in controllers.items():
        controller.reset()
        residuals = np.empty((n_samples, n_axes))
        commands = np.zeros((n_samples, n_axes))
        for k in range(n_samples):
            y = residuals[k]
            y[:] = measured[k]
            if k >= d:
                y += (1.0 - alpha) * commands[k - d] if alpha else commands[k - d]
            if alpha and k > d:
                y += alpha * commands[k - d - 1]
            commands[k] = controller.step(y)
        noiseless = None if added is None else residuals - added
        results[name] = SimulationResult(name, residuals, commands, noiseless)
    return results


def integrator_replay_variance(open_loop: ArrayLike, gains: ArrayLike, delay: int, *, leak: float = 1.0) -> NDArray:
    r"""Residual variance of :func:`replay` with an integrator, for many gains at once.

    The integrator loop :math:`y_k = ol_k + u_{k-d}`, :math:`u_k = \ell u_{k-1} - g y_k`
    is the linear filter

    .. math::

        y = \frac{1 - \ell z^{-1}}{1 - \ell z^{-1} + g z^{-d}}\, ol,

    run here with :func:`scipy.signal.lfilter` (a gain scan costs no Python loop per
    sample). An unstable gain gives an infinite variance.

    Parameters
    ----------
    open_loop : array_like, shape (n_samples, n_axes)
        Open-loop series, in units.
    gains : array_like, shape (n_gains,)
        Candidate gains, ``>= 0``.
    delay : int
        Loop delay ``d >= 1`` in frames.
    leak : float, optional
        Leak factor in [0, 1]. Default 1.

    Returns
    -------
    ndarray, shape (n_gains, n_axes)
        Mean square residual per gain and axis, units squared.
    """
    import scipy.signal

    data = check.as_series(open_loop, "open_loop", min_length=1)
    d = check.frame_count(delay, "delay", minimum=1)
    grid = check.as_finite(gains, "gains").reshape(-1)
    if np.any(grid < 0):
        raise ParameterError(f"gains must be >= 0, got {grid.tolist()}")
    leak = check.real_scalar(leak, "leak")
    variances = np.empty((grid.size, data.shape[1]))
    numerator = np.array([1.0, -leak])
    for index, gain in enumerate(grid):
        denominator = np.zeros(d + 1)
        denominator[0], denominator[1] = 1.0, -leak
        denominator[d] += gain
        if np.max(np.abs(np.roots(denominator)), initial=0.0) >= 1.0:
            variances[index] = np.inf
            continue
        residual = scipy.signal.lfilter(numerator, denominator, data, axis=0)
        variances[index] = np.mean(residual**2, axis=0)
    return variances


def _gaussian(covariance: NDArray, n_steps: int, rng: np.random.Generator) -> NDArray:
    """Draws of N(0, covariance), shape (n_steps, dim); works for singular covariances."""
    factor = covariance_factor(covariance, drop_null=False)  # every column: the same draws whatever the rank
    return rng.standard_normal((n_steps, covariance.shape[0])) @ factor.T


def _initial_state(plant: StateSpace, initial_state: str | ArrayLike, rng: np.random.Generator) -> NDArray:
    if isinstance(initial_state, str):
        if initial_state == "zero":
            return np.zeros(plant.n_states)
        if initial_state != "stationary":
            raise ParameterError(f"initial_state must be 'stationary', 'zero' or an array, got {initial_state!r}")
        try:
            covariance = plant.stationary_covariance()
        except ParameterError:
            return np.zeros(plant.n_states)
        return _gaussian(covariance, 1, rng)[0]
    x0 = check.as_finite(initial_state, "initial_state").reshape(-1)
    if x0.size != plant.n_states:
        raise ShapeError(f"initial_state must have shape ({plant.n_states},), got {np.shape(initial_state)}")
    return x0


def _drive(controller: Controller, y: NDArray, dt: float, dropped: bool) -> NDArray:
    """One frame of any controller: timed where it can be, its time update (or its last command) on a drop."""
    step_timed = getattr(controller, "step_timed", None)
    if step_timed is not None:  # a timing-aware controller (ttlqg.TimingAwareLQG)
        return controller.predict_timed(dt) if dropped else step_timed(y, dt)  # type: ignore[attr-defined]
    if dropped:
        predict = getattr(controller, "predict", None)
        return predict() if predict is not None else None  # type: ignore[return-value]
    return controller.step(y)


def simulate_timed(
    plant: Any,
    controllers: Mapping[str, Controller],
    timing: Any,
    seed: int | np.random.Generator | None = None,
) -> dict[str, SimulationResult]:
    """Every controller in closed loop on the same continuous disturbance, frames at ``timing``'s times.

    The disturbance over each frame is the exact discretisation for that frame's interval;
    the command computed at frame ``k`` acts on frame ``k + plant.delay``. A dropped frame
    is exposed (its residual is recorded) but its measurement does not reach the
    controller: a :class:`ttlqg.TimingAwareLQG` takes its timed time update, an
    :class:`ttlqg.LQG` its own (``predict``), any other controller holds its last command.

    Parameters
    ----------
    plant : ttlqg.TimedPlant
        The disturbance and the delay.
    controllers : mapping of str to Controller
        Controllers by name (their measurements and commands: one per axis).
    timing : ttlqg.FrameTiming
        The frames' intervals and drops.
    seed : int or numpy.random.Generator, optional
        Source of the noise (the same draws for every controller).

    Returns
    -------
    dict of str to SimulationResult
    """
    from .timing import FrameTiming, TimedPlant  # the continuous-time machinery, loaded only when asked for

    if not isinstance(plant, TimedPlant):
        raise ParameterError(f"plant must be a ttlqg.TimedPlant, got {type(plant).__name__}")
    if not isinstance(timing, FrameTiming):
        raise ParameterError(f"timing must be a ttlqg.FrameTiming, got {type(timing).__name__}")
    if not isinstance(controllers, Mapping) or not controllers:
        raise ParameterError("controllers must be a non-empty mapping from name to controller")
    p = plant.n_axes
    for name, controller in controllers.items():
        if controller.n_inputs != p or controller.n_measurements != p:
            raise ShapeError(f"controller {name!r} must take and return {p} values (one per axis)")
    rng = np.random.default_rng(seed)
    n_frames = timing.n_frames
    cache: dict[float, tuple[NDArray, NDArray, NDArray, NDArray]] = {}
    frames = []
    for dt in timing.intervals:
        key = float(dt)
        if key not in cache:
            A, W, V = plant.matrices(key)
            cache[key] = (A, covariance_factor(W, drop_null=False), V, covariance_factor(V, drop_null=False))
        frames.append(cache[key])
    n = frames[0][0].shape[0]
    A0, W0, _ = plant.matrices(plant.nominal)
    x0 = covariance_factor(scipy.linalg.solve_discrete_lyapunov(A0, W0), drop_null=False) @ rng.standard_normal(n)
    process = [f[1] @ rng.standard_normal(f[1].shape[1]) for f in frames]
    noise = [f[3] @ rng.standard_normal(f[3].shape[1]) for f in frames]
    C, d = plant.C, plant.delay
    results = {}
    for name, controller in controllers.items():
        controller.reset()
        residuals = np.empty((n_frames, p))
        clean = np.empty((n_frames, p))
        commands = np.zeros((n_frames, p))
        x = x0.copy()
        last = np.zeros(p)
        for k in range(n_frames):
            A = frames[k][0]
            x = A @ x + process[k] if k else x
            applied = commands[k - d] if k >= d else 0.0
            clean[k] = C @ x + applied
            residuals[k] = clean[k] + noise[k]
            u = _drive(controller, residuals[k], float(timing.intervals[k]), bool(timing.dropped[k]))
            last = last if u is None else np.array(u, dtype=float)
            commands[k] = last
        results[name] = SimulationResult(name, residuals, commands, clean)
    return results
