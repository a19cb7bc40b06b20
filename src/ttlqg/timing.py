r"""The real frame times: an LQG that steps by each frame's measured interval, and loops simulated with them.

A real loop's frames are not on the grid a discrete model assumes: exposures start late
when the host stalls, a frame is dropped now and then. With the continuous-time form of
the disturbance (:mod:`ttlqg.continuous`) the plant over each frame is exact whatever its
interval ``dt_k``:

.. math::

    x_k = \Phi(dt_k)\, x_{k-1} + w_k, \quad w_k \sim \mathcal N(0, Q(dt_k)), \qquad
    y_k = C x_k + u_{k-d} + v_k,

(with the frame's average as a state for an exposure-averaging sensor), and the command
computed at frame ``k`` still acts on frame ``k + d``: delays are counted in frames.

**The timing-aware LQG** (:class:`TimingAwareLQG`). Its estimate advances by the measured
interval, :math:`\tilde x_k = \Phi(dt_k) \hat x_{k-1}`, and is updated with the gain for
that interval, :math:`\hat x_k = \tilde x_k + K(dt_k)(y_k - u_{k-d} - C \tilde x_k)`; a
dropped frame is the time update alone. Its command cancels the disturbance's prediction
``d`` frames ahead, :math:`u_k = -C\,\Phi(T)^d \hat x_k` (the next intervals are not
known when the command is computed; the nominal one is their expectation to first
order; ``interval_law`` gives their distribution, and then the prediction averages the
transition over it, :math:`E[\Phi(dt)]^d`, the optimal prediction for independent
intervals). Two gain laws:

- ``gains="table"`` (default, for real time): :math:`K(dt)` is the gain of one step of
  length ``dt`` from the steady posterior covariance :math:`P^+` of the nominal rate,
  :math:`P^-(dt) = \Phi(dt) P^+ \Phi(dt)^T + Q(dt)`,
  :math:`K = P^- C^T (C P^- C^T + V)^{-1}`; the whole step (estimate and command) is one
  fused matrix per interval, tabulated on a grid of intervals (1% of the period apart,
  up to :data:`TABLE_SPAN` periods) and interpolated linearly: a frame costs two small
  matrix-vector products, not a Riccati step. Intervals off the table are computed
  exactly when they occur.
- ``gains="exact"``: the Kalman filter's own time-varying Riccati recursion, frame by
  frame: the optimal estimator for the intervals that occurred, and the reference the
  table is measured against (:func:`timed_variance`).

At the nominal interval the table's gain is the steady-state gain, so on a regular grid
the controller is the fixed-rate LQG (in other coordinates) to rounding.

**Analytic variance** (:func:`timed_variance`): the closed loop along a given timing
sequence is a linear time-varying system; its state covariance is propagated frame by
frame, exactly, for the timing-aware LQG and for the fixed-rate :class:`ttlqg.LQG`
(which steps by its own period whatever the timestamps say, and takes its time update on
a drop). :func:`ttlqg.simulate_timed` (:mod:`ttlqg.simulate`) is the Monte Carlo of the same loop.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from . import _validation as check
from .continuous import ContinuousModel, van_loan
from .controllers import LQG, Controller, ControllerStateSpace
from .disturbance import DisturbanceModel
from .errors import ParameterError, ShapeError

__all__ = [
    "FrameTiming",
    "TimedPlant",
    "TimingAwareLQG",
    "timed_variance",
    "TABLE_RESOLUTION",
    "TABLE_SPAN",
]

TABLE_RESOLUTION = 0.01
"""Spacing of the gain table's intervals, as a fraction of the nominal period."""

TABLE_SPAN = 4.0
"""Longest interval the gain table holds, in nominal periods (longer ones are computed when they occur)."""

CACHE_BYTES = 64 * 2**20
"""Most memory a TimedPlant's cache of per-interval matrices holds (bytes)."""

LAW_POINTS = 256
"""Quantiles of an interval law that stand for it in the command's averaged prediction."""


