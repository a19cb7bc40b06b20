r"""A control law slower than a frame: stepped every ``r`` frames on their mean, its command held.

The paper's future work (section 4): "control laws that take longer than the loop rate
to compute can still be run, provided they are designed to tolerate this inherent
delay". A law that needs ``c`` frames of compute cannot see every frame; it can see
every ``r``-th (``r >= c``). :class:`MultiRateLaw` gives it what a slower camera would:
the mean of the ``r`` frames of each *slow frame* (an exposure ``r`` frames long), once per
slow frame; the command it returns is applied ``q`` frames after the slow frame's last
measurement (``q >= c``: the compute latency, fixed, so that the design knows it) and held
until the next one. At fast frame ``k``, phase :math:`\phi = k \bmod r`:

1. the measurement joins the slow frame's sum, :math:`s \leftarrow s + y_k`;
2. at the apply phase :math:`a = (r - 1 + q) \bmod r` the held command becomes the pending one;
3. at the last phase :math:`\phi = r - 1` the law steps on the mean, :math:`\bar y = s / r`,
   and its command becomes the pending one (``s`` restarts);
4. the loop writes the held command.

**The design** (:func:`multirate_lqg`): with exposure-averaging sampling, the mean of ``r``
contiguous frames *is* the slow camera's exposure, so the law is an ordinary LQG on the
model taken to the slow rate :math:`f_s / r` through its continuous-time form
(:meth:`ttlqg.DisturbanceModel.at_rate`). A command applied at fast frame
``(m + 1) r - 1 + q`` reaches the exposures from ``D - 1`` frames later (``D`` the loop's
own delay in fast frames), that is :math:`(q + D - 1) / r` slow frames into slow frame
``m + 1``: the slow design delay is :math:`1 + (q + D - 1)/r` (fractional when it falls
inside a slow exposure: the blend of :meth:`ttlqg.StateSpace.with_delay`).

**Its variance** (:func:`multirate_variance`): law, sum, pending and held command are one
linear controller whose matrices depend on the phase, so the loop on the fast plant is
periodic with period ``r``. Its stationary covariance at phase 0 solves the Lyapunov
equation of the monodromy :math:`\Phi = A_{r-1} \cdots A_0` with the noise gathered over a
period; the other phases follow by propagation, and the variance is the average over the
phases. :func:`multirate_standard_error` is the standard error of a measured mean square
over ``n`` frames, from the same second moments (the lag covariances, each phase's).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from . import _validation as check
from .analysis import check_loop
from .controllers import LQG, Controller, ControllerStateSpace
from .disturbance import DisturbanceModel
from .errors import ParameterError, ShapeError, UnstableClosedLoopError
from .models import StateSpace, spectral_radius

__all__ = ["MultiRateLaw", "multirate_lqg", "multirate_variance", "multirate_standard_error", "slow_design_delay"]


def slow_design_delay(frames_per_step: int, latency_frames: int, loop_delay: float) -> float:
    """The slow law's design delay, in slow frames: ``1 + (latency + loop_delay - 1) / frames_per_step``.

    Parameters
    ----------
    frames_per_step : int
        ``r``: fast frames per slow frame.
    latency_frames : int
        ``q``: fast frames from the slow frame's last measurement to the frame its command is written.
    loop_delay : float
        The loop's own delay in fast frames (``>= 1``).
    """
    r = check.count(frames_per_step, "frames_per_step", minimum=1)
    q = check.count(latency_frames, "latency_frames", minimum=1)
    delay = check.positive(loop_delay, "loop_delay")
    if delay < 1.0:
        raise ParameterError(f"loop_delay must be >= 1 frame, got {delay:g}")
    return 1.0 + (q + delay - 1.0) / r


class MultiRateLaw:
    """Any controller stepped once every ``frames_per_step`` frames, on their mean, its command held (module docstring).

    Stepped inline here (:meth:`step` computes the law when its slow frame ends): what a
    simulation or an offline run does. :class:`ttlqg.realtime.Asynchronous` runs the same
    schedule with the law in a worker, so the loop never waits for it.

    Parameters
    ----------
    law : Controller
        The slow law (designed for the slow rate and the slow design delay: :func:`multirate_lqg`).
    frames_per_step : int
        ``r``: fast frames per slow frame, ``>= 1``.
    latency_frames : int
        ``q``: fast frames from a slow frame's last measurement to the frame the command is
        written, ``1 <= q <= r`` (the law must be done before its next slow frame ends).
    name : str, optional
        Label. Default: the law's, with the rate.
    """

    KIND: ClassVar[str] = "multirate"

    def __init__(self, law: Controller, frames_per_step: int, latency_frames: int, *, name: str | None = None):
        if not isinstance(law, Controller):
            raise ParameterError(f"law must be a controller, got {type(law).__name__}")
        r = check.count(frames_per_step, "frames_per_step", minimum=1)
        q = check.count(latency_frames, "latency_frames", minimum=1)
        if q > r:
            raise ParameterError(
                f"latency_frames must be at most frames_per_step={r} (the law must finish before its next slow frame "
                f"ends), got {q}"
            )
        if law.n_inputs != law.n_measurements:
            raise ShapeError(f"law must take and return as many values, got {law.n_measurements} and {law.n_inputs}")
        self.law = law
        self.frames_per_step, self.latency_frames = r, q
        self.apply_phase = (r - 1 + q) % r
        self.name = name or f"{getattr(law, 'name', 'law')} every {r} frames"
        m = law.n_inputs
        self._sum = np.zeros(m)
        self._pending = np.zeros(m)
        self._held = np.zeros(m)
        self._view = self._held.view()
        self._view.setflags(write=False)
        self._count = 0
        self._phase = 0

    @property
    def n_inputs(self) -> int:
        """Commands (the law's)."""
        return self.law.n_inputs

    @property
    def n_measurements(self) -> int:
        """Measurements (the law's)."""
        return self.law.n_measurements

    def reset(self) -> None:
        """The law reset, the sum, pending and held commands zero, phase 0."""
        self.law.reset()
        for buffer in (self._sum, self._pending, self._held):
            buffer[:] = 0.0
        self._count = 0
        self._phase = 0

    def _take(self, y: NDArray | None) -> None:
        """A frame's measurement joins the slow frame's sum (None: a dropped frame, nothing joins)."""
        if y is None:
            return
        try:
            self._sum += y
        except ValueError as error:
            raise ShapeError(f"y must have {self.n_measurements} value(s), got shape {np.shape(y)}") from error
        self._count += 1

    def _end_of_slow_frame(self) -> NDArray | None:
        """The mean of the slow frame's measured frames (None when none was measured); the sum restarts."""
        mean = self._sum / self._count if self._count else None
        self._sum[:] = 0.0
        self._count = 0
        return mean

    def _advance(self, y: NDArray | None) -> NDArray:
        self._take(y)
        if self._phase == self.apply_phase:
            self._held[:] = self._pending
        if self._phase == self.frames_per_step - 1:
            self._pending[:] = law_command(self.law, self._end_of_slow_frame())
        self._phase = (self._phase + 1) % self.frames_per_step
        return self._view

    def step(self, y: NDArray) -> NDArray:
        """The held command after frame ``y``'s measurement (a read-only view, valid until the next call)."""
        return self._advance(y)

    __call__ = step

    def predict(self) -> NDArray:
        """A dropped frame: nothing joins the sum (the slow frame's mean is of its measured frames); the
        schedule goes on, and a slow frame with no measured frame is the law's own ``predict``."""
        return self._advance(None)

    def state_space(self) -> ControllerStateSpace:
        """Not one linear realisation: the controller is periodic (:meth:`phase_state_space`)."""
        raise ParameterError(
            "a multi-rate law is periodic, with one realisation per phase (phase_state_space); its variance is "
            "multirate_variance's"
        )

    def phase_state_space(self, phase: int) -> ControllerStateSpace:
        r"""The realisation at phase ``phase``: state :math:`[\xi, s, \text{pending}, \text{held}]`.

        :math:`\xi` is the law's state (``law.state_space()``). The command written is the held
        one after the phase's update, so ``Dc = 0``: the map from :math:`y_k` to the command
        written at frame ``k`` goes through the next phase at the earliest.
        """
        r = self.frames_per_step
        phase = int(phase) % r
        law = self.law.state_space()
        Ac, Bc, Cc, Dc = law.Ac, law.Bc, law.Cc, law.Dc
        nc, p, m = Ac.shape[0], self.n_measurements, self.n_inputs
        size = nc + p + 2 * m
        xi, acc, pend, held = slice(0, nc), slice(nc, nc + p), slice(nc + p, nc + p + m), slice(nc + p + m, size)
        # The updates of the class docstring, in order, as matrices on [state; y].
        step1 = np.eye(size + p)
        step1[acc, size:] = np.eye(p)  # s += y
        step2 = np.eye(size + p)
        if phase == self.apply_phase:
            step2[held, :] = 0.0
            step2[held, pend] = np.eye(m)  # held = pending
        step3 = np.eye(size + p)
        if phase == r - 1:
            mean = np.zeros((p, size + p))
            mean[:, acc] = np.eye(p) / r
            step3[xi, :] = 0.0
            step3[xi, xi] = Ac
            step3[xi, :] += Bc @ mean
            step3[pend, :] = 0.0
            step3[pend, xi] = Cc
            step3[pend, :] += Dc @ mean
            step3[acc, :] = 0.0  # the sum restarts
        update = (step3 @ step2 @ step1)[:size]
        # The command written is the held one after the update, from [state; y]: through step 2 only,
        # since steps 1 and 3 do not touch it.
        written = (step2 @ step1)[held]
        if np.any(written[:, size:]):  # pragma: no cover - the structure above forbids it
            raise AssertionError("the written command must not depend on this frame's measurement")
        # ControllerStateSpace convention: u_k = Cc z_k + Dc y_k, z_{k+1} = Ac z_k + Bc y_k.
        return ControllerStateSpace(update[:, :size], update[:, size:], written[:, :size], np.zeros((m, p)))

    def __repr__(self) -> str:
        return f"MultiRateLaw({self.law!r}, frames_per_step={self.frames_per_step}, latency={self.latency_frames})"


def law_command(law: Controller, mean: NDArray | None) -> NDArray:
    """The law's command for a slow frame's mean; with no measured frame, its ``predict`` (else a zero measurement)."""
    if mean is not None:
        return law.step(mean)
    predict = getattr(law, "predict", None)
    return predict() if predict is not None else law.step(np.zeros(law.n_measurements))


def multirate_lqg(
    model: DisturbanceModel, loop_delay: float, frames_per_step: int, latency_frames: int | None = None
) -> MultiRateLaw:
    """The LQG for a law stepped every ``frames_per_step`` frames (module docstring), wrapped to run at the loop's rate.

    Parameters
    ----------
    model : DisturbanceModel
        The disturbance model at the loop's rate (exposure sampling: the slow frame is then
        the mean of its frames exactly).
    loop_delay : float
        The loop's own delay, fast frames.
    frames_per_step : int
        ``r``.
    latency_frames : int, optional
        ``q`` (default ``r``: one slow frame of compute).

    Returns
    -------
    MultiRateLaw
        Its ``law`` an :class:`ttlqg.LQG` on ``model.at_rate(fs / r)`` at the slow design delay.
    """
    r = check.count(frames_per_step, "frames_per_step", minimum=1)
    q = r if latency_frames is None else check.count(latency_frames, "latency_frames", minimum=1)
    delay = slow_design_delay(r, q, loop_delay)
    slow = model if r == 1 else _slow_model(model, r)
    law = MultiRateLaw(LQG.from_model(slow, delay, name=f"LQG at {slow.fs:g} Hz"), r, q, name=f"LQG every {r} frames")
    try:  # its loop on the model's own fast plant: refused if it does not hold
        _phase_covariances(_periodic_loop(model.to_statespace(loop_delay), law))
    except UnstableClosedLoopError as error:
        raise UnstableClosedLoopError(
            f"the LQG every {r} frames with a latency of {q} frames does not hold the loop ({error}); a command "
            "landing half-way through a slow frame (design delay with a half frame) makes it marginal: take "
            "another latency"
        ) from None
    return law


def _slow_model(model: DisturbanceModel, r: int) -> DisturbanceModel:
    r"""The model at ``fs / r`` for the mean of ``r`` frames, its noise at least the mean's own (``sigma^2 / r``).

    The mean of ``r`` independent noise draws has variance :math:`\sigma^2 / r` (the
    "photon" law of :meth:`ttlqg.DisturbanceModel.at_rate`); the projection onto the paper's
    form may put that white part into its AR components instead, which would leave the
    slow LQG a noise-free (deadbeat) design: the floor keeps it.
    """
    slow = model.at_rate(model.fs / r, noise="photon")
    axes = tuple(
        replace(axis, noise_sigma=max(axis.noise_sigma, own.noise_sigma / np.sqrt(r)))
        for axis, own in zip(slow.axes, model.axes, strict=True)
    )
    return replace(slow, axes=axes)


@dataclass(frozen=True)
class _PeriodicLoop:
    systems: list[NDArray]
    drives: list[NDArray]
    noise_feeds: list[NDArray]
    C: NDArray
    V: NDArray


def _periodic_loop(plant: StateSpace, controller: MultiRateLaw) -> _PeriodicLoop:
    if not isinstance(controller, MultiRateLaw):
        raise ParameterError(f"controller must be a ttlqg.MultiRateLaw, got {type(controller).__name__}")
    check_loop(plant, controller.law, name="the law")
    A, B, C = plant.A, plant.B, plant.C
    n, p = plant.n_states, plant.n_outputs
    systems, drives, feeds = [], [], []
    for phase in range(controller.frames_per_step):
        r = controller.phase_state_space(phase)
        nc = r.Ac.shape[0]
        systems.append(np.block([[A + B @ r.Dc @ C, B @ r.Cc], [r.Bc @ C, r.Ac]]))
        process = np.vstack([np.eye(n), np.zeros((nc, n))])
        noise = np.vstack([B @ r.Dc, r.Bc])
        drives.append(process @ plant.W @ process.T + noise @ plant.V @ noise.T)
        feeds.append(noise)
    return _PeriodicLoop(systems, drives, feeds, np.hstack([C, np.zeros((p, systems[0].shape[0] - n))]), plant.V)


def _phase_covariances(loop: _PeriodicLoop) -> list[NDArray]:
    r = len(loop.systems)
    monodromy = np.eye(loop.systems[0].shape[0])
    gathered = np.zeros_like(monodromy)
    for A, G in zip(loop.systems, loop.drives, strict=True):
        monodromy = A @ monodromy
        gathered = A @ gathered @ A.T + G
    radius = spectral_radius(monodromy)
    # Within 1e-9 of the circle is a pole on it to rounding (marginal: no stationary variance).
    if radius >= 1.0 - 1e-9:
        raise UnstableClosedLoopError(
            f"the multi-rate loop is unstable or marginal (monodromy spectral radius {radius:.12g})"
        )
    try:
        sigma = scipy.linalg.solve_discrete_lyapunov(monodromy, gathered)
    except np.linalg.LinAlgError as error:
        raise UnstableClosedLoopError(f"the multi-rate loop has no stationary variance ({error})") from None
    covariances = [0.5 * (sigma + sigma.T)]
    for phase in range(r - 1):
        A, G = loop.systems[phase], loop.drives[phase]
        nxt = A @ covariances[-1] @ A.T + G
        covariances.append(0.5 * (nxt + nxt.T))
    return covariances


def multirate_variance(plant: StateSpace, controller: MultiRateLaw, *, include_noise: bool = True) -> NDArray:
    """Each residual's variance on the fast plant, averaged over the phases (module docstring).

    Parameters
    ----------
    plant : StateSpace
        The fast plant, with the loop's own delay (``model.to_statespace(loop_delay)``).
    controller : MultiRateLaw
        The multi-rate law.
    include_noise : bool, optional
        The measured residual's (default) or the true one's.

    Raises
    ------
    UnstableClosedLoopError
        If the periodic loop is unstable.
    """
    loop = _periodic_loop(plant, controller)
    covariances = _phase_covariances(loop)
    variance = np.mean([np.diag(loop.C @ s @ loop.C.T) for s in covariances], axis=0)
    return variance + (np.diag(plant.V) if include_noise else 0.0)


def multirate_standard_error(
    plant: StateSpace, controller: MultiRateLaw, n_samples: int, *, max_lag: int = 200_000
) -> NDArray:
    r"""Standard error of a measured residual's mean square over ``n_samples`` frames of the multi-rate loop.

    For a Gaussian series, :math:`\mathrm{Var}(\frac1N \sum_k y_k^2) = \frac{2}{N^2}\sum_{k,k'}
    \mathrm{Cov}(y_k, y_{k'})^2`; over whole periods this is
    :math:`\frac{2}{N} \frac1r \sum_\phi [R_\phi(0)^2 + 2 \sum_{\ell \ge 1} R_\phi(\ell)^2]`, with
    :math:`R_\phi(\ell)` the covariance between a frame at phase :math:`\phi` and the one
    :math:`\ell` frames later, summed until it has decayed below :math:`10^{-9}` of its start.

    Parameters
    ----------
    plant : StateSpace
        The fast plant, with the loop's own delay.
    controller : MultiRateLaw
        The multi-rate law.
    n_samples : int
        Frames the mean square is taken over.
    max_lag : int, optional
        Longest lag summed, frames. Default 200000.

    Returns
    -------
    ndarray, shape (n_outputs,)
        Units squared.
    """
    n = check.frame_count(n_samples, "n_samples", minimum=1)
    loop = _periodic_loop(plant, controller)
    covariances = _phase_covariances(loop)
    r = len(loop.systems)
    total = np.zeros(loop.C.shape[0])
    for phase in range(r):
        sigma = covariances[phase]
        zero = np.diag(loop.C @ sigma @ loop.C.T) + np.diag(loop.V)
        sums = zero**2
        A = loop.systems[phase]
        cross = A @ sigma @ loop.C.T + loop.noise_feeds[phase] @ loop.V  # E[z_{k+1} y_k^T]
        for lag in range(1, max_lag + 1):
            lagged = np.diag(loop.C @ cross)
            sums += 2.0 * lagged**2
            if np.all(np.abs(lagged) <= 1e-9 * zero):
                break
            cross = loop.systems[(phase + lag) % r] @ cross
        total += sums
    return np.sqrt(2.0 * total / r / n)
