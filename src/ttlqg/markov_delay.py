r"""A loop delay that jumps: delay modes switched by a Markov chain, and the LQG for it.

A real loop does not always hold the same delay: a command that usually lands before the
next exposure sometimes lands after it, a read-out sometimes slips a frame. Following
the paper's future work (section 4), the delay is a *mode* :math:`\theta_k` taking one of
a few values :math:`d_1 < \dots < d_N` (frames, whole or fractional), switched between
frames by a Markov chain, :math:`P(\theta_{k+1} = j \mid \theta_k = i) = p_{ij}`
(:class:`MarkovDelay`). A fractional mode ``d + alpha`` is the blend
:math:`(1 - \alpha) u_{k-d} + \alpha u_{k-d-1}` of :meth:`ttlqg.StateSpace.with_delay`.

**The plant** (:class:`JumpPlant`) keeps the disturbance state :math:`\phi` and the last
``s`` commands :math:`b_k = [u_{k-1}, \dots, u_{k-s}]` (``s`` the slots the longest mode
needs); only the measurement depends on the mode,

.. math::

    x_{k+1} = A x_k + B u_k + w_k, \qquad y_k = C_{\theta_k} x_k + v_k,
    \qquad C_i = [C_\phi,\; G_i],

where :math:`G_i` picks (and blends) the command exposure ``k`` sees in mode ``i``. This
is a Markov jump linear system (Costa, Fragoso & Marques, *Discrete-Time Markov Jump
Linear Systems*, Springer 2005) with mode-dependent output and cost.

**Its variance** (:func:`jump_variance`). With :math:`\Sigma_i = E[z_k z_k^T
1\{\theta_k = i\}]` for the closed-loop state ``z`` (plant and controller), the
stationary second moments solve the coupled Lyapunov equations

.. math::

    \Sigma_j = \sum_i p_{ij} \left(A^{cl}_i \Sigma_i A^{cl\,T}_i + \pi_i G^{cl}_i\right),

(:math:`\pi` the chain's stationary law, :math:`G^{cl}_i` the noise drive), solved
exactly as one linear system per independent block of the loop (the axes, where the
model keeps them apart); the residual variance is :math:`\sum_i C^{cl}_i \Sigma_i
C^{cl\,T}_i`. The loop is mean-square stable when the spectral radius of the map on the
right is below one; that radius is checked, not assumed.

**The mode-dependent LQG** (:class:`ModeDependentLQG`): the mode is known at each frame
(from the timestamps: which command had landed when exposure ``k`` started). The
commands are then known too, so :math:`y_k - G_{\theta_k} b_k = C_\phi \phi_k + v_k`
whatever the mode, and the Kalman filter of the disturbance alone is the exact
conditional mean (a mode-independent gain ``K``). The regulator solves the coupled
Riccati equations of a Markov jump system,

.. math::

    X_i = C_i^T C_i + A^T E_i A - A^T E_i B (R + B^T E_i B)^{-1} B^T E_i A,
    \qquad E_i = \sum_j p_{ij} X_j,

with gains :math:`L_i = -(R + B^T E_i B)^{-1} B^T E_i A` and ``R`` a ridge of 1e-9 of
the command's unit cost (it keeps the first iterations solvable; its effect on the
variance is of that order). Certainty equivalence holds because the estimation error
does not depend on the commands or the modes, so this controller is optimal among all
causal controllers that see the mode. The solution is verified: the gains' cost is
evaluated exactly (coupled Lyapunov equations), the coupled Riccati residual at it must
be below ``rtol`` and the loop mean-square stable (:class:`CoupledRiccatiSolution`).

**The mode-independent design** (:func:`mode_independent_lqg`): when the mode is not
observed, the optimal linear controller is a non-convex problem. ttlqg searches the
family of LQGs designed for one fractional delay between the shortest and the longest
mode (the chain's mean delay is the stationary-average plant of two whole modes, so the
family holds the designs for each mode and for the mean) and keeps the one with the
lowest jump variance. It is therefore never worse than the best fixed-delay design;
what a wider family could gain is not claimed.
"""

from __future__ import annotations

import dataclasses
import itertools
import numbers
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.sparse.csgraph
from numpy.typing import ArrayLike, NDArray

from . import _validation as check
from .analysis import closed_loop, predicted_variance
from .controllers import (
    LQG,
    Controller,
    ControllerStateSpace,
    DesignInputs,
    Integrator,
    check_parameters,
    register_controller,
)
from .disturbance import DisturbanceModel
from .errors import ParameterError, RiccatiError, ShapeError, UnstableClosedLoopError
from .models import StateSpace, covariance_factor, split_delay
from .persistence import Document, as_array
from .riccati import solve_filter_dare
from .simulate import MIN_ACTING_SAMPLES, SimulationResult

__all__ = [
    "CoupledRiccatiSolution",
    "NEVER_SEEN",
    "JumpPlant",
    "MarkovDelay",
    "ModeDependentLQG",
    "MarkovDelayComparison",
    "compare_markov_delay",
    "coupled_lyapunov",
    "best_jump_integrator",
    "jump_designs",
    "jump_variance",
    "mean_square_radius",
    "ModeIndependentDesign",
    "design_noise_model",
    "mode_independent_lqg",
    "replay_markov_delay",
    "prediction_error",
    "simulate_markov_delay",
    "solve_coupled_riccati",
]

_MAX_BLOCK_UNKNOWNS = 12000
"""Largest coupled Lyapunov system solved directly (modes x symmetric unknowns of a block; about 1.2 GB)."""

NEVER_SEEN = 1e-9
"""A mode's stationary share at or below which the loop was never seen in it (rounding leaves 1e-16, not 0)."""

_RIDGE = 1e-9
"""The regulator's command cost, relative to the command's unit cost in the residual."""


