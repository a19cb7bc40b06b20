r"""Pseudo-open-loop reconstruction from closed-loop telemetry.

Two sign conventions meet here, and the function takes either:

* **AO telemetry** (Keck II's tip-tilt files, and the default): the recorded
  command is the correction, which the corrector *subtracts* from the disturbance,
  :math:`y_k = \mathrm{ol}_k - c_{k-d}`, so :math:`\mathrm{pol}_k = y_k + c_{k-d}`.
* **ttlqg's own runs** (:func:`ttlqg.simulate`, :func:`ttlqg.replay`): the command is
  the corrector's position, which *adds* to the measurement,
  :math:`y_k = \mathrm{ol}_k + u_{k-d}`, so :math:`\mathrm{pol}_k = y_k - u_{k-d}`
  (``commands_add=True``).

Residuals and commands must be in the same units; ``d`` is the loop delay in frames. A
fractional delay ``d + alpha`` (a corrector that moves during the exposure) blends the two
neighbouring commands as :meth:`ttlqg.StateSpace.with_delay` does,
:math:`(1 - \alpha) c_{k-d} + \alpha c_{k-d-1}`.
"""

from __future__ import annotations

import numbers

from numpy.typing import ArrayLike, NDArray

from .. import _validation as check
from ..errors import ShapeError
from ..models import split_delay

__all__ = ["pseudo_open_loop"]


def pseudo_open_loop(residuals: ArrayLike, commands: ArrayLike, delay: float, *, commands_add: bool = False) -> NDArray:
    """Rebuild the open-loop disturbance: ``pol_k = residual_k + command_{k-delay}``.

    Parameters
    ----------
    residuals : array_like, shape (n_samples, n_axes)
        Closed-loop measurements ``y_k``.
    commands : array_like, shape (n_samples, n_axes)
        Commands recorded at the same frames, same units.
    delay : float
        Loop delay ``>= 0`` in frames, whole or fractional (module docstring).
    commands_add : bool, optional
        False (default, AO telemetry): the correction subtracts, ``pol = y + c``.
        True (ttlqg runs): the corrector position adds, ``pol = y - u``.

    Returns
    -------
    ndarray, shape (n_samples - ceil(delay), n_axes)
        ``pol`` for frames ``ceil(delay) ... n_samples - 1`` (float64).
    """
    y = check.as_series(residuals, "residuals", min_length=1)
    u = check.as_series(commands, "commands", min_length=1)
    if isinstance(delay, numbers.Integral):
        d, alpha = check.frame_count(delay, "delay"), 0.0
    else:
        d, alpha = split_delay(check.positive(delay, "delay", allow_zero=True))
    if y.shape != u.shape:
        raise ShapeError(f"commands must have the shape of residuals {y.shape}, got {u.shape}")
    first = d + (1 if alpha else 0)  # the first frame whose commands are all recorded
    if first >= y.shape[0]:
        raise ShapeError(f"delay={delay} must be shorter than the series ({y.shape[0]} samples)")
    n = y.shape[0]
    earlier = u[first - d : n - d]
    if alpha:
        earlier = (1.0 - alpha) * earlier + alpha * u[: n - d - 1]
    return y[first:] - earlier if commands_add else y[first:] + earlier
