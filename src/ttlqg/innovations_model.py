r"""The innovations form of one axis, and the residual that joins a model in it.

An axis of a :class:`~ttlqg.DisturbanceModel` (a sum of AR components, see
:func:`ttlqg.ar_component`, plus white measurement noise) has a steady-state Kalman
predictor. Read the other way round, the measured series is what that predictor's own
white innovations :math:`\varepsilon_k` (variance ``s``) generate, the **innovations form**

.. math::

    z_{k+1} = A z_k + K \varepsilon_k, \qquad y_k = C z_k + \varepsilon_k,

with ``A`` and ``C`` those of the components, :math:`K = A P C^T / s` and ``P`` the
solution of the filter Riccati equation (:func:`filter_riccati`). It has the spectrum
and the predictions of the components plus noise, and it is the form a **residual**
joins a model in: an AR model of what the components leave in their innovations,

.. math::

    \varepsilon_k = \sum_{j=1}^{p} b_j \varepsilon_{k-j} + e_k, \qquad e_k \sim \mathcal N(0, \sigma_r^2),

(:class:`ttlqg.Residual`). It cascades into one innovations form of order ``n + p``,
driven by ``e`` (:meth:`InnovationsForm.with_residual`): the physics (the lines, the
atmosphere) stays in the first ``n`` states, and the residual describes what a crowded
spectrum has beyond them (lines closer than a Welch bin, mains harmonics the components
missed, a coloured floor).

As a component of the paper's state space (:meth:`InnovationsForm.component`) the
innovation is one more state, :math:`[z_k; e_k]` with ``W = diag(0, sigma^2)`` and no
measurement noise. The filter Riccati solution of that model is ``W`` itself, in closed
form (a Kalman filter recovers an innovations model's innovation exactly, once it is
minimum phase), which is why :class:`ttlqg.LQG` verifies that candidate first rather
than solving a Riccati equation of hundreds of ill-conditioned states
(:func:`ttlqg.solve_dare`'s ``candidate``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from . import _validation as check
from .errors import ParameterError
from .models import StateSpace, spectral_radius
from .riccati import dare_residual, solve_dare

__all__ = ["InnovationsForm", "innovations_form", "filter_riccati", "RELATIVE_NOISE_FLOOR", "FILTER_RTOL"]

RELATIVE_NOISE_FLOOR = 1e-12
"""A noiseless axis gets this share of its process variance as measurement noise, so that its
innovation variance ``s`` stays positive (the predictor of a noiseless AR process is its own recursion)."""

FILTER_RTOL = 1e-10
"""Largest relative residual of the filter Riccati equation :func:`innovations_form` accepts from the
doubling before it asks :func:`ttlqg.solve_dare` (the model's spectrum and its innovations form
then agree to about this)."""


def filter_riccati(A: NDArray, C: NDArray, W: NDArray, v: float, *, polish: bool = True) -> NDArray:
    """Stabilising solution of the filter DARE :math:`P = A P A^T - A P C^T (C P C^T + v)^{-1} C P A^T + W`.

    Structure-preserving doubling (Chu, Fan and Lin 2005) on the dual control
    equation: quadratic convergence, a few dozen small products, no Schur
    decomposition; checked against :func:`ttlqg.solve_dare` in the tests. On a nearly
    noiseless axis (``v`` at :data:`RELATIVE_NOISE_FLOOR`, where ``C C^T / v`` is huge) the
    doubling loses digits (relative residuals of 1e-5 to 3e-4 on the crowded generator),
    so its answer is polished by Newton's method (Hewer's iteration: one Lyapunov
    equation a step, 1e-15 within three) until the residual is at most
    :data:`FILTER_RTOL`, and handed to :func:`ttlqg.solve_dare` if it is not.

    Parameters
    ----------
    A : ndarray, shape (n, n)
        State matrix.
    C : ndarray, shape (n,)
        The single output's row.
    W : ndarray, shape (n, n)
        Process noise covariance.
    v : float
        Measurement noise variance, ``> 0``.
    polish : bool, optional
        Newton polish and the verified fallback (default); False returns the doubling's answer.
    """
    n = A.shape[0]
    identity = np.eye(n)
    Ak = A.T.copy()
    G = np.outer(C, C) / v
    H = W.copy()
    previous = np.inf
    # LAPACK's solver called directly, on one right-hand-side buffer: numpy's solve and hstack
    # cost more than the n = 20 arithmetic, and a refinement evaluates this thousands of times.
    (gesv,) = scipy.linalg.get_lapack_funcs(("gesv",), (A,))
    both = np.empty((n, 2 * n), order="F")
    for _ in range(64):
        M = identity + G @ H
        both[:, :n], both[:, n:] = Ak, G
        _, _, solved, info = gesv(M, both)
        if info > 0:  # a singular step: numpy's LinAlgError, as before
            raise np.linalg.LinAlgError("Singular matrix")
        MA, MG = solved[:, :n], solved[:, n:]
        H_next = H + Ak.T @ H @ MA
        G = G + Ak @ MG @ Ak.T
        Ak = Ak @ MA
        change = np.abs(H_next - H).max()
        H = 0.5 * (H_next + H_next.T)
        # Converged, or stalled on rounding: small, and no longer falling (a slow mode makes the
        # change grow for a while before it falls, so growth alone is no stall).
        size = max(np.abs(H).max(), 1e-300)
        if change <= 1e-13 * size or (change <= 1e-6 * size and change >= previous):
            break
        previous = change
    if not polish:
        return H
    R = np.array([[v]])
    for _ in range(4):
        if dare_residual(A.T, C[:, None], W, R, None, H) <= FILTER_RTOL:
            return H
        with np.errstate(all="ignore"):
            H = _newton_step(A, C, W, v, H)
        if not np.all(np.isfinite(H)):
            break
    return solve_dare(A.T, C[:, None], W, R, rtol=FILTER_RTOL).P


def _newton_step(A: NDArray, C: NDArray, W: NDArray, v: float, P: NDArray) -> NDArray:
    """One step of Hewer's iteration: the covariance of the predictor with the gain ``P`` implies."""
    gain = A @ P @ C / (C @ P @ C + v)
    closed = A - np.outer(gain, C)
    updated = scipy.linalg.solve_discrete_lyapunov(closed, W + v * np.outer(gain, gain))
    return 0.5 * (updated + updated.T)


