r"""The bench's hot path: pupil to detector by matrix Fourier transforms over the lit pixels only.

The three planes of :class:`~ttlqg.optics.SimulatedBench` are discrete Fourier transforms on
an ``n x n`` periodic grid (``norm="ortho"``: a factor ``1/n`` per 2-D transform). Each plane
holds light in a small part of its grid, so each transform is computed as a matrix Fourier
transform (MFT) between those parts, exactly the same sums as the FFTs:

1. **Pupil to focal plane, only where the mask acts.** The focal-plane mask :math:`M` differs
   from one only within a few lambda/D of the axis (its phase ramp sits under a Gaussian
   envelope). Writing :math:`M = 1 + \Delta`, the field after the mask is the unmasked field
   plus :math:`F\Delta`, and the inverse transform of the unmasked part is the pupil itself.
   So the focal field is needed only on the box of frequencies where :math:`|\Delta|` exceeds
   single-precision rounding: :math:`F = A_r P A_c` from the pupil's bounding box ``P``.
2. **Back to the Lyot plane, only where the stop transmits.** The Lyot field is
   :math:`(P + B_r (F\Delta) B_c)\,S` on the bounding box of the stop ``S`` (its main aperture
   and the pinhole).
3. **Lyot to detector, only the pixels read.** :math:`G = D_r L D_c`, the centred
   ``detector_pixels`` crop directly, in natural (not FFT) order.

Each transform is one product on each side with matrices of complex exponentials computed once
(``exp(-2 pi i k x / n)`` for the signed grid coordinates ``k``, ``x`` of the boxes), in
``complex64``. On the default 320 x 320 bench that is about 1.5 M complex multiply-adds where
the three pruned FFT planes were about 5 M, and no zero-filled grid is touched. Truncating
:math:`\Delta` below ``eps(float32) * max|Delta|`` is the only approximation beyond the FFT's
own rounding (tested against the double-precision full transforms,
:meth:`~ttlqg.optics.SimulatedBench.fields`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..errors import ParameterError

__all__ = ["MatrixPropagator"]

_MASK_TOLERANCE = float(np.finfo(np.float32).eps)
"""|Delta| kept above this fraction of its peak: what single precision resolves anyway."""


def signed_coordinates(index: NDArray, n: int) -> NDArray:
    """Grid coordinate of each FFT-layout index (``0 .. n-1`` -> ``-n//2 .. n - n//2 - 1``)."""
    return (np.asarray(index) + n // 2) % n - n // 2


def _span(coordinates: NDArray) -> NDArray:
    """Every coordinate from the smallest to the largest of ``coordinates`` (a bounding interval)."""
    if coordinates.size == 0:
        return np.zeros(0, dtype=int)
    return np.arange(coordinates.min(), coordinates.max() + 1)


def _dft_matrix(k: NDArray, x: NDArray, n: int, sign: float, scale: float = 1.0) -> NDArray:
    """``scale * exp(sign 2 pi i k x / n)`` for rows ``k`` and columns ``x``, computed in double precision."""
    return (scale * np.exp(sign * 2j * np.pi * np.outer(k, x) / n)).astype(np.complex64)


def _ordered_product(left: NDArray, middle: NDArray, right: NDArray) -> tuple[bool, NDArray]:
    """Whether ``left @ (middle @ right)`` costs fewer multiplications than ``(left @ middle) @ right``,
    and the intermediate buffer for that order."""
    a, b = left.shape
    c, d = right.shape
    right_first = b * c * d + a * b * d < a * b * c + a * c * d
    shape = (b, d) if right_first else (a, c)
    return right_first, np.empty(shape, dtype=np.complex64)


class MatrixPropagator:
    """Pupil field to detector field of a bench's optics, by matrix Fourier transforms (module docstring).

    Parameters
    ----------
    n : int
        Grid size of the Fourier optics (``BenchConfig.n_fft``).
    pupil_index : ndarray of int
        Flat FFT-layout indices of the pupil pixels (the order of the pupil values given to
        :meth:`detector_field`).
    fpm : ndarray, shape (n, n), complex
        Focal-plane mask, FFT layout.
    stop : ndarray, shape (n, n), real
        Lyot-stop transmission (main aperture and pinhole), FFT layout.
    detector_pixels : int
        Side of the centred detector crop.
    """

    def __init__(self, n: int, pupil_index: NDArray, fpm: NDArray, stop: NDArray, detector_pixels: int):
        self.n = n
        rows, columns = np.divmod(np.asarray(pupil_index), n)
        rows, columns = signed_coordinates(rows, n), signed_coordinates(columns, n)
        pupil_rows, pupil_columns = _span(rows), _span(columns)
        self._pupil = np.zeros((pupil_rows.size, pupil_columns.size), dtype=np.complex64)
        self._pupil_at = (rows - pupil_rows[0]) * pupil_columns.size + (columns - pupil_columns[0])

        # The focal box: a square of frequencies |k| <= K holding every |Delta| worth keeping.
        delta = np.asarray(fpm, dtype=np.complex128) - 1.0
        magnitude = np.abs(delta)
        kept = magnitude > _MASK_TOLERANCE * magnitude.max() if magnitude.max() > 0 else np.zeros_like(magnitude, bool)
        ky, kx = np.nonzero(kept)
        if ky.size:
            reach = int(max(np.abs(signed_coordinates(ky, n)).max(), np.abs(signed_coordinates(kx, n)).max()))
            focal = np.arange(-reach, reach + 1) if 2 * reach + 1 < n else signed_coordinates(np.arange(n), n)
        else:  # a mask that does nothing: the Lyot plane is the pupil
            focal = np.zeros(0, dtype=int)
        self._delta = delta[np.ix_(focal % n, focal % n)].astype(np.complex64)

        # The Lyot box: the stop's bounding rows and columns (the pinhole shares the aperture's rows).
        stop = np.asarray(stop, dtype=np.float32)
        stop_rows, stop_columns = np.nonzero(stop)
        lyot_rows = np.unique(signed_coordinates(stop_rows, n))
        lyot_columns = np.unique(signed_coordinates(stop_columns, n))
        self._stop = stop[np.ix_(lyot_rows % n, lyot_columns % n)]
        # Pupil pixels that the stop's box holds (the others are blocked): where they land in it.
        if not lyot_rows.size:
            raise ParameterError("stop must transmit somewhere, got a stop of zeros")
        row_at = np.searchsorted(lyot_rows, rows).clip(max=lyot_rows.size - 1)
        column_at = np.searchsorted(lyot_columns, columns).clip(max=lyot_columns.size - 1)
        inside = (lyot_rows[row_at] == rows) & (lyot_columns[column_at] == columns)
        self._pupil_kept = np.flatnonzero(inside)
        self._lyot_at = row_at[inside] * lyot_columns.size + column_at[inside]

        half = detector_pixels // 2
        detector = np.arange(-half, detector_pixels - half)
        # Each 2-D transform is left @ plane @ right; its ortho scale 1/n rides on the left matrix.
        self._to_focal = (_dft_matrix(focal, pupil_rows, n, -1, 1 / n), _dft_matrix(pupil_columns, focal, n, -1))
        self._to_lyot = (_dft_matrix(lyot_rows, focal, n, 1, 1 / n), _dft_matrix(focal, lyot_columns, n, 1))
        self._to_detector = (
            _dft_matrix(detector, lyot_rows, n, -1, 1 / n),
            _dft_matrix(lyot_columns, detector, n, -1),
        )
        self._focal = np.empty((focal.size, focal.size), dtype=np.complex64)
        self._focal_order = _ordered_product(self._to_focal[0], self._pupil, self._to_focal[1])
        self._lyot = np.empty(self._stop.shape, dtype=np.complex64)
        self._lyot_order = _ordered_product(self._to_lyot[0], self._focal, self._to_lyot[1])
        self._detector = np.empty((detector_pixels, detector_pixels), dtype=np.complex64)
        self._detector_order = _ordered_product(self._to_detector[0], self._lyot, self._to_detector[1])

    @property
    def boxes(self) -> dict[str, tuple[int, int]]:
        """Shapes of the pupil, focal and Lyot boxes the transforms run over."""
        return {"pupil": self._pupil.shape, "focal": self._focal.shape, "lyot": self._lyot.shape}

    def detector_field(self, pupil_values: NDArray) -> NDArray:
        """The detector's complex field, centred crop in natural order, for the pupil's values.

        Parameters
        ----------
        pupil_values : ndarray, complex
            The pupil field at ``pupil_index`` (the constructor's order).

        Returns
        -------
        ndarray, shape (detector_pixels, detector_pixels), complex64
            A buffer overwritten by the next call.
        """
        self._pupil.reshape(-1)[self._pupil_at] = pupil_values
        _product(self._to_focal, self._pupil, self._focal_order, self._focal)
        self._focal *= self._delta
        _product(self._to_lyot, self._focal, self._lyot_order, self._lyot)
        self._lyot.reshape(-1)[self._lyot_at] += pupil_values[self._pupil_kept]
        self._lyot *= self._stop
        return _product(self._to_detector, self._lyot, self._detector_order, self._detector)


def _product(pair: tuple[NDArray, NDArray], middle: NDArray, order: tuple[bool, NDArray], out: NDArray) -> NDArray:
    """``pair[0] @ middle @ pair[1]`` into ``out``, in the cheaper order."""
    left, right = pair
    right_first, buffer = order
    if right_first:
        np.matmul(middle, right, out=buffer)
        return np.matmul(left, buffer, out=out)
    np.matmul(left, middle, out=buffer)
    return np.matmul(buffer, right, out=out)
