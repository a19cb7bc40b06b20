r"""The steady-state Kalman predictor of disturbance models, ``h`` frames ahead, allocation-free.

A host RTC that runs a *pseudo-open-loop predictive* law (pyRTC's
``predictive_integrator``, MagAO-X's and CACAO's predictive modes) rebuilds the open-loop
disturbance of each mode every frame, :math:`z_k = \text{residual}_k - \text{applied}_k`,
asks a predictor for :math:`\hat z_{k+h}` and commands its opposite. For a ttlqg
:class:`~ttlqg.DisturbanceModel` (:math:`z_k = C x_k + v_k`, :math:`x_{k+1} = A x_k + w_k`)
the minimum-variance predictor is the steady-state Kalman filter

.. math::

    \hat x_k = (I - K C) A \hat x_{k-1} + K (z_k - \mu), \qquad
    \hat z_{k+h} = \mu + C A^h \hat x_k,

with :math:`K = P C^T (C P C^T + V)^{-1}` from the verified filter Riccati solution
:math:`P = \mathrm{dare}(A^T, C^T, W, V)` (:func:`ttlqg.solve_filter_dare`) and :math:`\mu` the
training series' mean. This is what :class:`ttlqg.LQG` does on the same model with delay
``h`` (:mod:`ttlqg.models`: a command computed from frame ``k`` first acts on frame
``k + h``): with no command weight its law is :math:`u_k = -C A^h \hat x_k`, and where the
loop applies its commands the two agree to rounding (``tests/test_pyrtc_plugin.py``). The
difference is what the filter is fed: the LQG rebuilds the pseudo-open loop from its own
commands, this predictor takes it from the host, so it stays right whatever the host does
with its predictions (a blend gain, a clip, another law before the fit).

Where a model predicts worse than the data support (its adequacy verdict), the host may
run ttlqg's data-driven predictor instead: :class:`WindowPredictor` runs a
:class:`~ttlqg.ARPredictor` (:func:`ttlqg.fit_ridge_predictor`, the fit behind the
prediction floor) over its modes with the same interface, :math:`\hat z_{k+h} = \mu +
\Theta^T [z_k - \mu, \dots, z_{k-p+1} - \mu]`.

Several models, each over its own modes (tip and tilt jointly, other modes one by one),
are stacked block-diagonally into one filter, so a frame costs two matrix-vector products
into preallocated buffers, whatever the number of blocks.

The residual the host is left with, :math:`C x_{k+h} - \hat z_{k+h}` (the disturbance's
part, without the measurement noise of frame ``k + h``), has the variance
:meth:`DisturbancePredictor.error_variance` predicts:

.. math::

    P_h = A^h P_f A^{hT} + \sum_{j<h} A^j W A^{jT}, \qquad
    P_f = P - P C^T (C P C^T + V)^{-1} C P.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

from .. import _validation as check
from ..disturbance import DisturbanceModel
from ..errors import ParameterError, ShapeError
from ..prediction import ARPredictor
from ..riccati import solve_filter_dare

__all__ = ["PredictorBlock", "DisturbancePredictor", "WindowPredictor"]


@dataclass(frozen=True)
class PredictorBlock:
    """One model and the modes it predicts.

    Attributes
    ----------
    model : DisturbanceModel
        Its measured axes are the modes, in order.
    modes : tuple of int
        Indices of those modes in the host's mode vector (``len == model.n_axes``).
    mean : tuple of float
        The training series' mean of each mode (units): the filter runs on the deviation.
    """

    model: DisturbanceModel
    modes: tuple[int, ...]
    mean: tuple[float, ...]


class DisturbancePredictor:
    """The Kalman predictor of the module docstring over ``n_modes`` modes, ``horizon`` frames ahead.

    Parameters
    ----------
    blocks : sequence of PredictorBlock
        Models and their modes; no mode in two blocks.
    n_modes : int
        Length of the host's mode vector. Modes in no block are predicted as zero (leave
        them to another predictor).
    horizon : int
        Frames ahead, ``h >= 1``: the loop delay in ttlqg's convention.

    Examples
    --------
    >>> import numpy as np, ttlqg as tt
    >>> from ttlqg.integrations.model_predictor import DisturbancePredictor, PredictorBlock
    >>> axis = tt.AxisModel(atmosphere=None, vibrations=(tt.Vibration(50.0, 0.01, 1.0),), noise_sigma=0.1)
    >>> model = tt.DisturbanceModel(axes=(axis,), fs=1000.0)
    >>> predictor = DisturbancePredictor([PredictorBlock(model, (0,), (0.0,))], n_modes=1, horizon=2)
    >>> predictor.update(np.array([0.3]))
    >>> predictor.predict().shape
    (1,)
    """

    def __init__(self, blocks: Sequence[PredictorBlock], n_modes: int, horizon: int):
        self.n_modes = check.count(n_modes, "n_modes", minimum=1)
        self.horizon = check.count(horizon, "horizon", minimum=1)
        if not blocks:
            raise ParameterError("blocks must hold at least one model")
        seen: set[int] = set()
        for block in blocks:
            if len(block.modes) != block.model.n_axes or len(block.mean) != block.model.n_axes:
                raise ShapeError(
                    f"a block's modes {block.modes} and mean must have one entry per model axis ({block.model.n_axes})"
                )
            for mode in block.modes:
                if not 0 <= mode < self.n_modes or mode in seen:
                    raise ParameterError(f"mode {mode} must be in [0, {self.n_modes}) and in one block only")
                seen.add(mode)
        self.blocks = tuple(blocks)
        transitions, gains, outputs, errors = [], [], [], []
        for block in self.blocks:
            plant = block.model.to_statespace(delay=0)
            A, C, W, V = plant.A, plant.C, plant.W, plant.V
            P = solve_filter_dare(plant).P
            innovation = C @ P @ C.T + V
            K = np.linalg.lstsq(innovation, C @ P, rcond=None)[0].T
            step = np.linalg.matrix_power(A, self.horizon)
            filtered = P - K @ C @ P
            spread = sum((np.linalg.matrix_power(A, j) @ W @ np.linalg.matrix_power(A, j).T
                          for j in range(self.horizon)), np.zeros_like(W))  # fmt: skip
            transitions.append((np.eye(A.shape[0]) - K @ C) @ A)
            gains.append(K)
            outputs.append(C @ step)
            errors.append(np.diag(C @ (step @ filtered @ step.T + spread) @ C.T))
        F = scipy.linalg.block_diag(*transitions)
        K = scipy.linalg.block_diag(*gains)
        n, p = F.shape[0], K.shape[1]
        self._n = n
        self._modes = np.array([mode for block in self.blocks for mode in block.modes], dtype=np.intp)
        mean = np.array([value for block in self.blocks for value in block.mean], dtype=float)
        self._mean = check.freeze(mean)
        self._error = check.freeze(np.concatenate(errors))
        # Each buffer is [x_hat, 1, z]: the mean folds into the products, so that a frame is
        # x_hat_k = [F, -K mu, K] [x_hat_{k-1}, 1, z_k] and z_hat_{k+h} = [C A^h, mu] [x_hat_k, 1].
        # The two buffers take turns as source and target; the 1 is never overwritten.
        self._step = check.freeze(np.hstack([F, -(K @ mean)[:, None], K]))
        self._output = check.freeze(np.hstack([scipy.linalg.block_diag(*outputs), mean[:, None]]))
        self._buffers = (np.zeros(n + 1 + p), np.zeros(n + 1 + p))
        # Modes that are one ascending run (tip and tilt: 0, 1) are read and written as a slice.
        self._run = _run_of(self._modes)
        self._measurement = np.zeros(self.n_modes)
        self._stacked = np.zeros(p)
        self._prediction = np.zeros(self.n_modes)
        self._views()
        self.reset()

    def _views(self) -> None:
        """The read-only view of the prediction (rebuilt after pickling or copying, which separate views)."""
        self._readonly = self._prediction.view()
        self._readonly.setflags(write=False)

    def __getstate__(self) -> dict:
        return {key: value for key, value in self.__dict__.items() if key != "_readonly"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._views()

    @property
    def modes(self) -> NDArray:
        """Indices of the modes the blocks predict, in their stacked order (a copy)."""
        return self._modes.copy()

    @property
    def n_states(self) -> int:
        """Total state dimension of the stacked filter."""
        return self._n

    def error_variance(self) -> NDArray:
        """Predicted variance of :math:`C x_{k+h} - \\hat z_{k+h}` per mode (units squared; 0 outside the blocks)."""
        variance = np.zeros(self.n_modes)
        variance[self._modes] = self._error
        return variance

    def reset(self) -> None:
        """Zero the state estimate (the model is kept)."""
        for buffer in self._buffers:
            buffer[:] = 0.0
            buffer[self._n] = 1.0
        self._phase = 0
        self._prediction[:] = 0.0

    def update(self, pol: ArrayLike) -> None:
        """Take the newest pseudo-open-loop vector :math:`z_k`, shape ``(n_modes,)``: one product, no allocation.

        Raises
        ------
        ShapeError
            ``pol`` does not hold ``n_modes`` values.
        """
        source, target = self._buffers[self._phase], self._buffers[1 - self._phase]
        _gather(pol, self._run, self._modes, self._measurement, source[self._n + 1 :])
        np.dot(self._step, source, out=target[: self._n])
        self._phase ^= 1

    def predict(self, out: NDArray | None = None) -> NDArray:
        r""":math:`\hat z_{k+h}` for every mode (zero outside the blocks, or ``out``'s values there).

        Parameters
        ----------
        out : ndarray, shape (n_modes,), float64, optional
            Where to write the blocks' predictions (the other modes are left as they are);
            returned. Default: an internal buffer, returned as a read-only view valid until
            the next call (copy it to keep it).
        """
        estimate = self._buffers[self._phase][: self._n + 1]
        target = self._prediction if out is None else out
        if self._run is not None:
            np.dot(self._output, estimate, out=target[self._run])
        else:
            np.dot(self._output, estimate, out=self._stacked)
            target.put(self._modes, self._stacked)
        return self._readonly if out is None else out

    def state_estimate(self) -> NDArray:
        r""":math:`\hat x_k` of the stacked filter (a copy)."""
        return self._buffers[self._phase][: self._n].copy()


def _gather(pol: ArrayLike, run: slice | None, modes: NDArray, scratch: NDArray, out: NDArray) -> None:
    """``pol[modes]`` into ``out``, cast, without allocating: a slice for a run, else through ``scratch``.

    ``scratch`` is float64 of the host's ``(n_modes,)``; a ``pol`` of another shape raises
    :class:`~ttlqg.errors.ShapeError`.
    """
    try:
        if np.shape(pol) != scratch.shape:
            raise ValueError("wrong shape")
        if run is not None:
            np.copyto(out, pol[run], casting="same_kind")
        else:
            np.copyto(scratch, pol, casting="same_kind")
            np.take(scratch, modes, out=out)
    except (ValueError, TypeError) as error:
        raise ShapeError(f"pol must have shape {scratch.shape}, got {np.shape(pol)}") from error


def _run_of(modes: NDArray) -> slice | None:
    """The slice of ``modes`` when they are one ascending run (read and written without a gather)."""
    first = int(modes[0])
    return slice(first, first + modes.size) if np.array_equal(modes, np.arange(first, first + modes.size)) else None


class WindowPredictor:
    """ttlqg's data-driven predictor (:class:`~ttlqg.ARPredictor`) over some of ``n_modes`` modes, allocation-free.

    Parameters
    ----------
    predictor : ARPredictor
        A whole-frame horizon (``fraction == 0``); its axes are ``modes``, in order; its
        ``delay`` is the horizon.
    modes : sequence of int
        Indices of those modes in the host's mode vector.
    n_modes : int
        Length of the host's mode vector.
    """

    def __init__(self, predictor: ARPredictor, modes: Sequence[int], n_modes: int):
        if not isinstance(predictor, ARPredictor) or predictor.fraction:
            raise ParameterError("predictor must be a ttlqg.ARPredictor with a whole-frame horizon")
        self.n_modes = check.count(n_modes, "n_modes", minimum=1)
        self.predictor = predictor
        self.horizon = predictor.delay
        self._modes = np.array(modes, dtype=np.intp)
        m, p = predictor.n_axes, predictor.order
        if self._modes.size != m or len(set(self._modes.tolist())) != m or not all(0 <= i < n_modes for i in modes):
            raise ParameterError(f"modes {tuple(modes)} must be {m} distinct indices in [0, {n_modes})")
        self._order = p
        self._coefficients = check.freeze(np.asarray(predictor.coefficients, dtype=float).copy())
        self._mean = check.freeze(np.asarray(predictor.mean, dtype=float).copy())
        self._run = _run_of(self._modes)
        # A doubled ring: each sample is written at i and i + p, so the p newest, newest
        # first, are the contiguous rows i .. i + p - 1 (one precomputed view each).
        self._lags = np.zeros((2 * p, m))
        self._sample = np.zeros(m)
        self._measurement = np.zeros(self.n_modes)
        self._stacked = np.zeros(m)
        self._prediction = np.zeros(self.n_modes)
        self._views()
        self.reset()

    def _views(self) -> None:
        """Each window, each ring row and the read-only prediction as views (rebuilt after pickling or copying)."""
        p = self._order
        self._windows = tuple(self._lags[i : i + p].reshape(-1) for i in range(p))
        self._rows = tuple((self._lags[i], self._lags[i + p]) for i in range(p))
        self._readonly = self._prediction.view()
        self._readonly.setflags(write=False)

    def __getstate__(self) -> dict:
        return {key: value for key, value in self.__dict__.items() if key not in ("_windows", "_rows", "_readonly")}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._views()

    @property
    def modes(self) -> NDArray:
        """Indices of its modes (a copy)."""
        return self._modes.copy()

    def error_variance(self) -> NDArray:
        """Its training mean square error per mode (units squared; 0 outside its modes)."""
        variance = np.zeros(self.n_modes)
        variance[self._modes] = self.predictor.training_variance
        return variance

    def reset(self) -> None:
        """Forget the history (it restarts at the training mean)."""
        self._lags[:] = 0.0
        self._position = 0
        self._prediction[:] = 0.0

    def update(self, pol: ArrayLike) -> None:
        """Take the newest ``(n_modes,)`` pseudo-open-loop vector (no allocation).

        Raises
        ------
        ShapeError
            ``pol`` does not hold ``n_modes`` values.
        """
        _gather(pol, self._run, self._modes, self._measurement, self._sample)
        self._sample -= self._mean
        self._position = (self._position - 1) % self._order
        first, second = self._rows[self._position]
        first[:] = self._sample
        second[:] = self._sample

    def predict(self, out: NDArray | None = None) -> NDArray:
        """The prediction ``horizon`` frames ahead of its modes (zero elsewhere, or ``out``'s values there).

        Parameters
        ----------
        out : ndarray, shape (n_modes,), float64, optional
            Where to write (returned); default an internal buffer, returned read-only.
        """
        target = self._prediction if out is None else out
        np.dot(self._windows[self._position], self._coefficients, out=self._stacked)
        self._stacked += self._mean
        if self._run is not None:
            target[self._run] = self._stacked
        else:
            target.put(self._modes, self._stacked)
        return self._readonly if out is None else out
