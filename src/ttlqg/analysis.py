r"""Predicted performance of a closed loop, computed from the models alone.

Closing a controller :math:`(A_c, B_c, C_c, D_c)` (see :mod:`ttlqg.controllers`)
around a strictly proper plant, with :math:`y_k = C x_k + v_k`,
:math:`u_k = C_c \xi_k + D_c y_k`, gives the closed-loop system

.. math::

    \begin{bmatrix} x_{k+1} \\ \xi_{k+1} \end{bmatrix} =
    \underbrace{\begin{bmatrix} A + B D_c C & B C_c \\ B_c C & A_c \end{bmatrix}}_{A_{cl}}
    \begin{bmatrix} x_k \\ \xi_k \end{bmatrix}
    + \begin{bmatrix} I \\ 0 \end{bmatrix} w_k
    + \begin{bmatrix} B D_c \\ B_c \end{bmatrix} v_k,
    \qquad y_k = [C \;\; 0] \begin{bmatrix} x_k \\ \xi_k \end{bmatrix} + v_k.

The steady-state covariance solves a discrete Lyapunov equation; since :math:`v_k`
enters the state only at :math:`k+1`, the residual variance is
:math:`\mathrm{diag}(C_{cl} \Sigma C_{cl}^T + V)`.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.integrate
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from . import _validation as check
from .controllers import Controller, Integrator
from .errors import NotCausalError, ParameterError, ShapeError, UnstableClosedLoopError
from .models import StateSpace, spectral_radius, split_delay
from .prediction import fit_ar_predictor
from .spectra import _sampling_frequency, noise_driven_psd, statespace_psd

if TYPE_CHECKING:
    from .disturbance import DisturbanceModel

__all__ = [
    "ClosedLoop",
    "best_integrator",
    "closed_loop",
    "closed_loop_psd",
    "predicted_variance",
    "variance_standard_error",
    "prediction_floor",
    "rejection_transfer",
    "INTEGRATOR_GAINS",
    "check_controller",
    "continuous_form_agreement",
    "delay_loop_radius",
]

INTEGRATOR_GAINS = np.round(np.arange(0.01, 2.0, 0.01), 2)
"""The integrator gains every scan tries (:func:`best_integrator`, :func:`ttlqg.replay_experiment`)."""


@dataclass(frozen=True)
class ClosedLoop:
    """The closed loop of a plant and a controller as one noise-driven system.

    Attributes
    ----------
    A : ndarray, shape (N, N)
        Closed-loop state matrix :math:`A_{cl}` (plant states first).
    process_feed, noise_feed : ndarray
        How ``w`` (N, n) and ``v`` (N, p) enter the closed-loop state.
    C : ndarray, shape (p, N)
        Residual output matrix (the residual is ``C xi + v``).
    command : tuple of ndarray
        ``(Cu, Du)`` with ``u_k = Cu xi_k + Du v_k``.
    W, V : ndarray
        The plant's noise covariances.
    spectral_radius : float
        Largest closed-loop eigenvalue modulus.
    """

    A: NDArray
    process_feed: NDArray
    noise_feed: NDArray
    C: NDArray
    command: tuple[NDArray, NDArray]
    W: NDArray
    V: NDArray
    spectral_radius: float

    @property
    def is_stable(self) -> bool:
        """True when every closed-loop eigenvalue lies strictly inside the unit circle."""
        return self.spectral_radius < 1.0

    def require_stable(self) -> None:
        """Raise :class:`~ttlqg.errors.UnstableClosedLoopError` unless the loop is stable."""
        if not self.is_stable:
            raise UnstableClosedLoopError(
                f"the closed loop is unstable (spectral radius {self.spectral_radius:.12g} >= 1): "
                "it has no steady-state variance or spectrum"
            )

    def state_covariance(self) -> NDArray:
        """Steady-state covariance of the closed-loop state (raises if unstable or marginally stable)."""
        self.require_stable()
        drive = self.process_feed @ self.W @ self.process_feed.T + self.noise_feed @ self.V @ self.noise_feed.T
        with warnings.catch_warnings():
            # scipy warns when two eigenvalues multiply to 1 (and perturbs them): for a loop
            # that passed the radius test, that is poles on the unit circle to rounding,
            # e.g. an integrator of gain exactly 1 with two frames of delay (z^2 - z + 1).
            warnings.simplefilter("error", RuntimeWarning)
            try:
                sigma = scipy.linalg.solve_discrete_lyapunov(self.A, drive)
            except RuntimeWarning as error:
                raise UnstableClosedLoopError(
                    f"the closed loop is marginally stable (spectral radius {self.spectral_radius:.17g}, poles on "
                    f"the unit circle to rounding): it has no steady-state variance ({error})"
                ) from None
        return 0.5 * (sigma + sigma.T)


def closed_loop(plant: StateSpace, controller: Controller) -> ClosedLoop:
    """Close ``controller`` around ``plant`` (module docstring).

    Parameters
    ----------
    plant : StateSpace
        Strictly proper plant (``D = 0``), e.g. ``model.with_delay(1)``.
    controller : Controller
        Any controller with a :meth:`state_space` realisation.

    Returns
    -------
    ClosedLoop

    Raises
    ------
    NotCausalError
        If the plant has direct feedthrough (an undelayed model).
    ShapeError
        If the controller's sizes do not match the plant's.
    """
    check_loop(plant, controller)
    realisation = controller.state_space()
    Ac, Bc, Cc, Dc = realisation.Ac, realisation.Bc, realisation.Cc, realisation.Dc
    A, B, C = plant.A, plant.B, plant.C
    n, nc, p = plant.n_states, Ac.shape[0], plant.n_outputs
    A_cl = np.block([[A + B @ Dc @ C, B @ Cc], [Bc @ C, Ac]])
    process_feed = np.vstack([np.eye(n), np.zeros((nc, n))])
    noise_feed = np.vstack([B @ Dc, Bc])
    C_cl = np.hstack([C, np.zeros((p, nc))])
    command = (np.hstack([Dc @ C, Cc]), Dc)
    return ClosedLoop(
        A=A_cl,
        process_feed=process_feed,
        noise_feed=noise_feed,
        C=C_cl,
        command=command,
        W=plant.W,
        V=plant.V,
        spectral_radius=spectral_radius(A_cl),
    )


def _require_controller(controller: Any, name: str) -> None:
    """Refuse what is not a :class:`~ttlqg.Controller` (a string, a class), naming it."""
    if not isinstance(controller, Controller):
        raise ParameterError(
            f"{name} must be a controller (step, reset, n_inputs, n_measurements, state_space), "
            f"got {type(controller).__name__}"
        )


def check_loop(plant: StateSpace, controller: Controller, *, name: str = "controller") -> None:
    """Raise unless ``controller`` can be closed around ``plant``.

    Parameters
    ----------
    plant : StateSpace
        The plant.
    controller : Controller
        The controller.
    name : str, optional
        How to call it in the messages.

    Raises
    ------
    ParameterError
        Not a plant, or not a controller.
    NotCausalError
        If ``plant.D != 0``.
    ShapeError
        If the numbers of commands or measurements differ.
    """
    if not isinstance(plant, StateSpace):
        raise ParameterError(f"plant must be a ttlqg.StateSpace, got {type(plant).__name__}")
    _require_controller(controller, name)
    if not plant.is_strictly_proper:
        raise NotCausalError(
            "plant has direct feedthrough D != 0 (an undelayed model): a command computed from y_k "
            "cannot act on y_k; close the loop on plant.with_delay(d) with d >= 1"
        )
    if controller.n_inputs != plant.n_inputs or controller.n_measurements != plant.n_outputs:
        raise ShapeError(
            f"controller {controller.name!r} must take {plant.n_outputs} measurement(s) and return "
            f"{plant.n_inputs} command(s) to match the plant, got {controller.n_measurements} and "
            f"{controller.n_inputs}"
        )


def delay_loop_radius(controller: Controller, delay: float) -> float:
    r"""Spectral radius of a controller's loop around the delay alone: :math:`y_k = ol_k + u_{k-d}`.

    On recorded telemetry (:func:`ttlqg.replay`) and on a real loop the disturbance does
    not depend on the commands, so the loop's stability is the controller's and the
    delay's alone: with the controller :math:`(A_c, B_c, C_c, D_c)` and the history of
    the last ``h`` commands :math:`H_k = [u_{k-1}, \dots, u_{k-h}]`, the correction
    :math:`E H_k = (1 - \alpha) u_{k-d} + \alpha u_{k-d-1}` and

    .. math::

        \begin{bmatrix} \xi_{k+1} \\ H_{k+1} \end{bmatrix} =
        \begin{bmatrix} A_c & B_c E \\ S (C_c) & S (D_c E) + Z \end{bmatrix}
        \begin{bmatrix} \xi_k \\ H_k \end{bmatrix},

    with :math:`S` placing a command in the history's first block and :math:`Z` shifting
    it by one. Below 1 the loop is asymptotically stable.

    Parameters
    ----------
    controller : Controller
        A controller with :meth:`~ttlqg.Controller.state_space`.
    delay : float
        Loop delay in frames, ``>= 1``, whole or fractional.

    Returns
    -------
    float
        The largest eigenvalue modulus of the loop matrix above.
    """
    realisation = controller.state_space()
    Ac, Bc, Cc, Dc = (np.atleast_2d(np.asarray(M, dtype=float)) for M in (realisation.Ac, realisation.Bc,
                                                                          realisation.Cc, realisation.Dc))  # fmt: skip
    d, alpha = split_delay(delay)
    m = controller.n_inputs
    h = d + (1 if alpha else 0)
    n = Ac.shape[0] if Ac.size else 0
    E = np.zeros((m, h * m))
    E[:, (d - 1) * m : d * m] = (1.0 - alpha) * np.eye(m)
    if alpha:
        E[:, d * m : (d + 1) * m] = alpha * np.eye(m)
    size = n + h * m
    loop = np.zeros((size, size))
    if n:
        loop[:n, :n] = Ac
        loop[:n, n:] = Bc.reshape(n, m) @ E
        loop[n : n + m, :n] = Cc.reshape(m, n)
    loop[n : n + m, n:] = Dc.reshape(m, m) @ E
    loop[n + m :, n : size - m] = np.eye((h - 1) * m)
    return float(np.max(np.abs(np.linalg.eigvals(loop)))) if size else 0.0


def check_controller(
    controller: Any, *, n_axes: int, delay: float, name: str = "controller", against: str = "the loop"
) -> None:
    """Refuse a controller that cannot close this loop: not a controller, the wrong axes, another design
    delay, or an unstable loop around the delay.

    The one compatibility check before a controller is replayed (:func:`ttlqg.replay`) or
    run: a file's frame rate and delay are checked against the data by
    :func:`ttlqg.controller_file.check_controller_file`.

    Parameters
    ----------
    controller : Controller
        The controller.
    n_axes : int
        Axes the loop measures and corrects.
    delay : float
        The loop's delay in frames.
    name : str, optional
        How to call it in the messages.
    against : str, optional
        What its axes must match, in the messages (``"open_loop"``).

    Raises
    ------
    ParameterError
        Not a controller, or designed for another delay.
    ShapeError
        Another number of axes.
    UnstableClosedLoopError
        The loop around the delay is unstable (:func:`delay_loop_radius` above 1): every
        sample of the replay would be a number that means nothing.
    """
    _require_controller(controller, name)
    label = f"{name} {getattr(controller, 'name', '?')!r}"
    if controller.n_inputs != n_axes or controller.n_measurements != n_axes:
        raise ShapeError(
            f"{label} must take and return {n_axes} value(s) to match {against}, got "
            f"{controller.n_measurements} and {controller.n_inputs}"
        )
    plant = getattr(controller, "plant", None)  # a model-based controller knows its design delay
    designed = getattr(plant, "delay", None)
    if isinstance(designed, int | float) and not np.isclose(float(designed), float(delay)):
        raise ParameterError(
            f"{label} was designed for a delay of {designed:g} frames and cannot close a loop with "
            f"delay={delay:g}: design it on model.to_statespace(delay={delay:g})"
        )
    radius = delay_loop_radius(controller, delay)
    if radius > 1.0 + 1e-9:
        raise UnstableClosedLoopError(
            f"{label} makes the loop unstable at a delay of {delay:g} frames (spectral radius {radius:.6g} > 1): "
            "its commands would grow without bound; lower its gain"
        )


def predicted_variance(plant: StateSpace, controller: Controller, *, include_noise: bool = True) -> NDArray:
    r"""Steady-state variance of each residual in closed loop.

    Parameters
    ----------
    plant : StateSpace
        Strictly proper plant.
    controller : Controller
        Integrator, LQG, open loop or any linear controller.
    include_noise : bool, optional
        True (default): variance of the measured residual :math:`y_k`, as in
        :func:`ttlqg.simulate`'s ``residuals``; False: of the true residual
        :math:`C x_k` without measurement noise.

    Returns
    -------
    ndarray, shape (n_outputs,)
        Variance in units squared.

    Raises
    ------
    UnstableClosedLoopError
        If the closed loop is unstable.
    """
    loop = closed_loop(plant, controller)
    sigma = loop.state_covariance()
    variance = np.diag(loop.C @ sigma @ loop.C.T).copy()
    if include_noise:
        variance += np.diag(plant.V)
    return variance


def closed_loop_psd(plant: StateSpace, controller: Controller, freqs: ArrayLike, fs: float | None = None) -> NDArray:
    """One-sided PSD of each closed-loop residual ``y_k``.

    Parameters
    ----------
    plant : StateSpace
        Strictly proper plant.
    controller : Controller
        The controller.
    freqs : array_like, shape (n_freqs,)
        Frequencies in Hz.
    fs : float, optional
        Sampling frequency in Hz; defaults to ``plant.fs``.

    Returns
    -------
    ndarray, shape (n_freqs, n_outputs)
        PSD in units squared per Hz; its integral over ``[0, fs/2]`` is
        :func:`predicted_variance`.
    """
    fs = _sampling_frequency(plant, fs)
    loop = closed_loop(plant, controller)
    loop.require_stable()
    drive = loop.process_feed @ loop.W @ loop.process_feed.T
    return noise_driven_psd(loop.A, loop.C, drive, loop.V, freqs, fs, noise_feed=loop.noise_feed)


def variance_standard_error(
    plant: StateSpace, controller: Controller, n_samples: int, *, n_freqs: int = 16385
) -> NDArray:
    r"""Standard error of a residual's mean square measured over ``n_samples`` frames of closed loop.

    For a stationary Gaussian series the mean square of ``N`` samples has variance
    :math:`(2/N) \sum_\tau R(\tau)^2` (large ``N``), and by Parseval
    :math:`\sum_\tau R(\tau)^2 = (f_s/2) \int_0^{f_s/2} S(f)^2 df` for the one-sided
    PSD :math:`S` of :func:`closed_loop_psd`. Lightly damped peaks make it large: a
    narrow peak holds few independent samples however long the run.

    Parameters
    ----------
    plant : StateSpace
        Strictly proper plant, with ``fs``.
    controller : Controller
        The controller.
    n_samples : int
        Frames the mean square is taken over.
    n_freqs : int, optional
        Points of the frequency grid on ``[0, fs/2]`` (fine enough for peaks a few
        hundredths of a hertz wide at the default).

    Returns
    -------
    ndarray, shape (n_outputs,)
        In units squared, like :func:`predicted_variance`.
    """
    n = check.frame_count(n_samples, "n_samples", minimum=1)
    fs = _sampling_frequency(plant, None)
    freqs = np.linspace(0.0, fs / 2, check.count(n_freqs, "n_freqs", minimum=65))
    psd = closed_loop_psd(plant, controller, freqs, fs)
    squared_sum = fs / 2 * scipy.integrate.trapezoid(psd**2, freqs, axis=0)
    return np.sqrt(2.0 * squared_sum / n)


def rejection_transfer(plant: StateSpace, controller: Controller, freqs: ArrayLike, fs: float | None = None) -> NDArray:
    """Analytic rejection transfer function: closed-loop PSD / open-loop PSD per output.

    The open-loop PSD is that of the plant with ``u = 0``, measurement noise included,
    so this is the model counterpart of :func:`ttlqg.empirical_rejection_transfer`. For
    decoupled axes it equals :math:`|1 / (1 - P(z) K(z))|^2`.

    Parameters
    ----------
    plant : StateSpace
        Strictly proper plant.
    controller : Controller
        The controller.
    freqs : array_like, shape (n_freqs,)
        Frequencies in Hz (avoid 0 for a plant with a pole at DC).
    fs : float, optional
        Sampling frequency in Hz; defaults to ``plant.fs``.

    Returns
    -------
    ndarray, shape (n_freqs, n_outputs)
        Power ratio (dimensionless).
    """
    fs = _sampling_frequency(plant, fs)
    return closed_loop_psd(plant, controller, freqs, fs) / statespace_psd(plant, freqs, fs)


def prediction_floor(open_loop: ArrayLike, delay: int, *, order: int = 20) -> NDArray:
    r"""Variance of the best linear ``delay``-step-ahead prediction of an open-loop series.

    With ``y_k = ol_k + u_{k-d}``, a controller choosing ``u_k`` from the past can at
    best cancel the prediction of ``ol_{k+d}`` from ``ol_k, ol_{k-1}, ...``; the error
    variance of that prediction is the floor no linear controller with delay ``d`` can
    beat. It is estimated by least squares of ``ol_{k+d}`` on the last ``order``
    samples of every axis (in-sample, so slightly optimistic for short series): the
    training error of :func:`ttlqg.fit_ar_predictor` at that order.
    :func:`ttlqg.heldout_prediction_floor` scores it on data it was not fitted to.

    Parameters
    ----------
    open_loop : array_like, shape (n_samples,) or (n_samples, n_axes)
        Open-loop measurements (noise included), in units.
    delay : int
        Loop delay ``d >= 1`` in frames.
    order : int, optional
        Number of past samples per axis used by the predictor. Default 20.

    Returns
    -------
    ndarray, shape (n_axes,)
        Prediction error variance in units squared.
    """
    # The in-sample error of the least-squares AR predictor: one implementation, prediction's.
    order = check.count(order, "order", minimum=1)
    data = check.as_series(open_loop, "open_loop", min_length=1)
    try:
        return fit_ar_predictor(data, delay, order=order).training_variance
    except ShapeError as error:  # the same check, said of this function's argument
        raise ShapeError(str(error).replace("train must", "open_loop must", 1)) from error


def best_integrator(
    plant: StateSpace,
    gains: ArrayLike | None = None,
    *,
    leak: float = 1.0,
    per_axis: bool = False,
    gain_margin: float = 1.0,
) -> tuple[Integrator, NDArray]:
    """The integrator whose predicted total residual variance is lowest over a gain grid.

    Parameters
    ----------
    plant : StateSpace
        Strictly proper plant.
    gains : array_like, optional
        Candidate gains (same on every axis). Default :data:`INTEGRATOR_GAINS`; unstable ones are skipped.
    leak : float, optional
        Leak of every candidate. Default 1.
    per_axis : bool, optional
        Choose each axis's gain for that axis's variance (valid when the plant's axes
        are decoupled, as a disturbance model's are). Default: one gain for all axes.
    gain_margin : float, optional
        Keep only gains up to the largest stable one on the grid divided by this factor
        (2 is the usual 6 dB margin that keeps an integrator robust to model errors).
        Default 1: no margin, the lowest predicted variance whatever the gain.

    Returns
    -------
    integrator : Integrator
        The best candidate.
    variance : ndarray, shape (n_outputs,)
        Its predicted residual variance.

    Raises
    ------
    UnstableClosedLoopError
        If no candidate gives a stable loop.
    """
    grid = INTEGRATOR_GAINS if gains is None else check.as_finite(gains, "gains").reshape(-1)
    margin = check.positive(gain_margin, "gain_margin")
    if margin < 1.0:
        raise ParameterError(f"gain_margin must be >= 1, got {margin}")
    table = []  # (gain, predicted variance) of every stable candidate
    for gain in grid:
        candidate = Integrator(float(gain), leak, n_inputs=plant.n_inputs)
        try:
            table.append((float(gain), predicted_variance(plant, candidate)))
        except UnstableClosedLoopError:
            continue
    if not table:
        raise UnstableClosedLoopError(f"no gain in gains={grid.tolist()} gives a stable loop")
    if margin > 1.0:
        limit = max(gain for gain, _ in table) / margin
        table = [(gain, variance) for gain, variance in table if gain <= limit + 1e-12]
        if not table:
            raise UnstableClosedLoopError(f"no stable gain on the grid is below the margin limit {limit:g}")
    gain, variance = table[int(np.argmin([variance.sum() for _, variance in table]))]
    if not per_axis:
        return Integrator(gain, leak, n_inputs=plant.n_inputs), variance
    variances = np.array([variance for _, variance in table])
    gains = np.array([gain for gain, _ in table])[np.argmin(variances, axis=0)]
    chosen = Integrator(gains, leak)
    return chosen, predicted_variance(plant, chosen)


def continuous_form_agreement(model: DisturbanceModel, n_lags: int = 200) -> dict[str, Any]:
    """How a model's discrete and continuous-time forms (:mod:`ttlqg.continuous`) agree at its own rate.

    Parameters
    ----------
    model : DisturbanceModel
        The discrete model.
    n_lags : int, optional
        Lags of the autocovariances compared. Default 200.

    Returns
    -------
    dict
        ``available`` (False with a ``reason`` where the model has no continuous form);
        ``exact``; per model axis ``autocovariance_error`` (the largest difference, lags
        ``0 .. n_lags - 1``, of the continuous form's discretisation at ``1 / fs`` from the
        discrete model's, relative to its variance) and ``components`` (kind, exact,
        mismatch); ``lqg_variance_ratio``: the LQG designed on the discretised continuous
        form over the LQG designed on the model, both on the model at delay 1.
    """
    from dataclasses import replace

    from .continuous import ContinuousModel
    from .controllers import LQG

    try:
        continuous = model.continuous()
    except ParameterError as error:
        return {"available": False, "reason": str(error)}
    own = replace(model, mixing=None)
    discrete = _state_space_autocovariance(own.to_statespace(), n_lags)
    unmixed = ContinuousModel(continuous.axes, continuous.fs, continuous.sampling, None, model.units, own)
    discretised = unmixed.discretise(1.0 / model.fs)
    again = _state_space_autocovariance(discretised, n_lags)
    errors = (np.max(np.abs(again - discrete), axis=0) / discrete[0]).tolist()
    plant = own.to_statespace(1)
    ratio = (
        predicted_variance(plant, LQG(discretised.with_delay(1))).sum() / predicted_variance(plant, LQG(plant)).sum()
    )
    return {
        "available": True,
        "exact": continuous.exact,
        "sampling": continuous.sampling,
        "axes": [
            {
                "name": axis.name,
                "autocovariance_error": error,
                "components": [{"kind": c.kind, "exact": c.exact, "mismatch": c.mismatch} for c in axis.components],
            }
            for axis, error in zip(continuous.axes, errors, strict=True)
        ],
        "lqg_variance_ratio": float(ratio),
    }


def _state_space_autocovariance(plant: StateSpace, n_lags: int) -> NDArray:
    """Autocovariance of each output of an undelayed disturbance model, noise in lag 0."""
    P = plant.stationary_covariance()
    out = np.zeros((n_lags, plant.n_outputs))
    moved = P
    for k in range(n_lags):
        out[k] = np.diag(plant.C @ moved @ plant.C.T)
        moved = plant.A @ moved
    out[0] += np.diag(plant.V)
    return out