@dataclass(frozen=True, eq=False)
class InnovationsForm:
    r"""One axis as :math:`z_{k+1} = A z_k + K \varepsilon_k`, :math:`y_k = C z_k + \varepsilon_k` (module docstring).

    Attributes
    ----------
    A : ndarray, shape (n, n)
        State matrix.
    K : ndarray, shape (n,)
        Predictor gain (one-step: the state's response to the innovation).
    C : ndarray, shape (n,)
        Output row.
    variance : float
        Innovation variance, units squared.
    """

    A: NDArray
    K: NDArray
    C: NDArray
    variance: float

    @property
    def n_states(self) -> int:
        """Number of states ``n``."""
        return int(self.A.shape[0])

    @property
    def predictor_radius(self) -> float:
        """Largest pole modulus of the predictor :math:`A - K C`: below 1 when the form is minimum phase."""
        return spectral_radius(self.A - np.outer(self.K, self.C))

    def with_residual(self, coefficients: ArrayLike, sigma: float) -> InnovationsForm:
        r"""The cascade with an AR model of the innovations (module docstring).

        With the residual's state :math:`r_k = [\varepsilon_{k-1}, \dots, \varepsilon_{k-p}]`,
        :math:`\varepsilon_k = b^T r_k + e_k` and :math:`r_{k+1} = S r_k + e_1 \varepsilon_k`
        (``S`` the shift), so

        .. math::

            \begin{bmatrix} z \\ r \end{bmatrix}_{k+1} =
            \begin{bmatrix} A & K b^T \\ 0 & S + e_1 b^T \end{bmatrix}
            \begin{bmatrix} z \\ r \end{bmatrix}_k + \begin{bmatrix} K \\ e_1 \end{bmatrix} e_k,
            \qquad y_k = [C,\; b^T] \begin{bmatrix} z \\ r \end{bmatrix}_k + e_k.

        Parameters
        ----------
        coefficients : array_like, shape (p,)
            ``b_1 ... b_p`` (lag 1 first).
        sigma : float
            Standard deviation of ``e``, units.

        Returns
        -------
        InnovationsForm
            Of order ``n + p``, with innovation variance ``sigma**2``.
        """
        b = check.as_finite(coefficients, "coefficients").reshape(-1)
        sigma = check.positive(sigma, "sigma", allow_zero=True)
        n, p = self.n_states, b.size
        if p == 0:
            return InnovationsForm(self.A, self.K, self.C, sigma**2)
        A = np.zeros((n + p, n + p))
        A[:n, :n] = self.A
        A[:n, n:] = np.outer(self.K, b)
        A[n, n:] = b
        A[n + 1 :, n : n + p - 1] = np.eye(p - 1)
        K = np.concatenate([self.K, np.eye(1, p).ravel()])
        C = np.concatenate([self.C, b])
        return InnovationsForm(A, K, C, sigma**2)

    def impulse(self, length: int) -> NDArray:
        r""":math:`\psi_0 = 1, \psi_j = C A^{j-1} K`: the series' response to one innovation.

        The ``d``-step prediction error is :math:`\sum_{j<d} \psi_j \varepsilon_{k-j}`.

        Parameters
        ----------
        length : int
            Number of coefficients, ``>= 1``.
        """
        length = check.count(length, "length", minimum=1)
        response = np.empty(length)
        response[0] = 1.0
        propagated = self.K.copy()
        for j in range(1, length):
            response[j] = self.C @ propagated
            propagated = self.A @ propagated
        return response

    def component(self) -> StateSpace:
        """The form as a single-output component of :func:`ttlqg.disturbance_model`, with no noise of its own.

        State :math:`[z_k; e_k]`: ``A' = [[A, K], [0, 0]]``, ``C' = [C, 1]``,
        ``W' = diag(0, variance)``, ``B = D = V = 0``; join it with a noise sigma of zero.
        """
        n = self.n_states
        A = np.zeros((n + 1, n + 1))
        A[:n, :n] = self.A
        A[:n, n] = self.K
        W = np.zeros((n + 1, n + 1))
        W[n, n] = self.variance
        C = np.concatenate([self.C, [1.0]])[None, :]
        return StateSpace(A, np.zeros((n + 1, 1)), C, np.zeros((1, 1)), W, np.zeros((1, 1)))