@dataclass(frozen=True)
class FrameTiming:
    """When each frame's exposure started, relative to the previous one, and whether the loop saw it.

    Attributes
    ----------
    intervals : ndarray, shape (n_frames,)
        Seconds from the previous frame's exposure start to this one's (the first is the
        nominal period).
    dropped : ndarray of bool, shape (n_frames,)
        True for a frame that was exposed but whose measurement never reached the
        controller (time passes, no update).
    nominal : float
        The nominal period in seconds.
    """

    intervals: NDArray
    dropped: NDArray
    nominal: float

    def __post_init__(self) -> None:
        intervals = check.as_finite(self.intervals, "intervals").reshape(-1)
        if intervals.size < 1 or np.any(intervals <= 0):
            raise ParameterError("intervals must be a non-empty array of positive seconds")
        dropped = np.asarray(self.dropped, dtype=bool).reshape(-1)
        if dropped.shape != intervals.shape:
            raise ShapeError(f"dropped must have shape {intervals.shape}, got {dropped.shape}")
        object.__setattr__(self, "intervals", check.freeze(intervals))
        object.__setattr__(self, "dropped", check.freeze(dropped))
        object.__setattr__(self, "nominal", check.positive(self.nominal, "nominal"))

    @property
    def n_frames(self) -> int:
        """Number of frames."""
        return int(self.intervals.size)

    @classmethod
    def regular(cls, n_frames: int, fs: float) -> FrameTiming:
        """Every frame on the grid of ``fs`` Hz, none dropped."""
        n = check.frame_count(n_frames, "n_frames", minimum=1)
        period = 1.0 / check.positive(fs, "fs")
        return cls(np.full(n, period), np.zeros(n, dtype=bool), period)

    @classmethod
    def jittered(
        cls,
        n_frames: int,
        fs: float,
        jitter: float,
        drop_rate: float = 0.0,
        seed: int | np.random.Generator | None = None,
    ) -> FrameTiming:
        """Independent intervals, Gaussian with a standard deviation of ``jitter`` periods, and random drops.

        Parameters
        ----------
        n_frames : int
            Number of frames.
        fs : float
            Nominal frame rate in Hz.
        jitter : float
            Standard deviation of each interval, as a fraction of the period (0.2: 20%);
            intervals are kept above 5% of the period.
        drop_rate : float, optional
            Probability that a frame is dropped, independently. Default 0.
        seed : int or numpy.random.Generator, optional
            Source of the draws.
        """
        n = check.frame_count(n_frames, "n_frames", minimum=1)
        period = 1.0 / check.positive(fs, "fs")
        jitter = check.positive(jitter, "jitter", allow_zero=True)
        drop_rate = _drop_rate(drop_rate)
        rng = np.random.default_rng(seed)
        intervals = period * np.maximum(1.0 + jitter * rng.standard_normal(n), 0.05)
        return cls._drawn(intervals, drop_rate, rng, period)

    @classmethod
    def resampled(
        cls,
        measured: ArrayLike,
        n_frames: int,
        fs: float,
        drop_rate: float = 0.0,
        seed: int | np.random.Generator | None = None,
    ) -> FrameTiming:
        """Intervals drawn (with replacement) from measured ones: a real host's stall distribution.

        Parameters
        ----------
        measured : array_like
            Measured frame intervals in seconds (for example the differences of a run's
            exposure start times).
        n_frames, fs, drop_rate, seed
            As :meth:`jittered`.
        """
        pool = check.as_finite(measured, "measured").reshape(-1)
        if pool.size < 2 or np.any(pool <= 0):
            raise ParameterError("measured must hold at least two positive intervals (seconds)")
        n = check.frame_count(n_frames, "n_frames", minimum=1)
        period = 1.0 / check.positive(fs, "fs")
        drop_rate = _drop_rate(drop_rate)
        rng = np.random.default_rng(seed)
        return cls._drawn(rng.choice(pool, size=n), drop_rate, rng, period)

    @classmethod
    def _drawn(cls, intervals: NDArray, drop_rate: float, rng: np.random.Generator, period: float) -> FrameTiming:
        """Drawn intervals with independent drops; the first frame nominal and seen."""
        intervals[0] = period
        dropped = rng.random(intervals.size) < drop_rate
        dropped[0] = False
        return cls(intervals, dropped, period)

    @classmethod
    def from_timestamps(cls, exposure_start_ns: ArrayLike, fs: float, dropped: ArrayLike | None = None) -> FrameTiming:
        """The timing of a recorded run: its exposure start times (ns) and its dropped frames.

        Parameters
        ----------
        exposure_start_ns : array_like of int
            Exposure start of every frame, nanoseconds on one clock.
        fs : float
            Nominal frame rate in Hz.
        dropped : array_like of bool, optional
            Frames the controller did not see. Default none.
        """
        starts = np.asarray(exposure_start_ns, dtype=np.int64).reshape(-1)
        period = 1.0 / check.positive(fs, "fs")
        if starts.size < 1:
            raise ParameterError("exposure_start_ns must hold at least one time")
        intervals = np.concatenate([[period], np.diff(starts) * 1e-9])
        if np.any(intervals <= 0):
            raise ParameterError("exposure_start_ns must increase strictly")
        flags = np.zeros(starts.size, dtype=bool) if dropped is None else np.asarray(dropped, dtype=bool)
        return cls(intervals, flags, period)


