r"""Zernike modes on a circular pupil, Noll-normalised (unit RMS over the pupil).

=====  ================  ===============================================
Noll   name              :math:`Z(\rho, \theta)`
=====  ================  ===============================================
2      tip               :math:`2 \rho \cos\theta`
3      tilt              :math:`2 \rho \sin\theta`
4      focus             :math:`\sqrt{3}\,(2\rho^2 - 1)`
5      astig_oblique     :math:`\sqrt{6}\,\rho^2 \sin 2\theta`
6      astig_vertical    :math:`\sqrt{6}\,\rho^2 \cos 2\theta`
7      coma_vertical     :math:`\sqrt{8}\,(3\rho^3 - 2\rho) \sin\theta`
8      coma_horizontal   :math:`\sqrt{8}\,(3\rho^3 - 2\rho) \cos\theta`
=====  ================  ===============================================

A coefficient of 1 is one radian RMS of wavefront phase; a unit tip moves the PSF by
:math:`2/\pi` of :math:`\lambda/D`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..errors import ParameterError

__all__ = ["MODE_NAMES", "zernike_basis"]

MODE_NAMES = ("tip", "tilt", "focus", "astig_oblique", "astig_vertical", "coma_vertical", "coma_horizontal")


def zernike_basis(names: tuple[str, ...], rho: NDArray, theta: NDArray) -> NDArray:
    """Evaluate Noll-normalised Zernike modes.

    Parameters
    ----------
    names : tuple of str
        Mode names from :data:`MODE_NAMES`.
    rho, theta : ndarray
        Normalised radius (1 at the pupil edge) and angle, same shape.

    Returns
    -------
    ndarray, shape (n_modes,) + rho.shape
        Mode values (unit RMS over the unit disc).
    """
    formulas = {
        "tip": lambda: 2 * rho * np.cos(theta),
        "tilt": lambda: 2 * rho * np.sin(theta),
        "focus": lambda: np.sqrt(3) * (2 * rho**2 - 1),
        "astig_oblique": lambda: np.sqrt(6) * rho**2 * np.sin(2 * theta),
        "astig_vertical": lambda: np.sqrt(6) * rho**2 * np.cos(2 * theta),
        "coma_vertical": lambda: np.sqrt(8) * (3 * rho**3 - 2 * rho) * np.sin(theta),
        "coma_horizontal": lambda: np.sqrt(8) * (3 * rho**3 - 2 * rho) * np.cos(theta),
    }
    unknown = [name for name in names if name not in formulas]
    if unknown:
        raise ParameterError(f"modes must be among {MODE_NAMES}, got unknown {unknown}")
    return np.stack([formulas[name]() for name in names])