def innovations_form(
    components: Sequence[tuple[ArrayLike, float]], noise_sigma: float, *, polish: bool = True
) -> InnovationsForm:
    """The innovations form of a sum of AR components plus white noise (module docstring).

    Parameters
    ----------
    components : sequence of (array_like, float)
        ``(coefficients, sigma)`` of each AR component (``x_k = sum a_j x_{k-j} + sigma e_k``);
        none is a zero-variance placeholder.
    noise_sigma : float
        Measurement noise standard deviation, units (a noiseless axis gets
        :data:`RELATIVE_NOISE_FLOOR` of its process variance).
    polish : bool, optional
        Passed to :func:`filter_riccati`. Default True.

    Returns
    -------
    InnovationsForm
    """
    parts = [(np.asarray(a, dtype=float).reshape(-1), float(sigma)) for a, sigma in components] or [(np.zeros(1), 0.0)]
    if any(a.size == 0 for a, _ in parts):
        raise ParameterError("every component must have at least one coefficient")
    n = int(sum(a.size for a, _ in parts))
    A = np.zeros((n, n))
    W = np.zeros((n, n))
    C = np.zeros(n)
    start = 0
    for a, sigma in parts:
        p = a.size
        A[start, start : start + p] = a
        A[start + 1 : start + p, start : start + p - 1] += np.eye(p - 1)
        W[start, start] = sigma**2
        C[start] = 1.0
        start += p
    v = float(noise_sigma) ** 2
    scale = max(float(np.trace(W)), v, np.finfo(float).tiny)
    v = max(v, RELATIVE_NOISE_FLOOR * scale)
    P = filter_riccati(A, C, W, v, polish=polish)
    PC = P @ C
    variance = float(C @ PC + v)
    return InnovationsForm(A, A @ PC / variance, C, variance)