def _drop_rate(drop_rate: float) -> float:
    drop_rate = check.real_scalar(drop_rate, "drop_rate")
    if not 0.0 <= drop_rate < 1.0:
        raise ParameterError(f"drop_rate must be in [0, 1), got {drop_rate:g}")
    return drop_rate


class _Discretiser:
    """The exact discrete disturbance model of a continuous one over any interval, fast.

    Per axis, the generator (augmented by the frame's average for an exposure-averaging
    sensor) is diagonalised once; then :math:`\\Phi(dt) = V e^{\\Lambda dt} V^{-1}` and
    :math:`Q(dt) = V [\\tilde Q_{ij} (e^{(\\lambda_i + \\bar\\lambda_j) dt} - 1) /
    (\\lambda_i + \\bar\\lambda_j)] V^H` cost a few small products. Where the eigenvectors
    are too ill-conditioned to reproduce Van Loan's result at the nominal interval to
    1e-9, the axis uses Van Loan itself.
    """

    def __init__(self, continuous: ContinuousModel, nominal: float):
        self.continuous = continuous
        self.sampling = continuous.sampling
        self.axes = [self._prepare(continuous.generator(axis), nominal) for axis in continuous.axes]
        mixing = continuous.mixing
        self.mixing = None if mixing is None else np.array(mixing)
        self.C, self.n_states = self._output_matrix()

    def _prepare(self, generator: tuple[NDArray, NDArray, NDArray] | None, nominal: float) -> dict | None:
        if generator is None:  # noise alone
            return None
        F, Qc, row = generator
        entry = {"F": F, "Qc": Qc, "row": row, "eigen": None}
        values, vectors = np.linalg.eig(F)
        try:
            inverse = np.linalg.inv(vectors)
        except np.linalg.LinAlgError:
            return entry
        transformed = inverse @ Qc @ inverse.conj().T
        entry["eigen"] = (values, vectors, inverse, transformed)
        Phi, Q = self._eigen(entry, nominal)
        Phi_ref, Q_ref = van_loan(F, Qc, nominal)
        scale = max(float(np.max(np.abs(Q_ref))), 1e-300)
        if np.max(np.abs(Phi - Phi_ref)) > 1e-9 or np.max(np.abs(Q - Q_ref)) > 1e-9 * scale:
            entry["eigen"] = None
        return entry

    @staticmethod
    def _eigen(entry: dict, dt: float) -> tuple[NDArray, NDArray]:
        values, vectors, inverse, transformed = entry["eigen"]
        growth = np.exp(values * dt)
        Phi = ((vectors * growth) @ inverse).real
        rates = values[:, None] + values.conj()[None, :]
        small = np.abs(rates * dt) < 1e-8
        safe = np.where(small, 1.0, rates)
        integral = np.where(small, dt * (1.0 + rates * dt / 2.0), np.expm1(safe * dt) / safe)
        Q = (vectors @ (transformed * integral) @ vectors.conj().T).real
        return Phi, 0.5 * (Q + Q.T)

    def _output_matrix(self) -> tuple[NDArray, int]:
        # A pure-noise axis has one zero-variance placeholder state.
        rows = [np.zeros(1) if entry is None else entry["row"] for entry in self.axes]
        C = scipy.linalg.block_diag(*(row[None, :] for row in rows))
        if self.mixing is not None:
            C = self.mixing @ C
        return C, int(sum(row.size for row in rows))

    def __call__(self, dt: float) -> tuple[NDArray, NDArray]:
        """``(A, W)`` of the disturbance over an interval of ``dt`` seconds."""
        blocks_A, blocks_W = [], []
        for entry in self.axes:
            if entry is None:
                blocks_A.append(np.zeros((1, 1)))
                blocks_W.append(np.zeros((1, 1)))
                continue
            if entry["eigen"] is not None:
                Phi, Q = self._eigen(entry, dt)
            else:
                Phi, Q = van_loan(entry["F"], entry["Qc"], dt)
            A, W = self.continuous.frame_matrices(Phi, Q, dt)
            blocks_A.append(A)
            blocks_W.append(W)
        return scipy.linalg.block_diag(*blocks_A), scipy.linalg.block_diag(*blocks_W)

    def noise(self, dt: float, law: str) -> NDArray:
        """Measurement noise covariance for a frame of ``dt`` seconds (measured axes)."""
        variances = [self.continuous.noise_variance(i, dt, law) for i in range(len(self.continuous.axes))]
        V = np.diag(variances)
        return V if self.mixing is None else self.mixing @ V @ self.mixing.T


