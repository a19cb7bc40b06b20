r"""A data-driven predictive controller: predict the disturbance ``d`` frames ahead, command its opposite.

Where the LQG needs a model of the disturbance, this controller needs only a linear
predictor of it, fitted on (pseudo-)open-loop data (:func:`ttlqg.fit_ridge_predictor`:
history length up to 512 lags, ridge and coupling across the axes chosen on held-back
data, the same fit that sets the prediction floor), in the
manner of the empirical-orthogonal-function and coupled-AR predictors of Guyon & Males
(2017) and MagAO-X. With the timing convention of :mod:`ttlqg.models`,
:math:`y_k = ol_k + u_{k-d}`, the controller

1. rebuilds the pseudo-open-loop sample :math:`z_k = y_k - u_{k-d}` from its own
   command ``d`` frames ago,
2. predicts :math:`\hat{ol}_{k+d} = \mu + \sum_{j=0}^{p-1} \Theta_j^T (z_{k-j} - \mu)`,
3. commands :math:`u_k = -\hat{ol}_{k+d}`,

so that the residual :math:`y_{k+d} = ol_{k+d} - \hat{ol}_{k+d}` *is* the predictor's
error: in closed loop it reaches the predictor's floor by construction, whatever the
disturbance's spectrum, with no model to be wrong. A dropped frame is a measurement of
zero residual (the best guess of :math:`z_k` is the prediction made ``d`` frames ago).

A fractional delay ``d + alpha`` (:meth:`ttlqg.StateSpace.with_delay`) blends two commands
into each frame's correction, :math:`c_k = (1 - \alpha) u_{k-d} + \alpha u_{k-d-1}`: the
pseudo-open loop is :math:`z_k = y_k - c_k`, and since the same blend of the commands
:math:`u = -\Theta^T x` is :math:`-\Theta^T` applied to the same blend of the windows, the
predictor is fitted on the blended window (:attr:`ttlqg.ARPredictor.fraction`) and the
residual is again exactly its error.

As a linear system (:meth:`Predictive.state_space`, the mean left out) its state is
the last ``p - 1`` pseudo-open-loop samples and the last ``d`` commands (``d + 1`` when
the delay is fractional).

The predictors are fitted in :mod:`ttlqg.prediction` (the noun: what is fitted); this
module only runs one in a loop.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _validation as check
from .controllers import ControllerStateSpace, DesignInputs, _Sized, check_parameters, register_controller
from .errors import ParameterError, ShapeError
from .prediction import RIDGE_ORDERS, ARPredictor, fit_ridge_predictor

__all__ = ["Predictive", "AdaptivePredictive"]


@register_controller
class Predictive(_Sized):
    """The predictive controller of the module docstring, from a ``delay``-step predictor.

    Parameters
    ----------
    predictor : ARPredictor
        A predictor of the open-loop series ``predictor.delay`` frames ahead (the loop's
        delay; with ``predictor.fraction`` a fractional one), e.g. from
        :func:`ttlqg.fit_ridge_predictor`.
    name : str, optional
        Label for results.
    """

    KIND: ClassVar[str] = "predictive"
    REPLAYED: ClassVar[bool] = True
    TUNED: ClassVar[bool] = True
    TRAINED: ClassVar[bool] = True
    ORDERS: ClassVar[tuple[int, ...]] = RIDGE_ORDERS
    """History lengths :meth:`from_training` chooses among: the whole validated grid (1 to 512
    lags), since a step costs ``order * n_axes**2`` multiply-adds whatever the order."""

    @classmethod
    def design(cls, inputs: DesignInputs) -> Predictive:
        """Trained on ``inputs.training`` for ``inputs.delay`` (:meth:`from_training`)."""
        return cls.from_training(inputs.require("training", cls.KIND), inputs.delay)

    def parameters(self) -> dict[str, Any]:
        """The controller file's parameters: the predictor's ``coefficients``, ``mean`` and ``order``.

        Raises
        ------
        ParameterError
            A fractional delay (a controller file holds a whole-frame delay).
        """
        p = self.predictor
        if p.fraction:
            raise ParameterError(
                f"a controller file holds a whole-frame delay; this predictive controller is for "
                f"{p.delay + p.fraction:g} frames"
            )
        return {"coefficients": np.asarray(p.coefficients).tolist(), "mean": np.asarray(p.mean).tolist(),
                "order": p.order}  # fmt: skip

    @classmethod
    def _predictor_from(cls, parameters: Mapping[str, Any], delay: int, optional: tuple[str, ...] = ()) -> ARPredictor:
        check_parameters(parameters, cls.KIND, ("coefficients", "mean", "order"), ("training_variance", *optional))
        coefficients = check.as_finite(parameters["coefficients"], "coefficients")
        mean = check.as_finite(parameters["mean"], "mean").reshape(-1)
        order = check.count(parameters["order"], "order", minimum=1)
        variance = parameters.get("training_variance")
        variance = np.zeros(mean.size) if variance is None else check.as_finite(variance, "training_variance")
        return ARPredictor(coefficients, mean, order, delay, variance.reshape(-1))

    @classmethod
    def from_parameters(cls, parameters: Mapping[str, Any], *, delay: int, fs: float) -> Predictive:
        """Read back :meth:`parameters` for the file's ``delay``."""
        return cls(cls._predictor_from(parameters, delay))

    def __init__(self, predictor: ARPredictor, *, name: str = "predictive"):
        if not isinstance(predictor, ARPredictor):
            raise ParameterError(f"predictor must be a ttlqg.ARPredictor, got {type(predictor).__name__}")
        m, p, d = predictor.n_axes, predictor.order, predictor.delay
        coefficients = np.asarray(predictor.coefficients, dtype=float)
        if coefficients.shape != (p * m, m):
            raise ShapeError(f"predictor.coefficients must have shape ({p * m}, {m}), got {coefficients.shape}")
        self.predictor = predictor
        self.name = name
        self.delay = d
        self.fraction = float(predictor.fraction)
        self._m = self._p = m
        self._order = p
        self._coefficients = check.freeze(coefficients.copy())
        self._mean = check.freeze(np.asarray(predictor.mean, dtype=float).copy())
        self._ring(p)
        # Ring of the last d commands (d + 1 with a fractional delay, which blends two).
        self._held = d + (1 if self.fraction else 0)
        self._commands = np.zeros((self._held, m))
        self._correction = np.zeros(m)
        self._sample = np.zeros(m)
        self._zero = check.freeze(np.zeros(m))
        self._oldest = 0
        self._out = np.zeros(m)
        Predictive._views(self)  # a subclass builds its own views once its buffers exist

    def _views(self) -> None:
        """The step's views into its buffers (rebuilt after pickling or copying, which separate them)."""
        p, length = self._order, self._length
        self._windows = tuple(self._lags[i : i + p].reshape(-1) for i in range(length))
        self._rows = tuple((self._lags[i], self._lags[i + length]) for i in range(length))
        self._command = self._out.view()
        self._command.setflags(write=False)

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._views()

    def _ring(self, length: int) -> None:
        """A doubled ring of the ``length`` newest centred pseudo-open-loop samples.

        Each sample is written at ``i`` and ``i + length``, so the ``p`` newest, newest
        first, are always the contiguous rows ``i .. i + p - 1`` (a precomputed view each,
        so a step allocates nothing).
        """
        self._length = length
        self._lags = np.zeros((2 * length, self._m))
        self._position = 0

    @classmethod
    def from_training(cls, open_loop: ArrayLike, delay: float, **options: object) -> Predictive:
        """Fit the predictor on an open-loop (or pseudo-open-loop) series and build the controller.

        Parameters
        ----------
        open_loop : array_like, shape (n_samples, n_axes)
            Training series, in units.
        delay : float
            The loop's delay in frames, whole or fractional.
        **options
            Passed to :func:`ttlqg.fit_ridge_predictor` (``orders``, ``strengths``,
            ``validation``); ``orders`` defaults to :attr:`ORDERS`.

        Returns
        -------
        Predictive
        """
        options.setdefault("orders", cls.ORDERS)
        return cls(fit_ridge_predictor(open_loop, delay, **options))  # type: ignore[arg-type]

    @property
    def order(self) -> int:
        """History length (lags per axis)."""
        return self._order

    def reset(self) -> None:
        """Forget every sample and command (the history starts at the training mean)."""
        self._lags[:] = 0.0
        self._commands[:] = 0.0
        self._position = 0
        self._oldest = 0

    def step(self, y: NDArray) -> NDArray:
        """Return ``u_k = -(predicted ol_{k+d})`` for the measurement ``y_k`` (no allocation)."""
        try:  # free unless it raises
            self._push(y)
        except ValueError as error:
            raise self._wrong_measurement(y, error) from error
        return self._emit()

    def _push(self, y: NDArray) -> NDArray:
        """Rebuild ``z_k = y_k - u_{k-d}`` (blended with ``u_{k-d-1}`` when fractional), centred, into the ring."""
        sample = self._sample
        if self.fraction:  # the correction this frame saw: (1 - a) u_{k-d} + a u_{k-d-1}
            newer = self._commands[(self._oldest + 1) % self._held]
            np.multiply(newer, 1.0 - self.fraction, out=self._correction)
            np.multiply(self._commands[self._oldest], self.fraction, out=sample)  # sample as scratch
            self._correction += sample
            np.subtract(y, self._correction, out=sample)
        else:
            np.subtract(y, self._commands[self._oldest], out=sample)  # u_{k-d}: what the mirror holds now
        sample -= self._mean
        self._position = (self._position - 1) % self._length
        first, second = self._rows[self._position]
        first[:] = sample
        second[:] = sample
        return sample

    def _emit(self) -> NDArray:
        """The command: minus the prediction from the newest window; it takes u_{k-d}'s slot."""
        np.dot(self._windows[self._position], self._coefficients, out=self._out)
        self._out += self._mean
        np.negative(self._out, out=self._out)
        self._commands[self._oldest] = self._out  # applied d frames on
        self._oldest = (self._oldest + 1) % self._held
        return self._command

    def predict(self) -> NDArray:
        """A frame without measurement: as a measured residual of zero (module docstring)."""
        return self.step(self._zero)

    __call__ = step

    def settling_frames(self, tolerance: float = 1e-6) -> int:
        """Frames :meth:`start_from` needs to hold exactly the state it would have had running all along.

        The state is a finite history (the last :attr:`order` pseudo-open-loop samples,
        the ring's length for :class:`AdaptivePredictive`, and the commands still in
        flight), so the count is exact and ``tolerance`` (kept for the signature
        :meth:`ttlqg.LQG.settling_frames` has) does not change it.
        """
        return self._length + self._held

    def start_from(self, measurements: ArrayLike, previous_commands: ArrayLike) -> NDArray:
        r"""Take over a running loop from its recent frames: rebuild the history, return this frame's command.

        With the commands the loop really applied (another controller's, for a bumpless
        switch), each frame's pseudo-open-loop sample is :math:`z_j = y_j - c_j`, with the
        correction :math:`c_j = u_{j-d}` (blended with :math:`u_{j-d-1}` for a fractional
        delay); the ring takes the newest of them and the command ring the commands still
        in flight, so that the next :meth:`step` continues as if this controller had run
        all along (from :meth:`settling_frames` frames on, exactly). Frames too early for
        their correction to be known are skipped; a row with a NaN (a frame without a
        measurement) repeats the sample before it. :class:`AdaptivePredictive` does not
        learn from these frames.

        Parameters
        ----------
        measurements : array_like, shape (n_frames, n_axes)
            ``y_0 .. y_{M-1}``, the last being this frame's (measured).
        previous_commands : array_like, shape (n_frames, n_axes)
            ``u_{-1} .. u_{M-2}``: row ``j`` is the command issued at the frame before ``y_j``.

        Returns
        -------
        ndarray, shape (n_axes,)
            The command for this frame (a read-only view, valid until the next call, as
            from :meth:`step`).
        """
        y = np.asarray(measurements, dtype=float)
        y = y[:, None] if y.ndim == 1 else y
        u = check.as_series(previous_commands, "previous_commands", min_length=1)
        m, d, held = self._m, self.delay, self._held
        if y.ndim != 2 or y.shape[1] != m or u.shape != y.shape or np.isinf(y).any():
            raise ShapeError(
                f"measurements and previous_commands must both have shape (n, {m}) without infinities, "
                f"got {y.shape} and {u.shape}"
            )
        if np.isnan(y[-1]).any():
            raise ParameterError("measurements must end with a measured frame (this frame's), got NaN in the last row")
        frames = y.shape[0]
        # u_i is row i + 1; c_j = (1 - a) u_{j-d} + a u_{j-d-1}: known from frame held - 1 on.
        first = held - 1
        if frames <= first:
            raise ParameterError(
                f"measurements must hold more than {first} frames (the commands still in flight), got {frames}"
            )
        j = np.arange(first, frames)
        correction = (1.0 - self.fraction) * u[j - d + 1]
        if self.fraction:
            correction += self.fraction * u[j - d]
        samples = y[first:] - correction - self._mean
        for row in range(1, samples.shape[0]):  # a dropped frame: the sample before it again
            if np.isnan(samples[row]).any():
                samples[row] = samples[row - 1]
        samples = np.nan_to_num(samples[-self._length :])  # a history starting on drops: the mean
        self.reset()
        newest_first = samples[::-1]
        self._lags[: newest_first.shape[0]] = newest_first
        self._lags[self._length : self._length + newest_first.shape[0]] = newest_first
        self._position = 0
        # The command ring from its oldest slot: u_{k-h} (which this frame's command replaces) .. u_{k-1}.
        index = np.arange(frames - held, frames)
        self._commands[:] = np.where((index >= 0)[:, None], u[np.clip(index, 0, None)], 0.0)
        self._oldest = 0
        return self._emit()

    def state_space(self) -> ControllerStateSpace:
        r"""State :math:`[z_{k-1} \dots z_{k-p+1}, u_{k-1} \dots u_{k-h}]` (centred, the mean left out).

        :math:`u_k = -\Theta_0^T (y_k - c_k) - \sum_{j \ge 1} \Theta_j^T z_{k-j}` with the
        correction :math:`c_k = u_{k-d}`, or :math:`(1 - \alpha) u_{k-d} + \alpha u_{k-d-1}` for a
        fractional delay; ``h`` is ``d``, or ``d + 1`` when fractional.
        """
        m, p, d, h = self._m, self._order, self.delay, self._held
        theta = [self._coefficients[j * m : (j + 1) * m].T for j in range(p)]  # each (m, m)
        n_z, n = (p - 1) * m, (p - 1) * m + h * m
        # The correction this frame sees, as weights on the command states u_{k-1} .. u_{k-h}.
        weights = {d - 1: 1.0 - self.fraction} | ({d: self.fraction} if self.fraction else {})
        C = np.zeros((m, n))
        for j in range(1, p):
            C[:, (j - 1) * m : j * m] = -theta[j]
        D = -theta[0]
        A = np.zeros((n, n))
        B = np.zeros((n, m))
        for index, weight in weights.items():
            command = slice(n_z + index * m, n_z + (index + 1) * m)
            C[:, command] += weight * theta[0]
            if p > 1:  # z_k = y_k - c_k becomes the newest lag
                A[0:m, command] = -weight * np.eye(m)
        if p > 1:
            B[0:m] = np.eye(m)
            for j in range(1, p - 1):  # the other lags shift
                A[j * m : (j + 1) * m, (j - 1) * m : j * m] = np.eye(m)
        A[n_z : n_z + m] = C  # u_k becomes the newest command; the others shift
        B[n_z : n_z + m] = D
        for j in range(1, h):
            A[n_z + j * m : n_z + (j + 1) * m, n_z + (j - 1) * m : n_z + j * m] = np.eye(m)
        return ControllerStateSpace(A, B, C, D)

    def __repr__(self) -> str:
        return f"Predictive(order={self._order}, delay={self.delay + self.fraction:g}, n_axes={self._m})"


