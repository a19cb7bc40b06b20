r"""Linear state-space models of tip/tilt disturbances and of the loop around them.

The model of the paper (section 2.2) is

.. math::

    x_{k+1} = A x_k + B u_k + w_k, \qquad y_k = C x_k + D u_k + v_k,

with :math:`w_k \sim \mathcal N(0, W)` and :math:`v_k \sim \mathcal N(0, V)`.

Timing convention (held by every module of ttlqg)
--------------------------------------------------
A loop is closed on a *strictly proper* plant (``D = 0``). At frame ``k`` the sensor
reads :math:`y_k = C x_k + v_k`, the controller returns :math:`u_k` computed from
:math:`y_k`, and the state moves to :math:`x_{k+1} = A x_k + B u_k + w_k`.

A *disturbance model* built from components (:func:`disturbance_model`) has ``B = 0``
and ``D = I``: it says :math:`y_k = C x_k + u_{k-d} + v_k`, the disturbance plus the
corrector position. :meth:`StateSpace.with_delay` turns it into a strictly proper plant
by adding the last ``d`` commands to the state; ``d`` is the number of frames between
the measurement a command is computed from and the first measurement it affects
(SEAL's loop, which applies the command within the frame it was measured in, has
``d = 1``). The undelayed model (``d = 0``) is valid for controller *design* but closing
a loop on it raises :class:`~ttlqg.errors.NotCausalError`.

Units: states, outputs and commands are in the measurement's units (for example
arcsec or DM units); covariances are in those units squared; ``fs`` is in Hz.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from . import _validation as check
from .errors import ParameterError, ShapeError

__all__ = [
    "StateSpace",
    "split_delay",
    "ar_component",
    "block_diagonal",
    "disturbance_model",
    "parallel",
    "vibration_coefficients",
    "vibration_component",
    "covariance_factor",
    "MAX_DESIGN_DELAY",
]

logger = logging.getLogger(__name__)

MAX_DESIGN_DELAY = 100
"""Largest loop delay (frames) ttlqg designs for: the design model gains two states per
frame of delay, and 100 frames (0.1 s at 1 kHz) is beyond any AO loop."""


def covariance_factor(covariance: NDArray, *, drop_null: bool = True) -> NDArray:
    """A factor ``G`` with ``G G^T = covariance`` (eigen-decomposition: singular covariances too).

    Parameters
    ----------
    covariance : ndarray, shape (n, n)
        Symmetric positive semi-definite.
    drop_null : bool, optional
        Drop the directions with no variance (below 1e-14 of the largest), so ``G`` is
        ``(n, rank)``: what a spectrum needs. False keeps all ``n`` columns (negative
        rounding clipped to zero), so that a simulation draws the same number of normals
        whatever the rank. Default True.

    Returns
    -------
    ndarray, shape (n, rank) or (n, n)
    """
    if not drop_null:
        values, vectors = np.linalg.eigh(covariance)
        return vectors * np.sqrt(np.clip(values, 0.0, None))
    if covariance.size == 0:
        return np.zeros((covariance.shape[0], 0))
    values, vectors = np.linalg.eigh(0.5 * (covariance + covariance.T))
    keep = values > 1e-14 * max(values.max(initial=0.0), np.finfo(float).tiny)
    return vectors[:, keep] * np.sqrt(values[keep])


def split_delay(delay: float) -> tuple[int, float]:
    """Whole frames and fraction of a delay: ``d = floor(delay)`` and ``alpha = delay - d``.

    Within 1e-9 of a whole number the delay counts as whole (``alpha = 0``), so a delay
    computed as ``1.0000000000002`` does not add a command state for nothing.

    Parameters
    ----------
    delay : float
        A loop delay in frames, whole or fractional, >= 0.
    """
    d = int(np.floor(delay + 1e-9))
    alpha = delay - d
    return d, (alpha if alpha > 1e-9 else 0.0)


@dataclass(frozen=True, eq=False)
class StateSpace:
    """An immutable, validated linear Gaussian state-space model.

    Parameters
    ----------
    A : array_like, shape (n, n)
        State transition matrix.
    B : array_like, shape (n, m)
        Command-to-state matrix.
    C : array_like, shape (p, n)
        State-to-measurement matrix.
    D : array_like, shape (p, m)
        Command-to-measurement (feedthrough) matrix.
    W : array_like, shape (n, n)
        Process noise covariance, symmetric positive semi-definite (units squared).
    V : array_like, shape (p, p)
        Measurement noise covariance, symmetric positive semi-definite (units squared).
    fs : float, optional
        Sampling frequency in Hz, used by spectral functions when given.
    delay : float, optional
        Frames of delay already added by :meth:`with_delay` (for information; the
        matrices carry the delay; fractional when a command lands mid-frame). Default 0.
    n_disturbance_states : int, optional
        How many leading states are disturbance states (the rest are stored commands
        added by :meth:`with_delay`). Defaults to all states.

    Raises
    ------
    ShapeError
        If a matrix has the wrong shape, e.g. ``"C must have shape (2, 8), got (8, 2)"``.
    NonFiniteError
        If a matrix holds NaN or infinite values.
    ParameterError
        If ``W`` or ``V`` is not symmetric positive semi-definite, or ``fs <= 0``.
    """

    A: NDArray
    B: NDArray
    C: NDArray
    D: NDArray
    W: NDArray
    V: NDArray
    fs: float | None = None
    delay: float = 0
    n_disturbance_states: int | None = field(default=None)

    def __post_init__(self) -> None:
        A = check.as_matrix(self.A, "A", (None, None))
        n = A.shape[0]
        if A.shape[1] != n:
            raise ShapeError(f"A must be square, got shape {A.shape}")
        V = check.as_matrix(self.V, "V", (None, None))
        p = V.shape[0]
        if V.shape[1] != p:
            raise ShapeError(f"V must be square, got shape {V.shape}")
        B = check.as_matrix(self.B, "B", (n, None))
        m = B.shape[1]
        C = check.as_matrix(self.C, "C", (p, n))
        D = check.as_matrix(self.D, "D", (p, m))
        W = check.check_covariance(check.as_matrix(self.W, "W", (n, n)), "W")
        V = check.check_covariance(V, "V")
        fs = None if self.fs is None else check.positive(self.fs, "fs")
        delay = check.positive(self.delay, "delay", allow_zero=True)
        delay = int(delay) if float(delay).is_integer() else delay
        n_dist = (
            n
            if self.n_disturbance_states is None
            else check.frame_count(self.n_disturbance_states, "n_disturbance_states")
        )
        if n_dist > n:
            raise ParameterError(f"n_disturbance_states must be <= n_states={n}, got {n_dist}")
        for name, value in zip("ABCDWV", (A, B, C, D, W, V), strict=True):
            object.__setattr__(self, name, check.freeze(value))
        object.__setattr__(self, "fs", fs)
        object.__setattr__(self, "delay", delay)
        object.__setattr__(self, "n_disturbance_states", n_dist)

    @property
    def n_states(self) -> int:
        """Number of states ``n``."""
        return self.A.shape[0]

    @property
    def n_inputs(self) -> int:
        """Number of commands ``m``."""
        return self.B.shape[1]

    @property
    def n_outputs(self) -> int:
        """Number of measurements ``p``."""
        return self.C.shape[0]

    @property
    def is_strictly_proper(self) -> bool:
        """True when ``D = 0``, the condition for closing a loop on this model."""
        return not np.any(self.D)

    def with_delay(self, delay: float) -> StateSpace:
        r"""Return the model with ``delay`` frames of loop delay added to its state.

        For an integer delay ``d`` the new state is :math:`x' = [x_k, u_{k-1}, \dots,
        u_{k-d}]` (paper, section 2.3) and the model becomes

        .. math::

            x_{k+1} = A x_k + B u_{k-d} + w_k, \qquad y_k = C x_k + D u_{k-d} + v_k,

        that is ``A' = [[A, 0, ..., B], [0, 0, ...], [0, I, 0, ...], ...]``,
        ``B' = [0, I, 0, ...]^T``, ``C' = [C, 0, ..., D]``, ``D' = 0``,
        ``W' = diag(W, 0)``, ``V' = V``.

        A fractional delay ``d + alpha`` (``0 < alpha < 1``) is the blend of its two
        neighbours, :math:`(1 - \alpha) u_{k-d} + \alpha u_{k-d-1}` in place of
        :math:`u_{k-d}`: what a sensor sees when a command lands ``alpha`` of the way into
        an exposure, or when a mirror is still settling (one more command state).

        Parameters
        ----------
        delay : float
            Delay ``>= 0`` in frames; ``0`` returns this model unchanged.

        Returns
        -------
        StateSpace
            The augmented model, with ``n_states + n_inputs * ceil(delay)`` states.
        """
        total = check.positive(delay, "delay", allow_zero=True)
        if total > 1000:
            raise ParameterError(f"delay must be at most 1000 frames, got {total:g}")
        d, alpha = split_delay(total)
        if d == 0 and alpha == 0.0:
            return self
        if d == 0:
            raise ParameterError(
                f"delay must be 0 or >= 1 frame, got {total:g}: a command cannot act on the measurement "
                "it is computed from"
            )
        slots = d + (1 if alpha else 0)
        n, m, p = self.n_states, self.n_inputs, self.n_outputs
        size = n + m * slots
        A = np.zeros((size, size))
        A[:n, :n] = self.A
        for i in range(1, slots):  # shift register: u_{k-i} moves to the slot of u_{k-i-1}
            A[n + i * m : n + (i + 1) * m, n + (i - 1) * m : n + i * m] = np.eye(m)
        B = np.zeros((size, m))
        B[n : n + m] = np.eye(m)
        C = np.zeros((p, size))
        C[:, :n] = self.C
        # u_{k-d} sits in slot d - 1, u_{k-d-1} in slot d.
        for slot, weight in ((d - 1, 1.0 - alpha), (d, alpha)):
            if weight:
                A[:n, n + slot * m : n + (slot + 1) * m] = weight * self.B
                C[:, n + slot * m : n + (slot + 1) * m] = weight * self.D
        W = np.zeros((size, size))
        W[:n, :n] = self.W
        return StateSpace(
            A,
            B,
            C,
            np.zeros((p, m)),
            W,
            self.V,
            fs=self.fs,
            delay=self.delay + total,
            n_disturbance_states=self.n_disturbance_states,
        )

    def stationary_covariance(self) -> NDArray:
        r"""Covariance of the state when driven by ``w`` alone (``u = 0``).

        Solves :math:`\Sigma = A \Sigma A^T + W`.

        Raises
        ------
        ParameterError
            If ``A`` has an eigenvalue on or outside the unit circle.
        """
        radius = spectral_radius(self.A)
        if radius >= 1.0:
            raise ParameterError(f"A must be stable (spectral radius < 1) for a stationary state, got {radius:.12g}")
        sigma = scipy.linalg.solve_discrete_lyapunov(self.A, self.W)
        return 0.5 * (sigma + sigma.T)

    def output_variance(self) -> NDArray:
        """Variance of each output with ``u = 0``, noise included: ``diag(C Σ C^T + V)``."""
        return np.diag(self.C @ self.stationary_covariance() @ self.C.T + self.V).copy()

    def to_python_control(self) -> Any:
        """Return the model as a ``control.StateSpace`` (requires python-control).

        The sampling time is ``1 / fs`` when ``fs`` is known, else ``True`` (discrete,
        unspecified). The noise covariances are not part of that object.
        """
        try:
            import control
        except ImportError as error:  # pragma: no cover - depends on the environment
            raise ImportError("to_python_control needs python-control: pip install control") from error
        dt = True if self.fs is None else 1.0 / self.fs
        return control.ss(self.A, self.B, self.C, self.D, dt)

    def __repr__(self) -> str:
        fs = "" if self.fs is None else f", fs={self.fs:g}"
        return (
            f"StateSpace(n_states={self.n_states}, n_inputs={self.n_inputs}, "
            f"n_outputs={self.n_outputs}, delay={self.delay}{fs})"
        )


def spectral_radius(matrix: NDArray) -> float:
    """Largest eigenvalue modulus of a square matrix (0 for an empty one)."""
    if matrix.size == 0:
        return 0.0
    return float(np.abs(np.linalg.eigvals(matrix)).max())


def ar_component(coefficients: ArrayLike, sigma: float, *, require_stationary: bool = True) -> StateSpace:
    r"""A single-output autoregressive component of order ``p``.

    .. math::

        x_k = \sum_{j=1}^{p} a_j x_{k-j} + \epsilon_k, \qquad \epsilon_k \sim \mathcal N(0, \sigma^2),

    with state :math:`[x_k, \dots, x_{k-p+1}]`, companion ``A`` (first row the
    coefficients, ones below the diagonal), ``B = 0``, ``C = [1, 0, ...]``, ``D = 0``,
    ``W = diag(sigma^2, 0, ...)``, ``V = 0``.

    Parameters
    ----------
    coefficients : array_like, shape (p,)
        ``a_1 ... a_p`` (lag numbering starts at 1; note the plus signs above).
    sigma : float
        Standard deviation of the driving noise, in measurement units, ``>= 0``.
    require_stationary : bool, optional
        Raise unless every root lies strictly inside the unit circle (default). Set to
        False for a random walk or other non-stationary process.

    Returns
    -------
    StateSpace
        With ``p`` states, one input and one output.
    """
    a = check.as_finite(coefficients, "coefficients")
    if a.ndim != 1 or a.size < 1:
        raise ShapeError(f"coefficients must be a 1-D array of length p >= 1, got shape {a.shape}")
    sigma = check.positive(sigma, "sigma", allow_zero=True)
    p = a.size
    A = np.zeros((p, p))
    A[0] = a
    A[1:, :-1] = np.eye(p - 1)
    if require_stationary and spectral_radius(A) >= 1.0:
        raise ParameterError(
            f"coefficients={a.tolist()} give a non-stationary AR process (largest root modulus "
            f"{spectral_radius(A):.6g} >= 1); pass require_stationary=False if that is intended"
        )
    W = np.zeros((p, p))
    W[0, 0] = sigma**2
    C = np.zeros((1, p))
    C[0, 0] = 1.0
    return StateSpace(A, np.zeros((p, 1)), C, np.zeros((1, 1)), W, np.zeros((1, 1)))


def _reflection_to_ar(reflection: NDArray) -> NDArray:
    """Levinson step-up: reflection coefficients in (-1, 1) to stationary AR coefficients."""
    a = np.zeros(0)
    for kappa in reflection:
        a = np.concatenate([a - kappa * a[::-1], [kappa]])
    return a


def _ar_to_reflection(coefficients: NDArray) -> NDArray:
    """Levinson step-down (inverse of :func:`_reflection_to_ar`)."""
    a = np.array(coefficients, dtype=float)
    reflection = np.zeros(a.size)
    for m in range(a.size, 0, -1):
        kappa = a[-1]
        reflection[m - 1] = kappa
        if m > 1:
            a = (a[:-1] + kappa * a[:-1][::-1]) / (1 - kappa**2)
    return reflection


def vibration_coefficients(frequency: float, damping: float, fs: float) -> tuple[float, float]:
    r"""AR(2) coefficients of a damped oscillator sampled at ``fs`` (paper, section 2.2).

    .. math::

        a_1 = 2 e^{-2\pi k f / f_s} \cos\!\left(2\pi \sqrt{1-k^2}\, f/f_s\right), \qquad
        a_2 = -e^{-4\pi k f / f_s}.

    Parameters
    ----------
    frequency : float
        Natural frequency ``f`` in Hz, ``0 < f < fs / 2``.
    damping : float
        Damping ratio ``k``, ``0 < k < 1``.
    fs : float
        Sampling frequency in Hz.

    Returns
    -------
    tuple of float
        ``(a1, a2)``.
    """
    return _vibration_ar2(*_check_vibration(frequency, damping, fs))


def _check_vibration(frequency: float, damping: float, fs: float) -> tuple[float, float, float]:
    """``(frequency, damping, fs)`` as floats, or the error naming the first out of range.

    A vibration is a line below the Nyquist frequency with a damping ratio in (0, 1): what
    :func:`vibration_coefficients` and
    :func:`ttlqg.identification.spectrum.expected_welch_vibration` accept, the two that
    share these checks.
    """
    fs = check.positive(fs, "fs")
    frequency = check.positive(frequency, "frequency")
    damping = check.positive(damping, "damping")
    if frequency >= fs / 2:
        raise ParameterError(f"frequency must be below the Nyquist frequency fs/2={fs / 2:g} Hz, got {frequency:g}")
    if damping >= 1:
        raise ParameterError(f"damping must be < 1 (an underdamped oscillator), got {damping:g}")
    return frequency, damping, fs


def _vibration_ar2(frequency: float, damping: float, fs: float) -> tuple[float, float]:
    """:func:`vibration_coefficients` unchecked, for fits whose bounds keep the parameters valid."""
    x = 2 * math.pi * frequency / fs
    return 2 * math.exp(-damping * x) * math.cos(math.sqrt(1 - damping**2) * x), -math.exp(-2 * damping * x)


def vibration_component(frequency: float, damping: float, sigma: float, fs: float) -> StateSpace:
    """A vibration: the AR(2) component of a damped oscillator (:func:`vibration_coefficients`).

    Parameters
    ----------
    frequency : float
        Natural frequency in Hz, ``0 < frequency < fs / 2``.
    damping : float
        Damping ratio, ``0 < damping < 1``.
    sigma : float
        Standard deviation of the driving noise, in measurement units, ``>= 0``.
    fs : float
        Sampling frequency in Hz.

    Returns
    -------
    StateSpace
        Two states, one input, one output, with ``fs`` set.
    """
    a1, a2 = vibration_coefficients(frequency, damping, fs)
    component = ar_component([a1, a2], sigma)
    return _replace_fs(component, check.positive(fs, "fs"))


def parallel(*components: StateSpace) -> StateSpace:
    """Sum the outputs of components sharing the same inputs (paper's composition).

    ``A`` and ``W`` are block-diagonal, ``B`` is stacked vertically, ``C`` is
    concatenated horizontally, ``D`` and ``V`` are summed.

    Parameters
    ----------
    *components : StateSpace
        At least one model; all must have the same numbers of inputs and outputs.

    Returns
    -------
    StateSpace
        The composite model.
    """
    if not components:
        raise ParameterError("parallel needs at least one component, got none")
    first = components[0]
    for index, component in enumerate(components):
        if (component.n_inputs, component.n_outputs) != (first.n_inputs, first.n_outputs):
            raise ShapeError(
                f"components[{index}] must have {first.n_inputs} input(s) and {first.n_outputs} output(s) "
                f"like components[0], got {component.n_inputs} and {component.n_outputs}"
            )
    return StateSpace(
        scipy.linalg.block_diag(*(c.A for c in components)),
        np.vstack([c.B for c in components]),
        np.hstack([c.C for c in components]),
        sum(c.D for c in components),
        scipy.linalg.block_diag(*(c.W for c in components)),
        sum(c.V for c in components),
        fs=_common_fs(components),
    )


def block_diagonal(*systems: StateSpace) -> StateSpace:
    """Place independent systems side by side: every matrix block-diagonal.

    Used to join the tip and tilt axes into one two-output model.

    Parameters
    ----------
    *systems : StateSpace
        At least one model.

    Returns
    -------
    StateSpace
        Inputs, outputs and states of the systems, in order.
    """
    if not systems:
        raise ParameterError("block_diagonal needs at least one system, got none")
    return StateSpace(
        *(scipy.linalg.block_diag(*(getattr(s, name) for s in systems)) for name in "ABCDWV"),
        fs=_common_fs(systems),
    )


def disturbance_model(
    axes: Sequence[Sequence[StateSpace]],
    noise_sigma: ArrayLike,
    *,
    fs: float | None = None,
) -> StateSpace:
    """Build the multi-axis disturbance model of the paper in one call.

    Each axis is the :func:`parallel` sum of its components; the axes are joined by
    :func:`block_diagonal`; then ``B = 0``, ``D = I`` (the corrector adds to the
    measurement) and ``V = diag(noise_sigma**2)``.

    Parameters
    ----------
    axes : sequence of sequence of StateSpace
        For each axis (tip, tilt, ...) its single-output components, e.g.
        ``[[ar_component(...), vibration_component(...)], [ar_component(...)]]``.
    noise_sigma : array_like, shape (n_axes,)
        Measurement noise standard deviation per axis, in measurement units, ``>= 0``.
    fs : float, optional
        Sampling frequency in Hz; defaults to the components' common ``fs``.

    Returns
    -------
    StateSpace
        Undelayed disturbance model (``delay = 0``); close a loop on
        ``model.with_delay(d)``.
    """
    if len(axes) == 0:
        raise ParameterError("axes must hold at least one axis, got none")
    joined = []
    for index, components in enumerate(axes):
        if len(components) == 0:
            raise ParameterError(f"axes[{index}] must hold at least one component, got none")
        for component in components:
            if component.n_outputs != 1 or component.n_inputs != 1:
                raise ShapeError(
                    f"components of axes[{index}] must have one input and one output, "
                    f"got {component.n_inputs} and {component.n_outputs}"
                )
        joined.append(parallel(*components))
    sigma = check.as_finite(noise_sigma, "noise_sigma").reshape(-1)
    if sigma.size != len(axes):
        raise ShapeError(f"noise_sigma must have shape ({len(axes)},), got {np.shape(noise_sigma)}")
    if np.any(sigma < 0):
        raise ParameterError(f"noise_sigma must be >= 0, got {sigma.tolist()}")
    stacked = block_diagonal(*joined)
    if fs is not None:
        fs = check.positive(fs, "fs")
        if stacked.fs is not None and not np.isclose(stacked.fs, fs):
            # A component's coefficients are per sample of its own rate: at another rate its
            # lines move (a 30 Hz line made at 100 Hz sits at 300 Hz at 1 kHz).
            raise ParameterError(
                f"the components were made for fs={stacked.fs:g} Hz, the model is asked for fs={fs:g} Hz: "
                "make them at the model's rate (their fs= argument)"
            )
    fs = stacked.fs if fs is None else fs
    return StateSpace(
        stacked.A,
        np.zeros_like(stacked.B),
        stacked.C,
        np.eye(len(axes)),
        stacked.W,
        np.diag(sigma**2),
        fs=fs,
    )


def _common_fs(models: Sequence[StateSpace]) -> float | None:
    rates = {m.fs for m in models if m.fs is not None}
    if len(rates) > 1:
        raise ParameterError(f"components must share one sampling frequency fs, got {sorted(rates)} Hz")
    return rates.pop() if rates else None


def _replace_fs(model: StateSpace, fs: float) -> StateSpace:
    return StateSpace(model.A, model.B, model.C, model.D, model.W, model.V, fs=fs)
