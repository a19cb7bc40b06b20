r"""FAST processing: from a coronagraphic image to the complex fringe term :math:`I_-`.

The image's Fourier transform (its OTF) holds a central lobe (the Lyot aperture's
autocorrelation, radius ``lyot_diameter``) and two side lobes centred at
:math:`\pm\xi_0` (the pinhole's cross-correlation with the aperture, radius
:math:`(d_L + d_p)/2`). In a detector of ``N`` pixels sampled at ``s`` pixels per
lambda/D, a pupil-plane separation of ``x`` (units of D) is FFT frequency ``x N / s``:
the geometry gives the side lobe's position, nothing is hard-coded in pixels.

:math:`I_- = \mathcal F^{-1}[\mathcal F[I] \cdot M]` with ``M`` the disc mask on the
``+xi_0`` side lobe. The measurement uses the real and imaginary parts of
:math:`I_-` in a disc around the image centre (the region low-order modes modulate).
Every step is linear in the image.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.fft
from numpy.typing import NDArray

from .. import _validation as check
from ..errors import NonFiniteError, ShapeError
from .config import BenchConfig

__all__ = ["SidelobeGeometry", "sidelobe_geometry", "FastSensor", "validate_frame"]


@dataclass(frozen=True)
class SidelobeGeometry:
    """Where the MTF lobes of a FAST image lie, in FFT pixels of the detector image.

    Attributes
    ----------
    shape : tuple of int
        Image shape.
    center : tuple of float
        ``(ky, kx)`` offset of the ``+xi_0`` side lobe from the zero frequency.
    radius : float
        Side-lobe radius.
    central_radius : float
        Central-lobe radius.
    sampling : float
        Pixels per lambda/D of the detector.
    """

    shape: tuple[int, int]
    center: tuple[float, float]
    radius: float
    central_radius: float
    sampling: float

    def to_dict(self) -> dict[str, Any]:
        """Every field, JSON-ready."""
        return {"shape": list(self.shape), "center": list(self.center), "radius": self.radius,
                "central_radius": self.central_radius, "sampling": self.sampling}  # fmt: skip

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> SidelobeGeometry:
        """Build from :meth:`to_dict` output, or any mapping with its keys (an HDF5 group's attributes)."""
        return cls(
            shape=tuple(int(v) for v in values["shape"]),
            center=tuple(float(v) for v in values["center"]),
            radius=float(values["radius"]),
            central_radius=float(values["central_radius"]),
            sampling=float(values["sampling"]),
        )

    def sidelobe_mask(self) -> NDArray:
        """Boolean mask of the side lobe, in FFT layout (zero frequency at index 0)."""
        ky, kx = _frequencies(self.shape)
        return np.hypot(ky - self.center[0], kx - self.center[1]) <= self.radius

    def central_mask(self) -> NDArray:
        """Boolean mask of the central lobe, in FFT layout."""
        ky, kx = _frequencies(self.shape)
        return np.hypot(ky, kx) <= self.central_radius


def sidelobe_geometry(config: BenchConfig) -> SidelobeGeometry:
    """Side-lobe geometry of a bench from its optical configuration.

    Parameters
    ----------
    config : BenchConfig
        Lyot stop, pinhole and detector sampling.

    Returns
    -------
    SidelobeGeometry
    """
    n = config.detector_pixels
    scale = n / config.sampling  # FFT pixels per unit of D
    return SidelobeGeometry(
        shape=(n, n),
        center=(0.0, config.pinhole_offset * scale),
        radius=(config.lyot_diameter + config.pinhole_diameter) / 2 * scale,
        central_radius=config.lyot_diameter * scale,
        sampling=config.sampling,
    )


def validate_frame(image: NDArray, shape: tuple[int, int]) -> NDArray:
    """Check a camera frame: real numeric, the expected shape, every pixel finite.

    Parameters
    ----------
    image : ndarray
        The frame.
    shape : tuple of int
        Expected shape.

    Returns
    -------
    ndarray
        The frame as float64.
    """
    array = np.asarray(image)
    if array.dtype.kind not in "biuf":
        raise ShapeError(f"image must be a real numeric array, got dtype {array.dtype}")
    if array.shape != tuple(shape):
        raise ShapeError(f"image must have shape {tuple(shape)}, got {array.shape}")
    bad = ~np.isfinite(array)
    if bad.any():
        raise NonFiniteError(
            f"image must be finite, found {int(bad.sum())} NaN/inf pixel(s), first at {np.argwhere(bad)[0].tolist()}"
        )
    return array.astype(np.float64, copy=False)


class FastSensor:
    """The linear FAST chain: image -> :math:`I_-` -> feature vector (real, imaginary parts).

    Parameters
    ----------
    geometry : SidelobeGeometry
        From :func:`sidelobe_geometry`.
    region_radius : float, optional
        Radius of the measurement region around the image centre, in lambda/D. Default 4
        (a wider region adds pixels that carry noise but little signal).
    """

    def __init__(self, geometry: SidelobeGeometry, region_radius: float = 4.0):
        self.geometry = geometry
        self.region_radius = check.positive(region_radius, "region_radius")
        self._mask = geometry.sidelobe_mask()
        ny, nx = geometry.shape
        y, x = np.meshgrid(np.arange(ny) - ny // 2, np.arange(nx) - nx // 2, indexing="ij")
        self.region = np.flatnonzero(np.hypot(y, x) <= self.region_radius * geometry.sampling)
        if self.region.size == 0:
            raise ShapeError(f"region_radius={region_radius} lambda/D holds no pixel")

    @property
    def n_features(self) -> int:
        """Length of the feature vector (twice the region's pixel count)."""
        return 2 * self.region.size

    def i_minus(self, image: NDArray) -> NDArray:
        """The complex fringe term :math:`I_-` of a frame (full frame, complex128)."""
        frame = validate_frame(image, self.geometry.shape)
        return scipy.fft.ifft2(scipy.fft.fft2(frame) * self._mask)

    def features(self, image: NDArray) -> NDArray:
        """``[Re I_-, Im I_-]`` over the measurement region."""
        values = self.i_minus(image).reshape(-1)[self.region]
        return np.concatenate([values.real, values.imag])

    def linear_map(self, weights: NDArray) -> NDArray:
        """Fold ``weights @ features(image)`` into one map on the pixels.

        For weights ``(n_out, n_features)`` returns ``(n_out, n_pixels)`` such that
        ``weights @ features(I) == map @ I.ravel()`` for every image ``I``. With
        :math:`I_- = h \\circledast I` (``h`` the inverse FFT of the mask), each row is
        ``Re fft2(mask * ifft2(W))`` with ``W = a - i b`` the weights on the real and
        imaginary parts placed at the region's pixels.
        """
        weights = np.atleast_2d(weights)
        if weights.shape[1] != self.n_features:
            raise ShapeError(f"weights must have shape (n, {self.n_features}), got {weights.shape}")
        ny, nx = self.geometry.shape
        rows = np.empty((weights.shape[0], ny * nx))
        half = self.region.size
        for index, row in enumerate(weights):
            scattered = np.zeros(ny * nx, dtype=complex)
            scattered[self.region] = row[:half] - 1j * row[half:]
            folded = scipy.fft.fft2(self._mask * scipy.fft.ifft2(scattered.reshape(ny, nx)))
            rows[index] = folded.real.reshape(-1)
        return rows


def _frequencies(shape: tuple[int, int]) -> tuple[NDArray, NDArray]:
    ny, nx = shape
    return np.meshgrid(np.fft.fftfreq(ny) * ny, np.fft.fftfreq(nx) * nx, indexing="ij")