@register_controller
class AdaptivePredictive(Predictive):
    r"""The predictive controller with its predictor updated on line by recursive least squares.

    Each frame brings a new pair: the pseudo-open-loop sample :math:`z_k` and the history
    that should have predicted it, :math:`x = [z_{k-d} \dots z_{k-d-p+1}]`. With the
    forgetting factor :math:`\lambda` (memory of about :math:`1/(1-\lambda)` frames),

    .. math::

        g = \frac{P x}{\lambda + x^T P x}, \quad
        \Theta \leftarrow \Theta + g\,(z_k - \Theta^T x)^T, \quad
        P \leftarrow (P - g\, x^T P) / \lambda,

    then the command is computed with the updated :math:`\Theta`. Started from a batch
    predictor (:func:`ttlqg.fit_ridge_predictor`) with :math:`P = \delta^{-1} I` scaled to
    the data, it follows a disturbance that drifts (a vibration whose frequency moves)
    where the fixed predictor would not. Allocation-free, as the fixed one. The mean is
    the batch predictor's and is not adapted.

    Parameters
    ----------
    predictor : ARPredictor
        The starting predictor.
    forgetting : float, optional
        :math:`\lambda` in (0, 1]. Default 0.9995 (about 2000 frames of memory).
    initial_gain : float, optional
        :math:`P_0 = \text{initial\_gain} / \sigma^2 \, I`, with :math:`\sigma^2` the
        predictor's error variance: how fast the first frames move the coefficients.
        0 keeps them fixed (the loop is then exactly :class:`Predictive`). Default 1e-3.
    name : str, optional
        Label for results.
    """

    KIND: ClassVar[str] = "adaptive-predictive"
    # Not yet a row of replay, sweep and tune: flipping these two adds it to all three.
    REPLAYED: ClassVar[bool] = False
    TUNED: ClassVar[bool] = False
    TRAINED: ClassVar[bool] = True
    ORDERS: ClassVar[tuple[int, ...]] = tuple(p for p in RIDGE_ORDERS if p <= 32)
    """Up to 32 lags: a step updates the ``(order * n_axes)``-square gain matrix of the
    recursive least squares, which at hundreds of lags no longer fits a frame."""

    # design is Predictive's: from_training, on this class, starts from the batch predictor.

    def parameters(self) -> dict[str, Any]:
        """The starting predictor (as :class:`Predictive`'s, with its ``training_variance``, which scales
        the first updates), ``forgetting`` and ``initial_gain``."""
        variance = np.asarray(self.predictor.training_variance, dtype=float).tolist()
        return {**super().parameters(), "training_variance": variance, "forgetting": self.forgetting,
                "initial_gain": self.initial_gain}  # fmt: skip

    @classmethod
    def from_parameters(cls, parameters: Mapping[str, Any], *, delay: int, fs: float) -> AdaptivePredictive:
        """Read back :meth:`parameters` for the file's ``delay``."""
        options = ("forgetting", "initial_gain")
        predictor = cls._predictor_from(parameters, delay, options)
        return cls(predictor, **{name: parameters[name] for name in options if name in parameters})

    def __init__(
        self,
        predictor: ARPredictor,
        *,
        forgetting: float = 0.9995,
        initial_gain: float = 1e-3,
        name: str = "adaptive predictive",
    ):
        super().__init__(predictor, name=name)
        forgetting = check.real_scalar(forgetting, "forgetting")
        if not 0.0 < forgetting <= 1.0:
            raise ParameterError(f"forgetting must be in (0, 1], got {forgetting!r}")
        self.forgetting = forgetting
        self.initial_gain = check.positive(initial_gain, "initial_gain", allow_zero=True)
        m, p, d = self._m, self._order, self.delay
        n = p * m
        self._coefficients = self._coefficients.copy()  # adapted: a writable copy of the batch fit
        self._start = check.freeze(self._coefficients.copy())
        scale = float(np.mean(np.asarray(predictor.training_variance, dtype=float))) or 1.0
        self._p0 = self.initial_gain / scale
        self._gain_matrix = np.eye(n) * self._p0
        self._trace_cap = 1e3 * n * self._p0  # wind-up bound: a thousand times the start
        # A longer ring: the window of d frames ago (d + 1 when fractional) is the regressor of today's sample.
        self._ring(p + d + (1 if self.fraction else 0))
        self._blended = np.zeros(n)
        self._px = np.zeros(n)
        self._g = np.zeros(n)
        self._error = np.zeros(m)
        self._outer = np.zeros((n, n))
        self._update = np.zeros((n, m))
        self._views()

    def _views(self) -> None:
        super()._views()
        p, d = self._order, self.delay
        # The regressor of today's sample: the window d frames back (and d + 1, to blend, when fractional).
        self._past = tuple(self._lags[i + d : i + d + p].reshape(-1) for i in range(self._length))
        self._older = tuple(self._lags[i + d + 1 : i + d + 1 + p].reshape(-1) for i in range(self._length))
        self._g_column, self._px_row, self._error_row = self._g[:, None], self._px[None, :], self._error[None, :]

    @property
    def coefficients(self) -> NDArray:
        """The predictor's current coefficients (a copy), rows lag-major as :class:`ttlqg.ARPredictor`'s."""
        return self._coefficients.copy()

    def reset(self) -> None:
        """Forget the history and go back to the starting predictor."""
        super().reset()
        self._coefficients[:] = self._start
        self._gain_matrix[:] = np.eye(self._gain_matrix.shape[0]) * self._p0

    def step(self, y: NDArray) -> NDArray:
        """Update the predictor with today's sample, then return the command (no allocation)."""
        return self._advance(y, learn=self._p0 > 0)

    def predict(self) -> NDArray:
        """A frame without measurement: a zero residual, and no update (there is no new sample)."""
        return self._advance(self._zero, learn=False)

    __call__ = step

    def _advance(self, y: NDArray, *, learn: bool) -> NDArray:
        try:  # free unless it raises
            sample = self._push(y)
        except ValueError as error:
            raise self._wrong_measurement(y, error) from error
        if learn:
            self._learn(sample)
        return self._emit()

    def _learn(self, sample: NDArray) -> None:
        """One RLS update with today's sample and the window of ``d`` frames ago (class docstring).

        With a fractional delay the regressor is the blended window
        :math:`(1 - \alpha) x_{k-d} + \alpha x_{k-d-1}` (:attr:`ttlqg.ARPredictor.fraction`).
        """
        x = self._past[self._position]
        if self.fraction:
            np.multiply(x, 1.0 - self.fraction, out=self._blended)
            np.multiply(self._older[self._position], self.fraction, out=self._px)  # _px as scratch
            self._blended += self._px
            x = self._blended
        np.dot(self._gain_matrix, x, out=self._px)
        with np.errstate(over="ignore", invalid="ignore"):
            denominator = self.forgetting + float(np.dot(x, self._px))
        np.divide(self._px, denominator, out=self._g)
        np.dot(x, self._coefficients, out=self._error)
        np.subtract(sample, self._error, out=self._error)  # z_k - Theta^T x
        np.multiply(self._g_column, self._error_row, out=self._update)
        self._coefficients += self._update
        np.multiply(self._g_column, self._px_row, out=self._outer)
        self._gain_matrix -= self._outer
        self._gain_matrix /= self.forgetting
        # Directions the data stop exciting grow as 1/lambda a frame (RLS wind-up): P is
        # capped, and an update gone non-finite restarts from the batch predictor.
        trace = float(np.trace(self._gain_matrix))
        if not np.isfinite(trace) or not np.isfinite(denominator):
            self._coefficients[:] = self._start
            self._gain_matrix[:] = np.eye(self._gain_matrix.shape[0]) * self._p0
        elif trace > self._trace_cap:
            self._gain_matrix *= self._trace_cap / trace

    def state_space(self) -> ControllerStateSpace:
        """The linear controller it is now (its current coefficients, frozen)."""
        frozen = Predictive(
            ARPredictor(self._coefficients.copy(), self._mean, self._order, self.delay, np.ones(self._m), self.fraction)
        )
        return frozen.state_space()

    def __repr__(self) -> str:
        return (
            f"AdaptivePredictive(order={self._order}, delay={self.delay + self.fraction:g}, "
            f"forgetting={self.forgetting})"
        )
