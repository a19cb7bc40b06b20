r"""Verified solution of the discrete algebraic Riccati equation (DARE).

.. math::

    P = A^T P A - (A^T P B + S)(R + B^T P B)^{-1}(B^T P A + S^T) + Q

(paper, appendix B). A caller that knows the solution in closed form passes it as a
``candidate``: it is verified like any method's answer, and the methods run only if it
fails (:class:`ttlqg.LQG` does this for its innovations-form models and its regulator).
Three methods are tried in turn, as in the paper: Slycot's
``sg02ad`` (generalised Schur method on the extended pencil, which copes with a
singular ``R`` and with ``B = 0``), :func:`scipy.linalg.solve_discrete_are`, and a
fixed-point (value) iteration. Every candidate is verified before it is returned:

* relative residual
  :math:`\|\mathrm{rhs}(P) - P\|_F / \max(\|Q\|_F, \|A^T P A\|_F, \mathrm{tiny})`
  at most ``rtol`` (the floor keeps a solution near zero from failing a purely
  relative test);
* symmetry and positive semi-definiteness of ``P``;
* closed-loop matrix :math:`A - B G`, with
  :math:`G = (R + B^T P B)^{-1}(B^T P A + S^T)`, stable (spectral radius at most
  one; a mode on the unit circle that no input reaches cannot be moved).
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from . import _validation as check
from .errors import ParameterError, RiccatiError, ShapeError
from .models import StateSpace, spectral_radius

__all__ = ["DARE_METHODS", "DareSolution", "dare_residual", "solve_dare", "solve_filter_dare"]

logger = logging.getLogger(__name__)

DARE_METHODS = ("slycot", "scipy", "iteration")
"""Names of the solution methods, in the order :func:`solve_dare` tries them."""

_TINY = np.finfo(float).tiny
_RADIUS_SLACK = 1e-9  # closed-loop eigenvalues may touch the unit circle by this much


@dataclass(frozen=True)
class DareSolution:
    """A verified solution of the DARE.

    Attributes
    ----------
    P : ndarray, shape (n, n)
        The stabilising solution, symmetric positive semi-definite.
    gain : ndarray, shape (m, n)
        :math:`G = (R + B^T P B)^{-1}(B^T P A + S^T)`; the optimal command is ``-G x``.
    method : str
        The method that produced ``P`` (one of :data:`DARE_METHODS`, or ``"candidate"``
        for a verified closed-form candidate).
    residual : float
        Relative residual of the equation at ``P``.
    closed_loop_radius : float
        Spectral radius of ``A - B G``.
    attempts : tuple of tuple of str
        ``(method, outcome)`` for every method tried, the successful one last.
    """

    P: NDArray
    gain: NDArray
    method: str
    residual: float
    closed_loop_radius: float
    attempts: tuple[tuple[str, str], ...]


def solve_dare(
    A: ArrayLike,
    B: ArrayLike,
    Q: ArrayLike,
    R: ArrayLike,
    S: ArrayLike | None = None,
    *,
    candidate: ArrayLike | None = None,
    methods: Sequence[str] = DARE_METHODS,
    rtol: float = 1e-8,
    max_iterations: int = 200_000,
) -> DareSolution:
    """Solve the DARE with Slycot, then scipy, then iteration, verifying each answer.

    Parameters
    ----------
    A : array_like, shape (n, n)
        State matrix.
    B : array_like, shape (n, m)
        Input matrix (may be zero).
    Q : array_like, shape (n, n)
        State weight, symmetric positive semi-definite.
    R : array_like, shape (m, m)
        Input weight, symmetric positive semi-definite (may be singular, even zero).
    S : array_like, shape (n, m), optional
        Cross weight (scipy's ``s``; the cost is ``x'Qx + 2 x'Su + u'Ru``). Zero if omitted.
    candidate : array_like, shape (n, n), optional
        A solution known in closed form, verified first (``method="candidate"``); when
        it fails the verification the methods are tried as usual.
    methods : sequence of str, optional
        Methods to try, in order, from :data:`DARE_METHODS`.
    rtol : float, optional
        Largest accepted relative residual. Default 1e-8.
    max_iterations : int, optional
        Iteration cap of the fixed-point method. Default 200 000.

    Returns
    -------
    DareSolution
        The first candidate that passes verification.

    Raises
    ------
    RiccatiError
        If no method produced a verified solution; lists every attempt and why.
    ShapeError, NonFiniteError, ParameterError
        For inputs of the wrong shape, with non-finite values, or unknown methods.
    """
    A = check.as_matrix(A, "A", (None, None))
    n = A.shape[0]
    if A.shape[1] != n:
        raise ShapeError(f"A must be square, got shape {A.shape}")
    B = check.as_matrix(B, "B", (n, None))
    m = B.shape[1]
    Q = check.check_covariance(check.as_matrix(Q, "Q", (n, n)), "Q")
    R = check.check_covariance(check.as_matrix(R, "R", (m, m)), "R")
    S = np.zeros((n, m)) if S is None else check.as_matrix(S, "S", (n, m))
    rtol = check.positive(rtol, "rtol")
    max_iterations = check.count(max_iterations, "max_iterations", minimum=1)
    unknown = [name for name in methods if name not in DARE_METHODS]
    if unknown or not methods:
        raise ParameterError(f"methods must be a non-empty sequence from {DARE_METHODS}, got {list(methods)}")

    solvers: dict[str, Callable[[], NDArray]] = {
        "slycot": lambda: _solve_slycot(A, B, Q, R, S),
        "scipy": lambda: scipy.linalg.solve_discrete_are(A, B, Q, R, s=S),
        "iteration": lambda: _solve_iteration(A, B, Q, R, S, rtol / 10, max_iterations),
    }
    attempts: list[tuple[str, str]] = []
    if candidate is not None:
        try:
            return _verify(A, B, Q, R, S, check.as_matrix(candidate, "candidate", (n, n)), "candidate", rtol, attempts)
        except (np.linalg.LinAlgError, ValueError, ArithmeticError) as error:
            attempts.append(("candidate", f"{type(error).__name__}: {error}"))
            logger.info("DARE candidate refused: %s", error)
    for name in methods:
        try:
            P = np.asarray(solvers[name](), dtype=float)
            solution = _verify(A, B, Q, R, S, P, name, rtol, attempts)
        except (np.linalg.LinAlgError, ValueError, ArithmeticError, RuntimeError, ImportError) as error:
            reason = f"{type(error).__name__}: {error}".replace("\n", " ")
            attempts.append((name, reason))
            logger.info("DARE method %s failed: %s", name, reason)
            continue
        logger.debug("DARE solved by %s, relative residual %.3g", name, solution.residual)
        return solution
    raise RiccatiError("no method solved the discrete algebraic Riccati equation", attempts)


def solve_filter_dare(plant: StateSpace, **options: Any) -> DareSolution:
    """The filter (Kalman) DARE of a plant: :func:`solve_dare` of ``(A^T, C^T, W, V)``.

    A plant with no measurement noise is an innovations-form model
    (:mod:`ttlqg.innovations_model`) when it is one at all, and then ``P = W`` solves the
    equation exactly: that candidate is verified first, the methods run if it fails.

    Parameters
    ----------
    plant : StateSpace
        The model.
    **options
        Passed to :func:`solve_dare` (``methods``, ``rtol``, ``max_iterations``).
    """
    candidate = None if np.any(plant.V) else plant.W
    return solve_dare(plant.A.T, plant.C.T, plant.W, plant.V, candidate=candidate, **options)


def dare_residual(A: NDArray, B: NDArray, Q: NDArray, R: NDArray, S: NDArray | None, P: NDArray) -> float:
    """Relative residual of the DARE at ``P`` (see the module docstring).

    Parameters
    ----------
    A, B, Q, R, S : ndarray
        The equation's matrices, as for :func:`solve_dare` (``S`` may be None).
    P : ndarray, shape (n, n)
        Candidate solution.

    Returns
    -------
    float
        :math:`\\|\\mathrm{rhs}(P) - P\\|_F / \\max(\\|Q\\|_F, \\|A^T P A\\|_F, \\mathrm{tiny})`.
    """
    S = np.zeros(B.shape) if S is None else S
    with np.errstate(over="ignore", invalid="ignore"):  # a huge P gives inf, reported as such
        rhs, _ = _riccati_map(A, B, Q, R, S, P)
        scale = max(np.linalg.norm(Q), np.linalg.norm(A.T @ P @ A), _TINY)
        residual = float(np.linalg.norm(rhs - P) / scale)
    return residual if np.isfinite(scale) else float("inf")


def _riccati_map(A: NDArray, B: NDArray, Q: NDArray, R: NDArray, S: NDArray, P: NDArray) -> tuple[NDArray, NDArray]:
    """Right-hand side of the DARE at ``P`` and the gain ``G`` it implies."""
    PB = P @ B
    hessian = R + B.T @ PB
    cross = B.T @ P @ A + S.T
    if B.shape[1] == 0:
        gain = np.zeros((0, A.shape[0]))
    else:
        # lstsq rather than solve: R + B'PB is singular on the way to the solution when
        # R = 0 (delayed plants); the minimum-norm minimiser is the right one there.
        gain = np.linalg.lstsq(hessian, cross, rcond=None)[0]
    rhs = A.T @ P @ A - cross.T @ gain + Q
    return rhs, gain


def _verify(
    A: NDArray,
    B: NDArray,
    Q: NDArray,
    R: NDArray,
    S: NDArray,
    P: NDArray,
    method: str,
    rtol: float,
    attempts: list[tuple[str, str]],
) -> DareSolution:
    if P.shape != A.shape or not np.all(np.isfinite(P)):
        raise ValueError(f"returned a non-finite or mis-shaped P (shape {P.shape})")
    # Symmetry and definiteness are judged against the size of the problem, not of P
    # alone, so that a solution at (or rounding around) zero passes.
    scale = max(np.linalg.norm(P), np.linalg.norm(Q), _TINY)
    asymmetry = np.linalg.norm(P - P.T) / scale
    if asymmetry > 1e-8:
        raise ValueError(f"P is not symmetric (relative asymmetry {asymmetry:.3g})")
    P = 0.5 * (P + P.T)
    lowest = float(np.linalg.eigvalsh(P).min())
    if lowest < -1e-8 * scale:
        raise ValueError(f"P is not positive semi-definite (smallest eigenvalue {lowest:.3g})")
    residual = dare_residual(A, B, Q, R, S, P)
    if not residual <= rtol:
        raise ValueError(f"relative residual {residual:.3g} exceeds rtol={rtol:.3g}")
    _, gain = _riccati_map(A, B, Q, R, S, P)
    radius = spectral_radius(A - B @ gain)
    if radius > 1.0 + _RADIUS_SLACK:
        raise ValueError(f"P is not the stabilising solution (closed-loop spectral radius {radius:.12g})")
    attempts.append((method, f"verified, relative residual {residual:.3g}"))
    return DareSolution(
        P=check.freeze(P),
        gain=check.freeze(gain),
        method=method,
        residual=residual,
        closed_loop_radius=radius,
        attempts=tuple(attempts),
    )


def _solve_slycot(A: NDArray, B: NDArray, Q: NDArray, R: NDArray, S: NDArray) -> NDArray:
    try:
        from slycot import sg02ad
    except ImportError as error:
        raise ImportError("slycot is not installed") from error
    n, m = B.shape
    # JOBL='N' makes sg02ad use the cross term; 'Z' would silently drop S.
    jobl = "N" if np.any(S) else "Z"
    # sg02ad warns when it doubts its accuracy (poles near the unit circle, poor scaling);
    # the solution is verified by its residual either way (_verify), so the doubt is logged.
    with warnings.catch_warnings(record=True) as doubts:
        warnings.simplefilter("always")
        result = _sg02ad(sg02ad, A, B, Q, R, S, n, m, jobl)
    for doubt in doubts:
        logger.info("slycot sg02ad: %s", " ".join(str(doubt.message).split()))
    return result[1]


def _sg02ad(sg02ad: Callable[..., Any], A: NDArray, B: NDArray, Q: NDArray, R: NDArray, S: NDArray,
            n: int, m: int, jobl: str) -> Any:  # fmt: skip
    return sg02ad(
        "D",
        "B",
        "N",
        "U",
        jobl,
        "N",
        "S",
        "R",
        n,
        m,
        0,
        A,
        np.eye(n),
        B,
        Q,
        R,
        S,
    )


def _solve_iteration(
    A: NDArray, B: NDArray, Q: NDArray, R: NDArray, S: NDArray, rtol: float, max_iterations: int
) -> NDArray:
    """Value iteration ``P <- rhs(P)`` from ``P = 0``, stopped on a small relative change."""
    P = np.zeros_like(Q)
    change = np.inf
    for iteration in range(1, max_iterations + 1):
        with np.errstate(over="ignore", invalid="ignore"):
            updated, _ = _riccati_map(A, B, Q, R, S, P)
            updated = 0.5 * (updated + updated.T)
            scale = max(np.linalg.norm(Q), np.linalg.norm(A.T @ updated @ A), _TINY)
            change = np.linalg.norm(updated - P) / scale
            if not (np.all(np.isfinite(updated)) and np.isfinite(scale) and np.isfinite(change)):
                raise ArithmeticError(f"iteration diverged after {iteration} steps")
        P = updated
        if change <= rtol:
            logger.debug("DARE iteration converged after %d steps", iteration)
            return P
    raise ArithmeticError(
        f"iteration did not converge in max_iterations={max_iterations} steps (last change {change:.3g})"
    )