@dataclass(frozen=True, eq=False)
class TimedPlant:
    """A continuous disturbance seen frame by frame with a delay of whole frames (module docstring).

    Parameters
    ----------
    continuous : ContinuousModel or DisturbanceModel
        The disturbance (a discrete model is taken to its continuous form).
    delay : int
        Frames from a measurement to the frame its command first acts on, ``>= 1``.
    nominal : float, optional
        Nominal frame period in seconds; default the model's own.
    noise : {"constant", "photon"}, optional
        The measurement noise's law over intervals (:data:`ttlqg.sampling_laws.NOISE_LAWS`).
    """

    continuous: ContinuousModel
    delay: int
    nominal: float
    noise: str = "constant"

    def __init__(
        self,
        continuous: ContinuousModel | DisturbanceModel,
        delay: int,
        nominal: float | None = None,
        noise: str = "constant",
    ):
        if isinstance(continuous, DisturbanceModel):
            continuous = continuous.continuous()
        if not isinstance(continuous, ContinuousModel):
            raise ParameterError(f"continuous must be a ContinuousModel or DisturbanceModel, got {type(continuous)}")
        object.__setattr__(self, "continuous", continuous)
        object.__setattr__(self, "delay", check.frame_count(delay, "delay", minimum=1))
        period = 1.0 / continuous.fs if nominal is None else check.positive(nominal, "nominal")
        object.__setattr__(self, "nominal", period)
        object.__setattr__(self, "noise", noise)
        discretiser = _Discretiser(continuous, period)
        discretiser.noise(period, noise)  # the law is checked here, once
        object.__setattr__(self, "_discretiser", discretiser)
        # The matrices of the intervals met so far, for the passes that meet them again (the
        # analytic variance, a Monte Carlo run and an exact-gain controller along one timing).
        object.__setattr__(self, "_cache", {})
        n = discretiser.n_states + len(continuous.axes)
        object.__setattr__(self, "_cache_entries", max(16, CACHE_BYTES // (8 * (2 * n * n + 4))))

    @property
    def n_axes(self) -> int:
        """Number of measured axes."""
        return len(self.continuous.axes)

    @property
    def C(self) -> NDArray:
        """The measurement matrix of the disturbance state."""
        return self._discretiser.C  # type: ignore[attr-defined]

    def matrices(self, dt: float) -> tuple[NDArray, NDArray, NDArray]:
        """``(A, W, V)`` of the disturbance and the noise over a frame of ``dt`` seconds (read-only arrays)."""
        cache = self._cache  # type: ignore[attr-defined]
        found = cache.get(dt)
        if found is not None:
            return found
        A, W = self._discretiser(dt)  # type: ignore[attr-defined]
        found = tuple(check.freeze(m) for m in (A, W, self._discretiser.noise(dt, self.noise)))  # type: ignore[attr-defined]
        if len(cache) >= self._cache_entries:  # type: ignore[attr-defined]
            cache.clear()  # bounded: a long timing of distinct intervals would fill memory
        cache[dt] = found
        return found  # type: ignore[return-value]


class TimingAwareLQG:
    r"""The LQG that advances by each frame's measured interval (module docstring).

    Parameters
    ----------
    plant : TimedPlant
        The disturbance, its delay and nominal period.
    gains : {"table", "exact"}, optional
        The gain law (module docstring). Default ``"table"``.
    interval_law : array_like, optional
        Intervals (seconds) the loop's frames are drawn from (measured ones, or a sample of
        the expected law): the command's prediction averages the transition over them,
        :math:`E[\Phi(dt)]^d`, which is the optimal prediction when the next intervals are
        independent of the past. Default: the nominal interval, :math:`\Phi(T)^d`.
    name : str, optional
        Label used in results.

    Notes
    -----
    :meth:`step` takes the nominal interval (a loop that does not know its timing);
    :meth:`step_timed` the measured one; :meth:`predict_timed` is a dropped frame.
    """

    def __init__(
        self,
        plant: TimedPlant,
        *,
        gains: str = "table",
        interval_law: ArrayLike | None = None,
        name: str = "LQG (timed)",
    ):
        if not isinstance(plant, TimedPlant):
            raise ParameterError(f"plant must be a ttlqg.TimedPlant, got {type(plant).__name__}")
        if gains not in ("table", "exact"):
            raise ParameterError(f"gains must be 'table' or 'exact', got {gains!r}")
        self.plant, self.gains, self.name = plant, gains, name
        T, d = plant.nominal, plant.delay
        A, W, V = plant.matrices(T)
        C = plant.C
        self._C, self._V = C, V
        self._n, self._p = A.shape[0], C.shape[0]
        # The steady posterior at the nominal rate: P- from the filter Riccati equation, then its update.
        prior = scipy.linalg.solve_discrete_are(A.T, C.T, W, V)
        prior = 0.5 * (prior + prior.T)
        gain = prior @ C.T @ np.linalg.inv(C @ prior @ C.T + V)
        self._posterior = (np.eye(self._n) - gain @ C) @ prior
        self._posterior = 0.5 * (self._posterior + self._posterior.T)
        # u_k = -C E[Phi]^d x_hat_k: the next intervals are independent of the past, so the
        # prediction averages the transition over their law (the nominal one when none is given).
        ahead = A
        if interval_law is not None:
            law = check.as_finite(interval_law, "interval_law").reshape(-1)
            if law.size < 1 or np.any(law <= 0):
                raise ParameterError("interval_law must hold positive intervals (seconds)")
            # The law's 256 quantile midpoints stand for it (a long measured record costs no more).
            points = np.quantile(law, (np.arange(LAW_POINTS) + 0.5) / LAW_POINTS) if law.size > LAW_POINTS else law
            ahead = sum(plant.matrices(float(v))[0] for v in points) / points.size
        self._ahead = -C @ np.linalg.matrix_power(ahead, d)
        self._step_T = T * TABLE_RESOLUTION
        grid = np.arange(1, round(TABLE_SPAN / TABLE_RESOLUTION) + 1) * self._step_T
        self._grid = grid
        fused = [self._fused(dt) for dt in grid]
        self._update_table = np.stack([f[0] for f in fused])
        self._predict_table = np.stack([f[1] for f in fused])
        # For the step, in the layout v = [x_hat; u_{k-1} ... u_{k-d}; y_k]: each grid interval's
        # matrix (rows: the new x_hat and commands) stacked over its difference to the next, so
        # that one product gives both and a second, by [1, w], interpolates them.
        self._pairs = tuple(
            np.ascontiguousarray(np.concatenate([table[:-1], table[1:] - table[:-1]], axis=1))
            for table in (
                np.stack([self._expand(U, True) for U in self._update_table]),
                np.stack([self._expand(P, False) for P in self._predict_table]),
            )
        )
        self._inverse_step = 1.0 / self._step_T
        self._extra: dict[float, tuple[NDArray, NDArray]] = {}
        n, p = self._n, self._p
        self._rows = n + d * p
        self._buffers = (np.zeros(self._rows + p), np.zeros(self._rows + p))  # taking turns as v and v'
        self._phase = 0
        self._both = np.zeros((2, self._rows))
        self._both_flat = self._both.reshape(-1)
        self._blend = np.array([1.0, 0.0])
        # Views made once, so that a step creates none: each grid interval's matrix, and per
        # phase the measurement's slot, the rows written and the command read.
        self._matrices = tuple(list(pairs) for pairs in self._pairs)
        self._views = tuple(
            (source[self._rows :], target[: self._rows], target[n : n + p], source, target)
            for source, target in (self._buffers, self._buffers[::-1])
        )
        self._last_index = self._grid.size - 1
        self._covariance = self._posterior.copy()  # the exact law's running P+

    # -- what every controller provides
    @property
    def n_inputs(self) -> int:
        """Number of commands."""
        return self._p

    @property
    def n_measurements(self) -> int:
        """Number of measurements."""
        return self._p

    def reset(self) -> None:
        """Forget the estimate and the commands in flight."""
        for buffer in self._buffers:
            buffer[:] = 0.0
        self._phase = 0
        self._covariance = self._posterior.copy()

    def state_space(self) -> ControllerStateSpace:
        """The controller on the regular grid (nominal intervals), with its command ring."""
        n, p, d = self._n, self._p, self.plant.delay
        fused = self._update_table[self._nominal_index()]
        F, K = fused[:n, :n], fused[:n, n:]
        size = n + d * p
        Ac = np.zeros((size, size))
        Bc = np.zeros((size, p))
        Cc = np.zeros((p, size))
        Dc = np.zeros((p, p))
        # x_hat' = F x_hat + K (y - u_{k-d}); the ring's rows hold u_{k-1} ... u_{k-d}.
        Ac[:n, :n] = F
        Ac[:n, n + (d - 1) * p :] = -K
        Bc[:n] = K
        G = self._ahead
        Ac[n : n + p, :n] = G @ F
        Ac[n : n + p, n + (d - 1) * p :] = -G @ K
        Bc[n : n + p] = G @ K
        for i in range(1, d):
            Ac[n + i * p : n + (i + 1) * p, n + (i - 1) * p : n + i * p] = np.eye(p)
        Cc[:, :n] = G @ F
        Cc[:, n + (d - 1) * p :] = -G @ K
        Dc[:] = G @ K
        return ControllerStateSpace(Ac, Bc, Cc, Dc)

    def step(self, y: NDArray) -> NDArray:
        """``u_k`` for ``y_k`` at the nominal interval."""
        return self.step_timed(y, self.plant.nominal)

    __call__ = step

    def predict(self) -> NDArray:
        """A dropped frame at the nominal interval."""
        return self.predict_timed(self.plant.nominal)

    def step_timed(self, y: NDArray, dt: float) -> NDArray:
        """``u_k`` for ``y_k``, measured ``dt`` seconds after the previous frame's exposure start.

        The result is a read-only view into an internal buffer, valid until the next call.

        Raises
        ------
        ParameterError
            ``dt`` not a positive, finite number of seconds.
        ShapeError
            ``y`` without one value per measured axis.
        """
        _interval(dt)
        if np.shape(y) != (self._p,):  # assigned into the state, a (1,) would be spread over every axis
            raise ShapeError(f"y must have shape ({self._p},), one value per measured axis, got shape {np.shape(y)}")
        self._views[self._phase][0][...] = y
        return self._advance(dt, 0)

    def predict_timed(self, dt: float) -> NDArray:
        """A dropped frame ``dt`` seconds after the previous one: the time update alone; its command.

        Raises
        ------
        ParameterError
            ``dt`` not a positive, finite number of seconds.
        """
        _interval(dt)
        return self._advance(dt, 1)

    # -- internals
    def _advance(self, dt: float, which: int) -> NDArray:
        """One frame: ``which`` 0 measured, 1 dropped."""
        _, written, command, source, target = self._views[self._phase]
        self._phase ^= 1
        if self.gains == "exact":
            self._exact_update(source, target, dt, measured=which == 0)
            return command
        position = dt * self._inverse_step - 1.0
        index = int(position)
        if 0 <= index < self._last_index:
            np.dot(self._matrices[which][index], source, out=self._both_flat)
            self._blend[1] = position - index
            np.dot(self._blend, self._both, out=written)
        else:
            np.dot(self._off_table(dt)[which], source, out=written)
        return command

    def _expand(self, fused: NDArray, measured: bool) -> NDArray:
        """A fused matrix on ``[x_hat; y - u_{k-d}]`` in the step's layout (the commands in flight in the vector)."""
        n, p, d = self._n, self._p, self.plant.delay
        rows = n + d * p
        M = np.zeros((rows, rows + p))
        oldest = slice(n + (d - 1) * p, rows)
        M[: n + p, :n] = fused[:, :n]
        if measured:  # z = y_k - u_{k-d}
            M[: n + p, rows:] = fused[:, n:]
            M[: n + p, oldest] = -fused[:, n:]
        for i in range(1, d):  # the commands in flight move down one block
            M[n + i * p : n + (i + 1) * p, n + (i - 1) * p : n + i * p] = np.eye(p)
        return M

    def _off_table(self, dt: float) -> tuple[NDArray, NDArray]:
        """The fused matrices of an interval the table does not hold (a stall, or under 1% of the period)."""
        key = round(dt, 9)
        if key not in self._extra:
            if len(self._extra) >= 1024:  # a bounded cache: stalls of every length would fill memory
                self._extra.clear()
            update, predict = self._fused(dt)
            self._extra[key] = (self._expand(update, True), self._expand(predict, False))
        return self._extra[key]

    def _nominal_index(self) -> int:
        return round(self.plant.nominal / self._step_T) - 1

    def _fused(self, dt: float) -> tuple[NDArray, NDArray]:
        """``[x_hat'; u] = M [x_hat; z]`` for a measured frame and for a dropped one, interval ``dt``."""
        A, W, V = self.plant.matrices(dt)
        C, n, p = self._C, self._n, self._p
        prior = A @ self._posterior @ A.T + W
        K = prior @ C.T @ np.linalg.inv(C @ prior @ C.T + V)
        F = (np.eye(n) - K @ C) @ A
        update = np.zeros((n + p, n + p))
        update[:n, :n], update[:n, n:] = F, K
        update[n:, :n], update[n:, n:] = self._ahead @ F, self._ahead @ K
        predict = np.zeros((n + p, n + p))
        predict[:n, :n] = A
        predict[n:, :n] = self._ahead @ A
        return update, predict

    def _exact_update(self, source: NDArray, target: NDArray, dt: float, *, measured: bool) -> None:
        A, W, V = self.plant.matrices(dt)
        C, n, p, d, rows = self._C, self._n, self._p, self.plant.delay, self._rows
        prior = A @ self._covariance @ A.T + W
        x = A @ source[:n]
        if measured:
            K = prior @ C.T @ np.linalg.inv(C @ prior @ C.T + V)
            z = source[rows:] - source[n + (d - 1) * p : rows]  # y_k - u_{k-d}
            x = x + K @ (z - C @ x)
            posterior = (np.eye(n) - K @ C) @ prior
            self._covariance = 0.5 * (posterior + posterior.T)
        else:
            self._covariance = prior
        target[n + p : rows] = source[n : rows - p]  # the commands in flight move down one block
        target[:n] = x
        target[n : n + p] = self._ahead @ x

    def frame_map(self, dt: float, measured: bool, covariance: NDArray | None = None) -> tuple[NDArray, NDArray]:
        """The linear map of one frame on ``[x_hat; y - u_{k-d}]`` and, for the exact law, the next ``P+``.

        Used by :func:`timed_variance`; the table law's map is the interpolated fused matrix.
        """
        n, p = self._n, self._p
        if self.gains == "table":
            table = self._update_table if measured else self._predict_table
            position = dt / self._step_T - 1.0
            index = int(position)
            if 0 <= index < self._grid.size - 1:
                weight = position - index
                return (1.0 - weight) * table[index] + weight * table[index + 1], self._posterior
            return self._fused(dt)[0 if measured else 1], self._posterior
        A, W, V = self.plant.matrices(dt)
        P = self._posterior if covariance is None else covariance
        prior = A @ P @ A.T + W
        M = np.zeros((n + p, n + p))
        if measured:
            C = self._C
            K = prior @ C.T @ np.linalg.inv(C @ prior @ C.T + V)
            F = (np.eye(n) - K @ C) @ A
            M[:n, :n], M[:n, n:] = F, K
            M[n:, :n], M[n:, n:] = self._ahead @ F, self._ahead @ K
            posterior = (np.eye(n) - K @ C) @ prior
            return M, 0.5 * (posterior + posterior.T)
        M[:n, :n], M[n:, :n] = A, self._ahead @ A
        return M, prior


def timed_variance(
    plant: TimedPlant,
    controllers: Controller | Mapping[str, Controller],
    timing: FrameTiming,
    *,
    burn_in: int = 200,
) -> NDArray | dict[str, NDArray]:
    """The expected residual variance per axis along a timing sequence, exactly (module docstring).

    The covariance of the loop's joint state (the disturbance, the controller's state and
    the commands in flight) is propagated frame by frame with that frame's interval; the
    variance of each frame's residual is averaged over the frames after ``burn_in``.

    Parameters
    ----------
    plant : TimedPlant
        The disturbance and the delay.
    controllers : TimingAwareLQG or LQG, or a mapping of name to them
        The controller(s) (their frame maps are what is propagated); several share the
        plant's matrices, computed once per frame.
    timing : FrameTiming
        The frames' intervals and drops.
    burn_in : int, optional
        Frames left out at the start. Default 200.

    Returns
    -------
    ndarray, shape (n_axes,), or dict of str to it
        Units squared (measurement noise included), as ``controllers`` was given.
    """
    if timing.n_frames <= burn_in:
        raise ParameterError(f"timing must hold more than burn_in={burn_in} frames, got {timing.n_frames}")
    single = not isinstance(controllers, Mapping)
    named = {"controller": controllers} if single else dict(controllers)
    loops = {name: _VarianceLoop(plant, controller) for name, controller in named.items()}
    totals = {name: np.zeros(plant.n_axes) for name in named}
    for k in range(timing.n_frames):
        dt, dropped = float(timing.intervals[k]), bool(timing.dropped[k])
        matrices = plant.matrices(dt)
        for name, loop in loops.items():
            variance = loop.advance(matrices, dt, dropped)
            if k >= burn_in:
                totals[name] += variance
    counted = timing.n_frames - burn_in
    out = {name: total / counted for name, total in totals.items()}
    return out["controller"] if single else out


class _VarianceLoop:
    """One controller's closed loop for :func:`timed_variance`: its joint covariance, frame by frame.

    The joint state is ``[x; controller state; u_k ... u_{k-d+1}]`` (the ring's last block
    the oldest command, the one the next frame sees).
    """

    def __init__(self, plant: TimedPlant, controller: Controller):
        if isinstance(controller, TimingAwareLQG):
            self.m, self.covariance = controller._n, controller._posterior
        elif isinstance(controller, LQG):
            self.m, self.covariance = controller.plant.n_states, None
        else:
            raise ParameterError(f"controller must be a TimingAwareLQG or an LQG, got {type(controller).__name__}")
        self.plant, self.controller = plant, controller
        A0, W0, _ = plant.matrices(plant.nominal)
        self.n = A0.shape[0]
        p, d = plant.n_axes, plant.delay
        self.size = self.n + self.m + d * p
        self.sigma = np.zeros((self.size, self.size))
        self.sigma[: self.n, : self.n] = scipy.linalg.solve_discrete_lyapunov(A0, W0)
        self.old = slice(self.n + self.m + (d - 1) * p, self.size)

    def advance(self, matrices: tuple[NDArray, NDArray, NDArray], dt: float, dropped: bool) -> NDArray:
        """The variance of this frame's residual; the joint covariance moved on by the frame."""
        A, W, V = matrices
        n, m, size, old = self.n, self.m, self.size, self.old
        C, d, p = self.plant.C, self.plant.delay, self.plant.n_axes
        controller = self.controller
        # The residual y_k = C x_k + u_{k-d} + v_k, with x_k = A x_{k-1} + w_k.
        mean = np.zeros((p, size))
        mean[:, :n] = C @ A
        mean[:, old] = np.eye(p)
        variance = np.diag(mean @ self.sigma @ mean.T + C @ W @ C.T + V)
        # What the controller reads: the LQG y_k itself (it models the delay), the timed LQG y_k - u_{k-d}.
        entry = np.zeros((p, size))
        entry[:, :n] = C @ A
        if isinstance(controller, LQG):
            entry[:, old] = np.eye(p)
            full = np.zeros((m + p, m + p))
            if dropped:
                full[:, :m] = controller._predictor
            else:
                full[:, :] = controller._fused[: m + p, : m + p]
        else:
            full, self.covariance = controller.frame_map(dt, not dropped, self.covariance)
        reads = np.zeros((m + p, size))  # [controller state; its input] from the joint state
        reads[:m, n : n + m] = np.eye(m)
        reads_noise = np.zeros((m + p, n + p))  # ... and from [w_k; v_k]
        if not dropped:
            reads[m:] = entry
            reads_noise[m:, :n] = C
            reads_noise[m:, n:] = np.eye(p)
        out, out_noise = full @ reads, full @ reads_noise
        transition = np.zeros((size, size))
        noise_in = np.zeros((size, n + p))
        transition[:n, :n] = A
        noise_in[:n, :n] = np.eye(n)
        transition[n : n + m + p] = out  # the controller's new state, then the new command
        noise_in[n : n + m + p] = out_noise
        for i in range(1, d):  # the commands in flight move down one block
            rows = slice(n + m + i * p, n + m + (i + 1) * p)
            transition[rows, n + m + (i - 1) * p : n + m + i * p] = np.eye(p)
        sigma = transition @ self.sigma @ transition.T + noise_in @ scipy.linalg.block_diag(W, V) @ noise_in.T
        self.sigma = 0.5 * (sigma + sigma.T)
        return variance


def _interval(dt: float) -> None:
    """Refuse a frame interval that is not a positive, finite number of seconds (before any state moves)."""
    try:
        good = 0.0 < dt < math.inf and not isinstance(dt, bool)
    except TypeError:
        good = False
    if not good:
        raise ParameterError(f"dt must be the frame's interval, a positive finite number of seconds, got {dt!r}")