@dataclass(frozen=True, eq=False)
class MarkovDelay(Document):
    """Delay modes and the Markov chain that switches between them.

    Parameters
    ----------
    delays : sequence of float
        The modes' delays in frames, each ``>= 1``, increasing.
    transition : array_like, shape (n_modes, n_modes)
        ``transition[i][j]``: probability that frame ``k + 1`` is in mode ``j`` when frame
        ``k`` is in mode ``i`` (rows sum to one).
    counts : array_like of int, shape (n_modes, n_modes), optional
        The observed transitions the chain was estimated from (:meth:`from_modes`); they
        give :attr:`standard_errors`.
    fs : float, optional
        Frame rate of the loop it describes, Hz (information).
    config : dict, optional
        How it was obtained.

    Raises
    ------
    ParameterError
        Delays below one frame, not increasing, or a matrix that is not a transition matrix.
    """

    SCHEMA: ClassVar[str] = "ttlqg.markov_delay"
    WHAT: ClassVar[str] = "Markov delay model"
    FIELDS: ClassVar[frozenset[str]] = frozenset({"delays", "transition", "counts", "fs", "config",
                                                  "stationary", "mean_delay"})  # fmt: skip

    delays: tuple[float, ...]
    transition: NDArray
    counts: NDArray | None = None
    fs: float | None = None
    config: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # Each delay a real number, not a flag or text that numpy would convert (True as 1 frame, "2" as 2).
        for value in np.atleast_1d(np.asarray(self.delays, dtype=object)).reshape(-1):
            if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
                raise ParameterError(f"delays must be numbers of frames, got {value!r} in {self.delays!r:.60}")
        try:
            delays = tuple(float(d) for d in np.atleast_1d(np.asarray(self.delays, dtype=float)))
        except (TypeError, ValueError) as error:
            raise ParameterError(f"delays must be numbers of frames, got {self.delays!r:.60}") from error
        if not delays or not all(np.isfinite(delays)) or min(delays) < 1.0 - 1e-9:
            raise ParameterError(f"delays must be one or more finite delays >= 1 frame, got {list(delays)}")
        if any(b <= a + 1e-9 for a, b in itertools.pairwise(delays)):
            raise ParameterError(f"delays must be increasing and distinct, got {list(delays)}")
        n = len(delays)
        matrix = check.as_matrix(self.transition, "transition", (n, n))
        if np.any(matrix < -1e-12) or not np.allclose(matrix.sum(axis=1), 1.0, atol=1e-9):
            raise ParameterError(
                f"transition must be a ({n}, {n}) matrix of probabilities whose rows sum to 1, got rows summing to "
                f"{np.round(matrix.sum(axis=1), 6).tolist()}"
            )
        matrix = np.clip(matrix, 0.0, None)
        matrix /= matrix.sum(axis=1, keepdims=True)
        counts = None
        if self.counts is not None:
            counts = np.asarray(self.counts)
            if counts.shape != (n, n) or np.any(counts < 0) or not np.allclose(counts, np.round(counts)):
                raise ParameterError(f"counts must be a ({n}, {n}) matrix of whole numbers >= 0")
            counts = check.freeze(np.round(counts).astype(np.int64))
        fs = None if self.fs is None else check.positive(self.fs, "fs")
        object.__setattr__(self, "delays", delays)
        object.__setattr__(self, "transition", check.freeze(matrix))
        object.__setattr__(self, "counts", counts)
        object.__setattr__(self, "fs", fs)
        object.__setattr__(self, "config", dict(self.config))
        stationary = _stationary(matrix)
        object.__setattr__(self, "_stationary", check.freeze(stationary))

    @classmethod
    def fixed(cls, delay: float, *, fs: float | None = None) -> MarkovDelay:
        """One mode that never changes: the ordinary fixed delay."""
        return cls((float(delay),), np.ones((1, 1)), fs=fs)

    @classmethod
    def two_modes(
        cls, delays: tuple[float, float], share: float, persistence: float = 0.0, *, fs: float | None = None
    ) -> MarkovDelay:
        r"""Two modes, in mode ``delays[1]`` a fraction ``share`` of the frames, with a persistence.

        The chain ``[[1 - a, a], [b, 1 - b]]`` with :math:`a = s (1 - \rho)`,
        :math:`b = (1 - s)(1 - \rho)`: its stationary share of the second mode is ``s``
        and its second eigenvalue :math:`\rho = 1 - a - b` (the lag-one correlation of
        the mode; 0: independent frames, near 1: long runs in each mode).

        Parameters
        ----------
        delays : (float, float)
            The two delays, frames.
        share : float
            Stationary probability of the second mode, in (0, 1).
        persistence : float, optional
            :math:`\rho` in [0, 1). Default 0.
        """
        share = check.real_scalar(share, "share")
        persistence = check.real_scalar(persistence, "persistence")
        if len(tuple(delays)) != 2:
            raise ParameterError(f"delays must be the two modes' delays (frames), got {len(tuple(delays))}: "
                                 f"{tuple(delays)!r:.60}; MarkovDelay(delays, transition) takes any count")  # fmt: skip
        if not 0.0 < share < 1.0:
            raise ParameterError(f"share must be a probability in (0, 1), got {share}")
        if not 0.0 <= persistence < 1.0:
            raise ParameterError(f"persistence must be in [0, 1), got {persistence}")
        a, b = share * (1.0 - persistence), (1.0 - share) * (1.0 - persistence)
        return cls(tuple(delays), np.array([[1.0 - a, a], [b, 1.0 - b]]), fs=fs,
                   config={"share": share, "persistence": persistence})  # fmt: skip

    @classmethod
    def from_modes(
        cls, modes: ArrayLike, delays: Sequence[float], *, fs: float | None = None, config: dict | None = None
    ) -> MarkovDelay:
        """Estimate the chain from a sequence of mode indices (maximum likelihood: counts over row sums).

        Parameters
        ----------
        modes : array_like of int, shape (n_frames,)
            Mode index of each frame (into ``delays``); ``-1`` marks a frame without a
            mode (a transition from or to it is not counted).
        delays : sequence of float
            The modes' delays, frames.
        fs : float, optional
            Frame rate, Hz.
        config : dict, optional
            Stored with the estimate.

        Raises
        ------
        ParameterError
            Fewer than two consecutive frames with a mode, an index outside ``delays``, or a
            mode that is never left (its row of the chain is unknown).
        """
        sequence = np.asarray(modes)
        n = len(delays)
        if sequence.ndim != 1 or not np.issubdtype(sequence.dtype, np.integer):
            raise ParameterError(f"modes must be a 1-D sequence of mode indices, got dtype {sequence.dtype}")
        if np.any(sequence >= n) or np.any(sequence < -1):
            raise ParameterError(f"modes must be indices in 0..{n - 1} (or -1 for none)")
        pairs = (sequence[:-1] >= 0) & (sequence[1:] >= 0)
        if pairs.sum() < 2:
            raise ParameterError("modes must hold at least two consecutive frames with a mode to count transitions")
        counts = np.zeros((n, n), dtype=np.int64)
        np.add.at(counts, (sequence[:-1][pairs], sequence[1:][pairs]), 1)
        left = counts.sum(axis=1)
        if np.any(left == 0):
            never = [delays[i] for i in np.flatnonzero(left == 0)]
            raise ParameterError(
                f"delay mode(s) {never} are never left in the record: their transitions are unknown "
                "(record longer, or merge the mode into a neighbour)"
            )
        return cls(tuple(delays), counts / left[:, None], counts=counts, fs=fs, config=dict(config or {}))

    @property
    def n_modes(self) -> int:
        """Number of delay modes."""
        return len(self.delays)

    @property
    def stationary(self) -> NDArray:
        """The chain's stationary law :math:`\\pi` (``pi P = pi``), shape (n_modes,)."""
        return self._stationary.copy()

    @property
    def mean_delay(self) -> float:
        """The stationary mean delay, frames."""
        return float(self._stationary @ np.asarray(self.delays))

    @property
    def standard_errors(self) -> NDArray | None:
        """Binomial standard errors of :attr:`transition` from :attr:`counts` (None without counts)."""
        if self.counts is None:
            return None
        left = np.maximum(self.counts.sum(axis=1, keepdims=True), 1)
        p = self.transition
        return np.sqrt(p * (1.0 - p) / left)

    @property
    def dwell_frames(self) -> NDArray:
        """Mean run length in each mode, frames: ``1 / (1 - p_ii)`` (inf for a mode never left)."""
        with np.errstate(divide="ignore"):
            return 1.0 / (1.0 - np.diag(self.transition))

    def sample(self, n_frames: int, seed: int | np.random.Generator | None = None) -> NDArray:
        """A mode sequence of ``n_frames`` frames, starting from the stationary law (int array)."""
        n = check.frame_count(n_frames, "n_frames", minimum=1)
        rng = np.random.default_rng(seed)
        draws = rng.random(n)
        cumulative = np.cumsum(self.transition, axis=1)
        cumulative[:, -1] = 1.0
        modes = np.empty(n, dtype=np.int64)
        state = int(np.searchsorted(np.cumsum(self._stationary), draws[0], side="right"))
        state = min(state, self.n_modes - 1)
        modes[0] = state
        for k in range(1, n):
            state = int(np.searchsorted(cumulative[state], draws[k], side="right"))
            modes[k] = state
        return modes

    def to_dict(self) -> dict[str, Any]:
        """Header, the chain, and (derived, for reading) its stationary law and mean delay."""
        return {
            **self.header(),
            "delays": list(self.delays),
            "transition": self.transition.tolist(),
            "counts": None if self.counts is None else self.counts.tolist(),
            "fs": self.fs,
            "config": dict(self.config),
            "stationary": self._stationary.tolist(),
            "mean_delay": self.mean_delay,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MarkovDelay:
        """Build from :meth:`to_dict` output (or a file's; the derived fields are recomputed)."""
        cls.check(data)
        counts = data.get("counts")
        counts = None if counts is None else as_array(counts, "counts", ndim=2)
        delays = tuple(as_array(data["delays"], "delays", ndim=1))
        transition = as_array(data["transition"], "transition", ndim=2)
        return cls(delays, transition, counts, data.get("fs"), dict(data.get("config") or {}))

    def __repr__(self) -> str:
        return f"MarkovDelay(delays={list(self.delays)}, stationary={np.round(self._stationary, 4).tolist()})"


def _stationary(matrix: NDArray) -> NDArray:
    """The stationary law of a transition matrix (the left eigenvector of eigenvalue one, least squares)."""
    n = matrix.shape[0]
    system = np.vstack([matrix.T - np.eye(n), np.ones((1, n))])
    target = np.zeros(n + 1)
    target[-1] = 1.0
    pi = np.linalg.lstsq(system, target, rcond=None)[0]
    pi = np.clip(pi, 0.0, None)
    return pi / pi.sum()


@dataclass(frozen=True, eq=False)
class JumpPlant:
    """The disturbance and the command buffer, with one measurement matrix per delay mode (module docstring).

    Build it with :meth:`from_model`.

    Attributes
    ----------
    A, B, W, V : ndarray
        Mode-independent matrices (disturbance states first, then ``slots`` commands).
    C : tuple of ndarray
        ``C[i]``: the measurement (and residual) matrix in mode ``i``.
    chain : MarkovDelay
        The delay modes and their chain.
    n_disturbance_states : int
        How many leading states are the disturbance's.
    fs : float or None
        Frame rate, Hz.
    """

    A: NDArray
    B: NDArray
    C: tuple[NDArray, ...]
    W: NDArray
    V: NDArray
    chain: MarkovDelay
    n_disturbance_states: int
    fs: float | None = None

    @classmethod
    def from_model(cls, model: DisturbanceModel | StateSpace, chain: MarkovDelay) -> JumpPlant:
        """The jump plant of a disturbance model (or an undelayed disturbance state space) and a chain.

        Raises
        ------
        ParameterError
            A delayed state space (give the undelayed one), or one whose commands act on its
            state (``B != 0``: not a disturbance model).
        """
        if not isinstance(chain, MarkovDelay):
            raise ParameterError(f"chain must be a ttlqg.MarkovDelay, got {type(chain).__name__}")
        if isinstance(model, DisturbanceModel):
            base = model.to_statespace(0)
        elif isinstance(model, StateSpace):
            base = model
        else:
            raise ParameterError(f"model must be a DisturbanceModel or a StateSpace, got {type(model).__name__}")
        if base.delay:
            raise ParameterError(f"model must be undelayed (the chain gives the delay), got delay {base.delay:g}")
        if np.any(base.B):
            raise ParameterError("model's commands act on its state (B != 0): a disturbance model has B = 0")
        slots = max(d + (1 if alpha else 0) for d, alpha in map(split_delay, chain.delays))
        shifted = base.with_delay(slots)
        n, m = base.n_states, base.n_inputs
        outputs = []
        for delay in chain.delays:
            d, alpha = split_delay(delay)
            C = np.zeros_like(shifted.C)
            C[:, :n] = base.C
            for slot, weight in ((d - 1, 1.0 - alpha), (d, alpha)):
                if weight:
                    C[:, n + slot * m : n + (slot + 1) * m] = weight * base.D
            outputs.append(check.freeze(C))
        return cls(shifted.A, shifted.B, tuple(outputs), shifted.W, shifted.V, chain, n, base.fs)

    @property
    def n_states(self) -> int:
        """States: the disturbance's and the command slots."""
        return self.A.shape[0]

    @property
    def n_inputs(self) -> int:
        """Commands."""
        return self.B.shape[1]

    @property
    def n_outputs(self) -> int:
        """Measurements (residuals)."""
        return self.V.shape[0]

    def simulate_jumps(
        self,
        controllers: Mapping[str, Controller],
        n_steps: int,
        seed: int | np.random.Generator | None = None,
        *,
        modes: ArrayLike | None = None,
    ) -> tuple[dict[str, Any], NDArray]:
        """:func:`simulate_markov_delay` on this plant (what :func:`ttlqg.simulate` calls for a jump plant)."""
        return simulate_markov_delay(self, controllers, n_steps, seed, modes=modes)

    def mode_plant(self, mode: int) -> StateSpace:
        """The plant frozen in mode ``mode`` (a fixed-delay plant with the jump plant's state)."""
        return StateSpace(self.A, self.B, self.C[mode], np.zeros((self.n_outputs, self.n_inputs)), self.W, self.V,
                          fs=self.fs, delay=self.chain.delays[mode],
                          n_disturbance_states=self.n_disturbance_states)  # fmt: skip


class _ModeView:
    """One mode's realisation of a mode-dependent controller, for :func:`ttlqg.analysis.closed_loop`."""

    def __init__(self, controller: Any, mode: int):
        self._controller, self._mode = controller, mode
        self.name = f"{controller.name} (mode {mode})"

    n_inputs = property(lambda self: self._controller.n_inputs)
    n_measurements = property(lambda self: self._controller.n_measurements)

    def reset(self) -> None:  # pragma: no cover - the protocol's, never called here
        """Nothing to reset: a view."""

    def step(self, y: NDArray) -> NDArray:  # pragma: no cover - the protocol's, never called here
        """Not for stepping: a view for analysis."""
        raise ParameterError("a mode view is for analysis, not for stepping")

    __call__ = step

    def state_space(self) -> ControllerStateSpace:
        """The controller's realisation in this mode."""
        return self._controller.mode_state_space(self._mode)


def _mode_loops(plant: JumpPlant, controller: Controller) -> list:
    """The closed loop in each mode (the controller's own mode realisation where it has them)."""
    if not isinstance(plant, JumpPlant):
        raise ParameterError(f"plant must be a ttlqg.JumpPlant, got {type(plant).__name__}")
    modal = hasattr(controller, "mode_state_space")
    if modal and getattr(controller, "n_modes", plant.chain.n_modes) != plant.chain.n_modes:
        raise ShapeError(
            f"controller {controller.name!r} has {controller.n_modes} modes, the plant {plant.chain.n_modes}"
        )
    return [closed_loop(plant.mode_plant(i), _ModeView(controller, i) if modal else controller)
            for i in range(plant.chain.n_modes)]  # fmt: skip


def _blocks(matrices: Sequence[NDArray]) -> list[NDArray]:
    """Independent blocks of states: connected components of the union of the matrices' couplings.

    A coupling below 1e-13 of the largest entry counts as none: its effect on a second
    moment is of its square.
    """
    size = matrices[0].shape[0]
    pattern = np.zeros((size, size), dtype=bool)
    for matrix in matrices:
        scale = float(np.max(np.abs(matrix), initial=0.0))
        pattern |= np.abs(matrix) > 1e-13 * scale
    n_blocks, labels = scipy.sparse.csgraph.connected_components(pattern | pattern.T, directed=False)
    return [np.flatnonzero(labels == b) for b in range(n_blocks)]


def coupled_lyapunov(
    transition: NDArray, systems: Sequence[NDArray], drives: Sequence[NDArray], *, adjoint: bool = False
) -> list[NDArray]:
    r"""Solve the coupled Lyapunov equations of a Markov jump system, exactly.

    Forward (second moments): :math:`\Sigma_j = \sum_i p_{ij} (A_i \Sigma_i A_i^T + G_i)`.
    Adjoint (costs): :math:`X_i = G_i + A_i^T (\sum_j p_{ij} X_j) A_i`.
    Each independent block of states (:func:`_blocks`) is one linear system in
    Kronecker form, solved directly; a block no drive reaches stays zero.

    Mean-square stability is checked on the way, by the positivity test of Costa,
    Fragoso & Marques (2005, theorem 3.9): the system is mean-square stable if and only
    if the equations driven by the identity have a positive definite solution. That
    solution comes from the same factorisation, so the test costs one more solve.

    Parameters
    ----------
    transition : ndarray, shape (N, N)
        ``p_ij``.
    systems : sequence of ndarray, shape (n, n)
        :math:`A_i`.
    drives : sequence of ndarray, shape (n, n)
        :math:`G_i`, symmetric.
    adjoint : bool, optional
        Solve the adjoint (cost) equations. Default False.

    Returns
    -------
    list of ndarray
        :math:`\Sigma_j` (or :math:`X_i`), symmetric.

    Raises
    ------
    UnstableClosedLoopError
        If the system is not mean-square stable.
    ParameterError
        If a block is too large to solve directly.
    """
    N = transition.shape[0]
    size = systems[0].shape[0]
    solution = [np.zeros((size, size)) for _ in range(N)]
    for block in _blocks([*systems, *drives]):
        b = len(block)
        if N * b * (b + 1) // 2 > _MAX_BLOCK_UNKNOWNS:
            raise ParameterError(
                f"a block of {b} coupled closed-loop states in {N} modes ({N * b * (b + 1) // 2} unknowns) is more "
                f"than the direct solution takes ({_MAX_BLOCK_UNKNOWNS}): reduce the model's order"
            )
        # Symmetric unknowns only (the upper triangle, row-major): vec(M X M^T) = kron(M, M) vec(X),
        # with X's lower triangle folded onto its upper one.
        upper_rows, upper_cols = np.triu_indices(b)
        keep = upper_rows * b + upper_cols
        mirror = upper_cols * b + upper_rows
        off = upper_rows != upper_cols
        bb = len(keep)
        system = np.eye(N * bb)
        for i in range(N):
            sub = systems[i][np.ix_(block, block)]
            kron = np.kron(sub.T, sub.T) if adjoint else np.kron(sub, sub)
            folded = kron[keep][:, keep]
            folded[:, off] += kron[keep][:, mirror[off]]
            for j in range(N):
                if transition[i, j]:
                    rows, cols = (i, j) if adjoint else (j, i)
                    system[rows * bb : (rows + 1) * bb, cols * bb : (cols + 1) * bb] -= transition[i, j] * folded
        local = [G[np.ix_(block, block)].ravel()[keep] for G in drives]
        identity = np.eye(b).ravel()[keep]
        if adjoint:
            rhs = np.concatenate(local)
            probe = np.tile(identity, N)
        else:
            rhs = np.concatenate([sum(transition[i, j] * local[i] for i in range(N)) for j in range(N)])
            probe = np.concatenate([transition[:, j].sum() * identity for j in range(N)])
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error", scipy.linalg.LinAlgWarning)
                vectors = scipy.linalg.lu_solve(scipy.linalg.lu_factor(system), np.column_stack([rhs, probe]))
        except (np.linalg.LinAlgError, scipy.linalg.LinAlgWarning, ValueError) as error:
            raise UnstableClosedLoopError(
                f"the jump loop is not mean-square stable (its coupled Lyapunov equations are singular: {error})"
            ) from None
        unfold = _Unfold(b)

        for j in range(N):
            if not adjoint and not transition[:, j].any():
                continue  # a mode never entered: its moment is zero, nothing to test
            tested = unfold(vectors[j * bb : (j + 1) * bb, 1])
            lowest = float(np.linalg.eigvalsh(tested).min()) if np.all(np.isfinite(tested)) else -1.0
            if not lowest > 0.0:
                raise UnstableClosedLoopError(
                    "the jump loop is not mean-square stable (the coupled Lyapunov equations driven by the identity "
                    f"have no positive definite solution: smallest eigenvalue {lowest:.3g}): it has no stationary "
                    "variance"
                )
        for j in range(N):
            solution[j][np.ix_(block, block)] = unfold(vectors[j * bb : (j + 1) * bb, 0])
    return solution


class _Unfold:
    """A symmetric ``(b, b)`` matrix from its upper triangle (row-major), as :func:`coupled_lyapunov` keeps it."""

    def __init__(self, b: int):
        self.b, (self.rows, self.cols) = b, np.triu_indices(b)

    def __call__(self, values: NDArray) -> NDArray:
        square = np.zeros((self.b, self.b))
        square[self.rows, self.cols] = values
        square[self.cols, self.rows] = values
        return square


def mean_square_radius(transition: ArrayLike, systems: Sequence[NDArray]) -> float:
    r"""Spectral radius of :math:`\Sigma_j \mapsto \sum_i p_{ij} A_i \Sigma_i A_i^T`: below one, mean-square stable.

    A dense eigenvalue computation (``N n^2`` unknowns): for checks and small systems.

    Parameters
    ----------
    transition : array_like, shape (N, N)
        ``p_ij``.
    systems : sequence of ndarray, shape (n, n)
        :math:`A_i`.
    """
    P = np.asarray(transition, dtype=float)
    N, n = P.shape[0], systems[0].shape[0]
    operator = np.zeros((N * n * n, N * n * n))
    for i in range(N):
        kron = np.kron(systems[i], systems[i])
        for j in range(N):
            operator[j * n * n : (j + 1) * n * n, i * n * n : (i + 1) * n * n] = P[i, j] * kron
    return float(np.max(np.abs(np.linalg.eigvals(operator))))


def jump_variance(plant: JumpPlant, controller: Controller, *, include_noise: bool = True) -> NDArray:
    """Stationary variance of each residual with the delay jumping by the plant's chain (module docstring).

    Parameters
    ----------
    plant : JumpPlant
        The plant.
    controller : Controller
        Any linear controller (one realisation for every mode), or a mode-dependent one
        (:class:`ModeDependentLQG`: its realisation in each mode).
    include_noise : bool, optional
        True (default): the measured residual's, as :func:`simulate_markov_delay`'s
        ``residuals``; False: the true residual's, without measurement noise.

    Returns
    -------
    ndarray, shape (n_outputs,)
        Units squared.

    Raises
    ------
    UnstableClosedLoopError
        If the loop is not mean-square stable.
    """
    loops = _mode_loops(plant, controller)
    pi = plant.chain.stationary
    drives = [
        pi[i] * (loop.process_feed @ loop.W @ loop.process_feed.T + loop.noise_feed @ loop.V @ loop.noise_feed.T)
        for i, loop in enumerate(loops)
    ]
    # Blocks the loop keeps apart are uncorrelated: an output's variance is the sum of its blocks'.
    sigma = coupled_lyapunov(plant.chain.transition, [loop.A for loop in loops], drives)
    variance = sum(np.diag(loop.C @ s @ loop.C.T) for loop, s in zip(loops, sigma, strict=True))
    variance = np.asarray(variance, dtype=float).copy()
    if include_noise:
        variance += np.diag(plant.V)
    return variance


@dataclass(frozen=True)
class CoupledRiccatiSolution:
    """A verified solution of the coupled Riccati equations (module docstring).

    Attributes
    ----------
    X : tuple of ndarray
        :math:`X_i`, symmetric positive semi-definite, the cost of each mode (from the
        exact evaluation of the gains).
    gains : tuple of ndarray
        :math:`L_i`, shape (m, n): the command in mode ``i`` is ``L_i x``.
    residual : float
        Largest relative residual :math:`\\|X_i - \\mathcal{R}_i(X)\\|_F / \\|X_i\\|_F`.
    iterations : int
        Value iterations until the gains settled.
    """

    X: tuple[NDArray, ...]
    gains: tuple[NDArray, ...]
    residual: float
    iterations: int


def _riccati_step(A: NDArray, B: NDArray, Q: NDArray, R: NDArray, E: NDArray) -> tuple[NDArray, NDArray]:
    """One mode's Riccati map and gain for the expected next cost ``E``."""
    BE = B.T @ E
    gain = -np.linalg.solve(R + BE @ B, BE @ A)
    X = Q + A.T @ E @ A + (A.T @ E @ B) @ gain
    return 0.5 * (X + X.T), gain


def solve_coupled_riccati(
    plant: JumpPlant, *, rtol: float = 1e-8, max_iterations: int = 20000
) -> CoupledRiccatiSolution:
    """The mode-dependent regulator of a jump plant (module docstring), verified.

    Value iteration from :math:`X_i = C_i^T C_i` until the gains settle (the gains depend
    only on the blocks the commands reach, which settle at the loop's own rate, not the
    disturbance's); then the gains' exact cost from the coupled Lyapunov equations, at
    which the coupled Riccati residual must be below ``rtol``.

    Parameters
    ----------
    plant : JumpPlant
        The plant.
    rtol : float, optional
        Largest relative residual accepted. Default 1e-8.
    max_iterations : int, optional
        Value iterations allowed for the gains to settle. Default 20000.

    Returns
    -------
    CoupledRiccatiSolution

    Raises
    ------
    RiccatiError
        If the gains do not settle, the residual is above ``rtol``, or the regulated system
        is not mean-square stable.
    """
    A, B = plant.A, plant.B
    P = plant.chain.transition
    N = plant.chain.n_modes
    Q = [C.T @ C for C in plant.C]
    unit = float(np.linalg.norm(plant.C[0][:, plant.n_disturbance_states :], 2)) ** 2 or 1.0
    R = _RIDGE * unit * np.eye(plant.n_inputs)
    X = [q.copy() for q in Q]
    gains = [np.zeros((plant.n_inputs, plant.n_states)) for _ in range(N)]
    slots = (plant.n_states - plant.n_disturbance_states) // plant.n_inputs
    iteration = 0
    while iteration < max_iterations:
        iteration += 1
        steps = [_riccati_step(A, B, Q[i], R, sum(P[i, j] * X[j] for j in range(N))) for i in range(N)]
        new_gains = [g for _, g in steps]
        X = [x for x, _ in steps]
        scale = max(max(np.linalg.norm(g) for g in new_gains), np.finfo(float).tiny)
        change = max(np.linalg.norm(g - h) for g, h in zip(new_gains, gains, strict=True)) / scale
        gains = new_gains
        # A command reaches the cost only after its slots have shifted through: no gain is
        # final before then (before, a zero gain can repeat itself).
        if iteration > slots + 1 and change < 1e-13:
            break
    if change >= 1e-13:
        raise RiccatiError(
            "the coupled Riccati equations have no verified solution",
            [("value iteration", f"the gains did not settle in {max_iterations} iterations")],
        )
    # The exact cost of these gains, X_i = Q_i + L_i' R L_i + (A + B L_i)' E_i (A + B L_i), and the
    # regulated system's mean-square radius, from the adjoint coupled Lyapunov equations.
    closed = [A + B @ g for g in gains]
    try:
        X = coupled_lyapunov(P, closed, [Q[i] + gains[i].T @ R @ gains[i] for i in range(N)], adjoint=True)
    except UnstableClosedLoopError as error:
        raise RiccatiError(
            "the coupled Riccati equations have no verified solution",
            [("value iteration", f"its gains do not regulate the jump plant ({error})")],
        ) from error
    residual = 0.0
    for i in range(N):
        mapped, _ = _riccati_step(A, B, Q[i], R, sum(P[i, j] * X[j] for j in range(N)))
        scale = max(np.linalg.norm(X[i]), np.linalg.norm(Q[i]), np.finfo(float).tiny)
        residual = max(residual, float(np.linalg.norm(mapped - X[i]) / scale))
    lowest = min(float(np.linalg.eigvalsh(x).min()) for x in X)
    if lowest < -1e-8 * max(np.linalg.norm(x) for x in X):
        raise RiccatiError(
            "the coupled Riccati equations have no verified solution",
            [("value iteration", f"X is not positive semi-definite (eigenvalue {lowest:.3g})")],
        )
    if not residual <= rtol:
        raise RiccatiError(
            "the coupled Riccati equations have no verified solution",
            [("value iteration", f"relative residual {residual:.3g} exceeds rtol={rtol:.3g}")],
        )
    return CoupledRiccatiSolution(tuple(check.freeze(x) for x in X), tuple(check.freeze(g) for g in gains),
                                  residual, iteration)  # fmt: skip


@register_controller
class ModeDependentLQG:
    r"""The LQG for a delay that jumps, when each frame's mode is known (module docstring).

    Its state is the predicted plant state :math:`\tilde x_k`; in mode :math:`i` a step is

    .. math::

        \hat x_k = \tilde x_k + K (y_k - C_i \tilde x_k), \quad u_k = L_i \hat x_k, \quad
        \tilde x_{k+1} = A \hat x_k + B u_k,

    fused per mode into one product on :math:`[\tilde x_k, y_k]`, no allocation.
    :meth:`step_mode` takes the frame's mode; :meth:`step` uses :attr:`mode` (set it, or
    leave it at the chain's most frequent mode).

    Parameters
    ----------
    plant : JumpPlant
        The plant (its chain gives the modes).
    name : str, optional
        Label. Default ``"jump LQG"``.
    model : DisturbanceModel, optional
        The model the plant came from (kept for files and reports).

    Attributes
    ----------
    K : ndarray, shape (n, p)
        Kalman gain of the disturbance (zero on the command slots, which are known).
    regulator : CoupledRiccatiSolution
        The verified mode-dependent gains.
    """

    KIND: ClassVar[str] = "markov-lqg"
    REPLAYED: ClassVar[bool] = False  # a replay has no delay modes
    TUNED: ClassVar[bool] = False
    TRAINED: ClassVar[bool] = False

    def __init__(self, plant: JumpPlant, *, name: str = "jump LQG", model: DisturbanceModel | None = None):
        if not isinstance(plant, JumpPlant):
            raise ParameterError(f"plant must be a ttlqg.JumpPlant, got {type(plant).__name__}")
        self.plant, self.model, self.name = plant, model, name
        n, nd = plant.n_states, plant.n_disturbance_states
        base = StateSpace(plant.A[:nd, :nd], np.zeros((nd, plant.n_inputs)), plant.C[0][:, :nd],
                          np.zeros((plant.n_outputs, plant.n_inputs)), plant.W[:nd, :nd], plant.V)  # fmt: skip
        self.observer = solve_filter_dare(base)
        Pd = self.observer.P
        Cd = base.C
        K = np.zeros((n, plant.n_outputs))
        K[:nd] = np.linalg.lstsq(Cd @ Pd @ Cd.T + plant.V, Cd @ Pd, rcond=None)[0].T
        self.K = check.freeze(K)
        self.regulator = solve_coupled_riccati(plant)
        self.L = self.regulator.gains
        self.n_modes = plant.chain.n_modes
        self.mode = int(np.argmax(plant.chain.stationary))
        # Transport delay (whole frames, the index) -> mode: the nearest level.
        chain = plant.chain
        levels = chain.config.get("transport_delays")
        if not (isinstance(levels, list) and len(levels) == chain.n_modes):
            levels = [int(np.floor(d + 1e-9)) for d in chain.delays]
        levels = np.asarray(levels, dtype=float)
        self._transport_modes = np.abs(np.arange(int(levels.max()) + 2)[:, None] - levels[None, :]).argmin(axis=1)
        self._build()

    def _build(self) -> None:
        plant = self.plant
        n, p, m = plant.n_states, plant.n_outputs, plant.n_inputs
        q = max(p, m)
        self._n, self._p, self._m = n, p, m
        self._realisations = []
        fused_matrices, predictors = [], []
        for i in range(self.n_modes):
            update = np.eye(n) - self.K @ plant.C[i]
            closed = plant.A + plant.B @ self.L[i]
            realisation = ControllerStateSpace(closed @ update, closed @ self.K, self.L[i] @ update, self.L[i] @ self.K)
            self._realisations.append(realisation)
            fused = np.zeros((n + q, n + q))
            fused[:n, :n], fused[:n, n : n + p] = realisation.Ac, realisation.Bc
            fused[n : n + m, :n], fused[n : n + m, n : n + p] = realisation.Cc, realisation.Dc
            fused_matrices.append(check.freeze(fused))
            predictors.append(check.freeze(np.vstack([closed, self.L[i]])))
        self._fused = tuple(fused_matrices)
        self._predictors = tuple(predictors)
        self._buffers = (np.zeros(n + q), np.zeros(n + q))
        self._phase = 0
        self._commands = []
        for index in (0, 1):
            view = self._buffers[1 - index][n : n + m]
            view.setflags(write=False)
            self._commands.append(view)

    @classmethod
    def from_model(cls, model: DisturbanceModel, chain: MarkovDelay, **options: Any) -> ModeDependentLQG:
        """The controller on ``JumpPlant.from_model(model, chain)``, keeping the model."""
        return cls(JumpPlant.from_model(model, chain), model=model, **options)

    @classmethod
    def design(cls, inputs: DesignInputs) -> ModeDependentLQG:
        """On the inputs' model and delay chain (both required)."""
        return cls.from_model(inputs.require("model", cls.KIND), inputs.require("delay_chain", cls.KIND))

    def parameters(self) -> dict[str, Any]:
        """The controller file's parameters: the model and the chain (the gains follow from them).

        Raises
        ------
        ParameterError
            Built from a plant alone (no model to write).
        """
        if self.model is None:
            raise ParameterError(
                "this mode-dependent LQG was built from a plant alone: a controller file holds the model and the "
                "chain (build it with ModeDependentLQG.from_model(model, chain))"
            )
        return {"model": self.model.to_dict(), "chain": self.plant.chain.to_dict()}

    @classmethod
    def from_parameters(cls, parameters: Mapping[str, Any], *, delay: int, fs: float) -> ModeDependentLQG:
        """Design on the file's model and chain; the model must be for ``fs``."""
        check_parameters(parameters, cls.KIND, ("model", "chain"))
        model = DisturbanceModel.from_dict(parameters["model"])
        if not np.isclose(model.fs, fs):
            raise ParameterError(f"the model's fs {model.fs:g} Hz differs from the file's {fs:g} Hz")
        return cls.from_model(model, MarkovDelay.from_dict(parameters["chain"]))

    def mode_for(self, transport: int) -> int:
        """The mode of an exposure whose newest landed command is ``transport`` frames old (the nearest level).

        The levels are the chain's ``config["transport_delays"]`` where it was estimated from
        timestamps (its delays may be offset by a base delay), else each delay's whole frames.
        """
        return int(self._transport_modes[min(max(int(transport), 0), self._transport_modes.size - 1)])

    @property
    def n_inputs(self) -> int:
        """Commands."""
        return self._m

    @property
    def n_measurements(self) -> int:
        """Measurements."""
        return self._p

    def reset(self) -> None:
        """Zero the predicted state (and so the commands it holds)."""
        for buffer in self._buffers:
            buffer[:] = 0.0
        self._phase = 0

    def mode_state_space(self, mode: int) -> ControllerStateSpace:
        """The realisation in mode ``mode``: state :math:`\\tilde x_k` (class docstring)."""
        r = self._realisations[mode]
        return ControllerStateSpace(r.Ac.copy(), r.Bc.copy(), r.Cc.copy(), r.Dc.copy())

    def state_space(self) -> ControllerStateSpace:
        """The realisation in the current :attr:`mode`."""
        return self.mode_state_space(self.mode)

    def step_mode(self, y: NDArray, mode: int) -> NDArray:
        """Return ``u_k`` for ``y_k`` measured in delay mode ``mode`` (a read-only view, valid until the next call).

        Raises
        ------
        ParameterError
            ``mode`` not an integer in ``0 .. n_modes - 1`` (``-1``, "no mode" in a mode
            sequence, is not a mode a measured frame can be stepped in).
        ShapeError
            ``y`` without one value per measured axis.
        """
        integer = isinstance(mode, int | np.integer) and not isinstance(mode, bool | np.bool_)
        if not (integer and 0 <= mode < len(self._fused)):
            none = integer and mode == -1
            hint = " (-1 marks a frame without a mode: step() steps in the current mode)" if none else ""
            last = len(self._fused) - 1
            raise ParameterError(f"mode must be a delay mode 0..{last} of the chain, got {mode!r}{hint}")
        if np.shape(y) != (self._p,):  # assigned into the state, a (1,) would be spread over every axis
            raise ShapeError(f"y must have shape ({self._p},), one value per measured axis, got shape {np.shape(y)}")
        source, target = self._buffers[self._phase], self._buffers[1 - self._phase]
        source[self._n : self._n + self._p] = y
        np.dot(self._fused[mode], source, out=target)
        command = self._commands[self._phase]
        self._phase ^= 1
        return command

    def step(self, y: NDArray) -> NDArray:
        """:meth:`step_mode` in the current :attr:`mode`."""
        return self.step_mode(y, self.mode)

    __call__ = step

    def predict(self) -> NDArray:
        """A dropped frame: the time update in the current mode; the command for that frame."""
        source, target = self._buffers[self._phase], self._buffers[1 - self._phase]
        np.dot(self._predictors[self.mode], source[: self._n], out=target[: self._n + self._m])
        command = self._commands[self._phase]
        self._phase ^= 1
        return command

    def __repr__(self) -> str:
        return f"ModeDependentLQG(name={self.name!r}, chain={self.plant.chain!r})"


@dataclass(frozen=True)
class ModeIndependentDesign:
    """The mode-independent LQG found by :func:`mode_independent_lqg`.

    Attributes
    ----------
    controller : LQG
        The design: an ordinary LQG on the model with ``noise_share`` added to each axis's
        measurement noise, at ``delay`` (its file holds that design model).
    delay : float
        Design delay, frames.
    noise_share : float
        Added design noise variance, as a share of each axis's disturbance variance.
    variance : float
        Its jump variance, summed over the axes (units squared, true residual).
    evaluated : int
        Designs evaluated by the search.
    """

    controller: LQG
    delay: float
    noise_share: float
    variance: float
    evaluated: int


_NOISE_SHARES = (0.0, *np.logspace(-6, 0, 13))
"""The design-noise grid of the mode-independent search (share of the disturbance variance)."""


def design_noise_model(model: DisturbanceModel, share: float, *, signal: NDArray | None = None) -> DisturbanceModel:
    """``model`` with ``share`` of each axis's disturbance variance added to its measurement noise variance.

    The design knob of :func:`mode_independent_lqg`: more design noise, a slower and
    more delay-tolerant estimator. ``share = 0`` returns ``model``.

    Parameters
    ----------
    model : DisturbanceModel
        The model.
    share : float
        Added noise variance as a share of each axis's disturbance variance, ``>= 0``.
    signal : ndarray, shape (n_axes,), optional
        Each axis's disturbance variance, units squared (saves computing it again in a search).

    Raises
    ------
    ParameterError
        A negative share, or (for a positive one) a model with a residual (its noise is in its
        innovations).
    """
    share = check.positive(share, "share", allow_zero=True)
    if share == 0.0:
        return model
    if any(axis.residual is not None for axis in model.axes):
        raise ParameterError("a model with a residual keeps its noise in its innovations: no design noise can be added")
    if signal is None:
        signal = _axis_signal(model)
    axes = tuple(dataclasses.replace(axis, noise_sigma=float(np.sqrt(axis.noise_sigma**2 + share * signal[i])))
                 for i, axis in enumerate(model.axes))  # fmt: skip
    config = {**model.config, "design_noise_share": share}
    return dataclasses.replace(model, axes=axes, config=config)


def _axis_signal(model: DisturbanceModel) -> NDArray:
    """Each model axis's disturbance variance without its noise, units squared (in the model's own axes)."""
    own = dataclasses.replace(model, mixing=None).to_statespace(0)
    return own.output_variance() - np.diag(own.V)


def mode_independent_lqg(
    model: DisturbanceModel, chain: MarkovDelay, *, tolerance: float = 1e-3, name: str = "mode-independent LQG"
) -> ModeIndependentDesign:
    """The LQG that does best on the jumping delay without seeing the mode (module docstring).

    The family: an LQG designed for one delay ``d`` between the shortest and the longest
    mode, on the model with design noise added (:func:`design_noise_model`, share ``s``):
    ``s = 0`` and the modes' and mean delays are the fixed-delay designs, so the best
    of the family is never worse than the best of those. The search: every ``s`` of a
    log grid (0, 1e-6 .. 1) at the modes' and mean delays; then, from the best two
    pairs, a bounded search over ``d``; then one over ``log s``. The cost is the summed
    residual variance of :func:`jump_variance` (mean-square unstable designs cost inf).

    Parameters
    ----------
    model : DisturbanceModel
        The disturbance model.
    chain : MarkovDelay
        The delay modes.
    tolerance : float, optional
        Design-delay tolerance of the search, frames. Default 1e-3.
    name : str, optional
        The controller's label.

    Returns
    -------
    ModeIndependentDesign

    Raises
    ------
    UnstableClosedLoopError
        If no design of the family is mean-square stable.
    """
    plant = JumpPlant.from_model(model, chain)
    shares = _NOISE_SHARES if all(axis.residual is None for axis in model.axes) else (0.0,)
    signal = None if len(shares) == 1 else _axis_signal(model)
    cache: dict[tuple[float, float], tuple[float, LQG | None]] = {}

    def cost(delay: float, share: float) -> float:
        key = (round(float(delay), 9), float(share))
        if key not in cache:
            try:
                controller = LQG.from_model(design_noise_model(model, key[1], signal=signal), key[0], name=name)
                cache[key] = (float(jump_variance(plant, controller, include_noise=False).sum()), controller)
            except (UnstableClosedLoopError, RiccatiError):
                cache[key] = (np.inf, None)
        return cache[key][0]

    low, high = chain.delays[0], chain.delays[-1]
    for share in shares:
        for delay in dict.fromkeys((*chain.delays, chain.mean_delay)):
            cost(delay, share)
    ranked = sorted(cache, key=lambda key: cache[key][0])
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        # Brent's parabolic step through an unstable (inf) design is nan; it falls back to golden sections.
        warnings.simplefilter("ignore", RuntimeWarning)
        for delay, share in ranked[:2]:
            if high > low and np.isfinite(cache[(delay, share)][0]):
                scipy.optimize.minimize_scalar(lambda d, share=share: cost(d, share), bounds=(low, high),
                                               method="bounded", options={"xatol": tolerance})  # fmt: skip
        (delay, share), (best, controller) = min(cache.items(), key=lambda item: item[1][0])
        if share > 0.0 and len(shares) > 1:
            log_share = np.log10(share)
            scipy.optimize.minimize_scalar(lambda e: cost(delay, 10.0**e), bounds=(log_share - 0.5, log_share + 0.5),
                                           method="bounded", options={"xatol": 0.02})  # fmt: skip
            (delay, share), (best, controller) = min(cache.items(), key=lambda item: item[1][0])
    if controller is None or not np.isfinite(best):
        raise UnstableClosedLoopError(
            f"no LQG designed for a delay in [{low:g}, {high:g}] with design noise up to the disturbance's variance is "
            "mean-square stable on this delay chain"
        )
    return ModeIndependentDesign(controller, float(delay), float(share), float(best), len(cache))


def simulate_markov_delay(
    plant: JumpPlant,
    controllers: Mapping[str, Controller],
    n_steps: int,
    seed: int | np.random.Generator | None = None,
    *,
    modes: ArrayLike | None = None,
) -> tuple[dict[str, Any], NDArray]:
    r"""Run every controller on the same disturbance, noise and delay-mode sequence.

    At frame ``k`` in mode :math:`\theta_k` the exposure sees the command blend of that
    mode's delay, :math:`y_k = C_{\theta_k} x_k + v_k`; a mode-dependent controller
    (one with ``step_mode``) is told :math:`\theta_k`, any other sees only :math:`y_k`.

    Parameters
    ----------
    plant : JumpPlant
        The plant.
    controllers : mapping of str to Controller
        Controllers by name; each is reset before its run.
    n_steps : int
        Frames.
    seed : int or numpy.random.Generator, optional
        Source of the noise, the initial state (stationary) and the modes.
    modes : array_like of int, optional
        The mode sequence to use (indices into the chain's delays), instead of one drawn
        from the chain.

    Returns
    -------
    results : dict of str to SimulationResult
        In the order of ``controllers``.
    modes : ndarray of int, shape (n_steps,)
        The modes of the run.
    """
    if not isinstance(plant, JumpPlant):
        raise ParameterError(f"plant must be a ttlqg.JumpPlant, got {type(plant).__name__}")
    n_steps = check.frame_count(n_steps, "n_steps", minimum=1)
    if not isinstance(controllers, Mapping) or not controllers:
        raise ParameterError("controllers must be a non-empty mapping from name to controller")
    for name, controller in controllers.items():
        if not isinstance(controller, Controller) and not hasattr(controller, "step_mode"):
            raise ParameterError(f"controller {name!r} must be a controller, got {type(controller).__name__}")
        if controller.n_inputs != plant.n_inputs or controller.n_measurements != plant.n_outputs:
            raise ShapeError(f"controller {name!r} must take {plant.n_outputs} measurement(s) and return "
                             f"{plant.n_inputs} command(s)")  # fmt: skip
    rng = np.random.default_rng(seed)
    if modes is None:
        sequence = plant.chain.sample(n_steps, rng)
    else:
        sequence = np.asarray(modes)
        if sequence.shape != (n_steps,) or not np.issubdtype(sequence.dtype, np.integer):
            raise ShapeError(f"modes must be {n_steps} mode indices, got shape {sequence.shape}")
        if sequence.min() < 0 or sequence.max() >= plant.chain.n_modes:
            raise ParameterError(f"modes must be indices in 0..{plant.chain.n_modes - 1}")
    nd, n, m, p = plant.n_disturbance_states, plant.n_states, plant.n_inputs, plant.n_outputs
    Ad, Wd = plant.A[:nd, :nd], plant.W[:nd, :nd]
    x = covariance_factor(scipy.linalg.solve_discrete_lyapunov(Ad, Wd), drop_null=False) @ rng.standard_normal(nd)
    process = rng.standard_normal((n_steps, nd)) @ covariance_factor(Wd, drop_null=False).T
    noise = rng.standard_normal((n_steps, p)) @ covariance_factor(plant.V, drop_null=False).T
    states = np.empty((n_steps, nd))
    for k in range(n_steps):
        states[k] = x
        x = Ad @ x + process[k]
    disturbance_part = states @ plant.C[0][:, :nd].T
    command_parts = [C[:, nd:] for C in plant.C]
    results: dict[str, Any] = {}
    for name, controller in controllers.items():
        controller.reset()
        modal = hasattr(controller, "step_mode")
        buffer = np.zeros(n - nd)  # [u_{k-1}, ..., u_{k-s}]
        residuals = np.empty((n_steps, p))
        commands = np.empty((n_steps, m))
        for k in range(n_steps):
            mode = sequence[k]
            true = disturbance_part[k] + command_parts[mode] @ buffer
            y = true + noise[k]
            residuals[k] = y
            u = controller.step_mode(y, mode) if modal else controller.step(y)
            commands[k] = u
            buffer[m:] = buffer[:-m]
            buffer[:m] = u
        results[name] = SimulationResult(name, residuals, commands, residuals - noise)
    return results, sequence


def replay_markov_delay(
    open_loop: ArrayLike,
    controllers: Mapping[str, Controller],
    chain: MarkovDelay,
    modes: ArrayLike | None = None,
    *,
    seed: int | np.random.Generator | None = None,
) -> tuple[dict[str, Any], NDArray]:
    r"""Close the loop on a recorded open-loop series with a delay that jumps: :math:`y_k = ol_k + a_k`.

    :math:`a_k` is the command frame ``k`` sees in its mode :math:`\theta_k`: for delay
    ``d + alpha``, :math:`(1 - \alpha) u_{k-d} + \alpha u_{k-d-1}` (commands before the
    first are zero), as :func:`ttlqg.replay` does for one delay. A mode-dependent
    controller (one with ``step_mode``) is told :math:`\theta_k`.

    Parameters
    ----------
    open_loop : array_like, shape (n_samples, n_axes)
        Open-loop (or pseudo-open-loop) measurements, units.
    controllers : mapping of str to Controller
        Controllers by name; each is reset first.
    chain : MarkovDelay
        The delay modes.
    modes : array_like of int, shape (n_samples,), optional
        The mode of each frame (for example from the run's timestamps,
        :func:`ttlqg.realtime.transport_delays`); default: drawn from ``chain``.
    seed : int or numpy.random.Generator, optional
        Source of the drawn modes.

    Returns
    -------
    results : dict of str to SimulationResult
        In the order of ``controllers``.
    modes : ndarray of int, shape (n_samples,)
    """
    data = check.as_series(open_loop, "open_loop", min_length=1)
    n_samples, n_axes = data.shape
    if not isinstance(chain, MarkovDelay):
        raise ParameterError(f"chain must be a ttlqg.MarkovDelay, got {type(chain).__name__}")
    if not isinstance(controllers, Mapping) or not controllers:
        raise ParameterError("controllers must be a non-empty mapping from name to controller")
    deepest = max(split_delay(d)[0] + 1 for d in chain.delays)
    if n_samples - deepest < MIN_ACTING_SAMPLES:
        raise ShapeError(f"open_loop has {n_samples} samples: a replay needs at least {MIN_ACTING_SAMPLES} that a "
                         "command acts on")  # fmt: skip
    sequence = chain.sample(n_samples, seed) if modes is None else np.asarray(modes)
    if sequence.shape != (n_samples,) or not np.issubdtype(sequence.dtype, np.integer):
        raise ShapeError(f"modes must be {n_samples} mode indices, got shape {sequence.shape}")
    if sequence.min() < 0 or sequence.max() >= chain.n_modes:
        raise ParameterError(f"modes must be indices in 0..{chain.n_modes - 1}")
    for name, controller in controllers.items():
        if controller.n_inputs != n_axes or controller.n_measurements != n_axes:
            raise ShapeError(f"controller {name!r} must take and return {n_axes} value(s) to match open_loop")
    taps = [split_delay(d) for d in chain.delays]
    results: dict[str, Any] = {}
    for name, controller in controllers.items():
        controller.reset()
        modal = hasattr(controller, "step_mode")
        residuals = np.empty((n_samples, n_axes))
        commands = np.zeros((n_samples, n_axes))
        for k in range(n_samples):
            mode = sequence[k]
            d, alpha = taps[mode]
            y = residuals[k]
            y[:] = data[k]
            if k >= d:
                y += (1.0 - alpha) * commands[k - d]
            if alpha and k > d:
                y += alpha * commands[k - d - 1]
            commands[k] = controller.step_mode(y, mode) if modal else controller.step(y)
        results[name] = SimulationResult(name, residuals, commands, None)
    return results, sequence


@dataclass(frozen=True, eq=False)
class MarkovDelayComparison(Document):
    r"""Fixed-delay and jump-aware LQGs on one jumping delay: analytic (and simulated) variances.

    Attributes
    ----------
    chain : MarkovDelay
        The delay modes.
    names : tuple of str
        The controllers: ``"fixed d=..."`` for each mode and the mean delay,
        ``"mode-independent"`` (its design delay in ``design_delays``), ``"mode-dependent"``.
    design_delays : tuple of float
        Each controller's design delay (NaN for the mode-dependent one and the integrator).
    design_noise : tuple of float
        Each controller's added design noise (:func:`design_noise_model`; NaN where none applies).
    analytic : ndarray, shape (n_controllers, n_axes)
        :func:`jump_variance` per axis, units squared (true residual, no noise).
    bound : ndarray, shape (n_axes,)
        A lower bound on the variance of any causal controller, even one told every future
        mode: :math:`\sum_i \pi_i e(\lfloor d_i \rfloor)`, with :math:`e(h)` the
        ``h``-frame prediction error of the disturbance from its noisy measurements (the
        LQG's variance at whole delay ``h``). The exposure in mode ``i`` sees no command
        newer than :math:`u_{k - \lfloor d_i \rfloor}`, and the mode does not depend on the
        disturbance.
    simulated : ndarray or None, shape (n_controllers, n_axes)
        The same from one run of :func:`simulate_markov_delay` on shared noise and modes.
    simulated_stderr : ndarray or None
        The simulated values' standard error (batch means).
    n_steps : int
        Frames simulated (0: none).
    """

    SCHEMA: ClassVar[str] = "ttlqg.markov_delay_comparison"
    WHAT: ClassVar[str] = "Markov delay comparison"

    chain: MarkovDelay
    names: tuple[str, ...]
    design_delays: tuple[float, ...]
    design_noise: tuple[float, ...]
    analytic: NDArray
    bound: NDArray
    simulated: NDArray | None = None
    simulated_stderr: NDArray | None = None
    n_steps: int = 0

    @property
    def best_fixed(self) -> int:
        """Row of the best fixed-delay design (summed over axes)."""
        rows = [i for i, name in enumerate(self.names) if name.startswith("fixed")]
        return min(rows, key=lambda i: float(self.analytic[i].sum()))

    def gain(self, name: str) -> float:
        """``1 - variance(name) / variance(best fixed)``, summed over axes (analytic)."""
        row = self.names.index(name)
        return 1.0 - float(self.analytic[row].sum() / self.analytic[self.best_fixed].sum())

    def to_dict(self) -> dict[str, Any]:
        """Header and every field."""
        return {**self.header(), "chain": self.chain.to_dict(), "names": list(self.names),
                "design_delays": list(self.design_delays), "design_noise": list(self.design_noise),
                "analytic": self.analytic, "bound": self.bound,
                "simulated": self.simulated, "simulated_stderr": self.simulated_stderr,
                "n_steps": self.n_steps}  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MarkovDelayComparison:
        """Build from :meth:`to_dict` output (or a file's)."""
        cls.check(data)
        optional = {key: None if data.get(key) is None else as_array(data[key], key, ndim=2)
                    for key in ("simulated", "simulated_stderr")}  # fmt: skip
        return cls(MarkovDelay.from_dict(data["chain"]), tuple(str(n) for n in data["names"]),
                   tuple(float(d) for d in data["design_delays"]), tuple(float(d) for d in data["design_noise"]),
                   as_array(data["analytic"], "analytic", ndim=2), as_array(data["bound"], "bound", ndim=1),
                   optional["simulated"], optional["simulated_stderr"], int(data.get("n_steps", 0)))  # fmt: skip


def jump_designs(model: DisturbanceModel, plant: JumpPlant) -> dict[str, tuple[Any, float, float]]:
    """The designs compared on a jumping delay, by name: ``(controller, design delay, design noise)``.

    The LQG for each mode's delay and for the mean delay (``"fixed d=..."``), the
    mode-independent LQG (left out when no design of its family is mean-square stable),
    the mode-dependent LQG and the best integrator on the chain (NaN delay and noise:
    neither applies). :func:`compare_markov_delay` and ``ttlqg tune --delay-model`` use the
    same set.

    Parameters
    ----------
    model : DisturbanceModel
        The disturbance model.
    plant : JumpPlant
        ``JumpPlant.from_model(model, chain)``.
    """
    chain = plant.chain
    nan = float("nan")
    designs: dict[str, tuple[Any, float, float]] = {}
    for delay in dict.fromkeys((*chain.delays, round(chain.mean_delay, 6))):
        designs[f"fixed d={delay:g}"] = (LQG.from_model(model, delay), float(delay), 0.0)
    try:
        independent = mode_independent_lqg(model, chain)
        designs["mode-independent"] = (independent.controller, independent.delay, independent.noise_share)
    except UnstableClosedLoopError:
        pass  # no design of the family is mean-square stable: the row is left out (and said, by its absence)
    designs["mode-dependent"] = (ModeDependentLQG(plant, model=model), nan, nan)
    designs["integrator"] = (best_jump_integrator(plant), nan, nan)
    return designs


def compare_markov_delay(
    model: DisturbanceModel,
    chain: MarkovDelay,
    *,
    n_steps: int = 0,
    seed: int | None = 0,
    batch: int = 2000,
) -> MarkovDelayComparison:
    """Fixed-delay designs (each mode, the mean delay), the mode-independent and the mode-dependent LQG.

    Parameters
    ----------
    model : DisturbanceModel
        The disturbance model.
    chain : MarkovDelay
        The delay modes.
    n_steps : int, optional
        Frames to simulate as well (0, default: analytic only).
    seed : int, optional
        Seed of the simulation.
    batch : int, optional
        Batch length of the simulated standard error, frames.

    Returns
    -------
    MarkovDelayComparison
    """
    plant = JumpPlant.from_model(model, chain)
    designs = jump_designs(model, plant)
    analytic = []
    for controller, _, _ in designs.values():
        try:
            analytic.append(jump_variance(plant, controller, include_noise=False))
        except UnstableClosedLoopError:
            analytic.append(np.full(plant.n_outputs, np.inf))
    horizon = {h: prediction_error(model, h) for h in {split_delay(d)[0] for d in chain.delays}}
    bound = sum(p * horizon[split_delay(d)[0]] for p, d in zip(chain.stationary, chain.delays, strict=True))
    simulated = stderr = None
    n_steps = check.frame_count(n_steps, "n_steps")
    if n_steps:
        stable = {
            name: c for (name, (c, _, _)), a in zip(designs.items(), analytic, strict=True) if np.all(np.isfinite(a))
        }
        runs, _ = simulate_markov_delay(plant, stable, n_steps, seed)
        simulated = np.full((len(designs), plant.n_outputs), np.nan)
        stderr = np.full_like(simulated, np.nan)
        for row, name in enumerate(designs):
            if name in runs:
                squares = runs[name].noiseless_residuals ** 2
                simulated[row] = squares.mean(axis=0)
                stderr[row] = _batch_stderr(squares, batch)
    delays = tuple(d for _, d, _ in designs.values())
    noise = tuple(s for _, _, s in designs.values())
    return MarkovDelayComparison(chain, tuple(designs), delays, noise, np.array(analytic), np.asarray(bound),
                                 simulated, stderr, n_steps)  # fmt: skip


def prediction_error(model: DisturbanceModel, horizon: int) -> NDArray:
    """Each axis's ``horizon``-frame prediction error variance from the noisy measurements, units squared.

    The LQG's true-residual variance at whole delay ``horizon``: its regulator is deadbeat,
    so the command that lands is the conditional mean ``horizon`` frames ahead.

    Parameters
    ----------
    model : DisturbanceModel
        The disturbance model.
    horizon : int
        Frames ahead, ``>= 1``.
    """
    plant = model.to_statespace(horizon)
    return predicted_variance(plant, LQG(plant), include_noise=False)


def best_jump_integrator(plant: JumpPlant) -> Integrator:
    """The integrator whose gain (one for all axes) gives the lowest jump variance: a reference row.

    Parameters
    ----------
    plant : JumpPlant
        The plant.
    """

    def cost(gain: float) -> float:
        try:
            return float(jump_variance(plant, Integrator(gain, n_inputs=plant.n_inputs), include_noise=False).sum())
        except UnstableClosedLoopError:
            return np.inf

    # A grid first (unstable gains cost inf, which a bracketing search cannot cross), then
    # a bounded search between the best point's neighbours.
    grid = np.geomspace(1e-3, 1.0, 31)
    costs = [cost(g) for g in grid]
    best = int(np.argmin(costs))
    if np.isfinite(costs[best]):
        low, high = grid[max(best - 1, 0)], grid[min(best + 1, len(grid) - 1)]
        refined = scipy.optimize.minimize_scalar(cost, bounds=(low, high), method="bounded", options={"xatol": 1e-4})
        gain = float(refined.x) if refined.fun <= costs[best] else float(grid[best])
    else:
        gain = float(grid[0])
    return Integrator(gain, n_inputs=plant.n_inputs)


def _batch_stderr(squares: NDArray, batch: int) -> NDArray:
    """Standard error of a mean of correlated squares by batch means (at least 10 batches)."""
    n = squares.shape[0]
    batch = max(1, min(int(batch), n // 10))
    n_batches = n // batch
    means = squares[: n_batches * batch].reshape(n_batches, batch, -1).mean(axis=1)
    return means.std(axis=0, ddof=1) / np.sqrt(n_batches)
