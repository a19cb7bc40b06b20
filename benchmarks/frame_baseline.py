"""Today's frame, kept as the benchmark's baseline: the simulated bench's hot path as of commit 8dcfdba.

:class:`BaselineBench` is ttlqg's own ``SimulatedBench`` with the frame computation of
``src/ttlqg/optics/simulated.py`` at 8dcfdba, the code the bench-speed issue measured:
three planes of pruned FFTs in single precision (the full 2-D inverse transform between
the focal plane and the Lyot stop), the image cropped in double precision, numpy's Poisson
after a first photon drawn ahead, and numpy's float32 normals for the read noise.
Everything else (geometry, mirror, clock, ``get_frame``) is the package's own, shared by
both, so ``benchmarks/bench_fast.py`` times the two hot paths against each other in the
same run. Not part of the package; nothing else imports it.
"""

from __future__ import annotations

import numpy as np
import scipy.fft
from numpy.typing import ArrayLike, NDArray

from ttlqg import _validation as check
from ttlqg.optics import BenchConfig, SimulatedBench

__all__ = ["BaselineBench"]


class BaselineBench(SimulatedBench):
    """The simulated bench with 8dcfdba's image and noise (module docstring).

    Parameters
    ----------
    config : BenchConfig, optional
        The bench (Fourier fidelity); SEAL-like defaults if omitted.
    """

    def __init__(self, config: BenchConfig | None = None):
        super().__init__(config)
        n = self.config.n_fft
        # Rows the pupil and the Lyot stop light (FFT layout), for the pruned transforms.
        self._pupil_rows = np.unique(self._pupil_index // n)
        self._pupil_band = np.zeros((self._pupil_rows.size, n), dtype=np.complex64)
        rows, columns = np.divmod(self._pupil_index, n)
        self._pupil_in_band = np.searchsorted(self._pupil_rows, rows) * n + columns
        self._grid = np.zeros((n, n), dtype=np.complex64)
        self._lyot_rows = np.flatnonzero(self._lyot.any(axis=1))
        self._lyot_band = self._lyot[self._lyot_rows]
        self._first_photon = np.empty(self.frame_shape)

    def _expected_counts(self, command: NDArray, photons: float) -> NDArray:
        """Mean counts per pixel (8dcfdba: the intensity times the photons, a pass of its own)."""
        return self.intensity(command) * photons

    def intensity(self, command: ArrayLike) -> NDArray:
        """Noise-free detector intensity (8dcfdba: the crop of the pruned FFT planes, float64)."""
        final = self._detector_field(command)
        image = np.empty(self.frame_shape)
        for out_rows, rows in self._crop_blocks:
            for out_columns, columns in self._crop_blocks:
                block = final[rows, columns]
                image[out_rows, out_columns] = block.real**2 + block.imag**2
        return image

    def _detector_field(self, command: ArrayLike) -> NDArray:
        """The last plane in FFT layout, by pruned transforms over the lit rows (8dcfdba)."""
        coefficients = check.as_finite(command, "command").reshape(-1) + self._offset
        phase = coefficients @ self._modes + self._uncorrectable
        band = self._pupil_band
        band.reshape(-1)[self._pupil_in_band] = self._pupil_value * np.exp(1j * phase)
        grid = self._grid
        grid[:] = 0
        grid[self._pupil_rows] = scipy.fft.fft(band, axis=1, norm="ortho")
        focal = scipy.fft.fft(grid, axis=0, norm="ortho", overwrite_x=True)
        focal *= self._fpm
        lyot = scipy.fft.ifft2(focal, norm="ortho", overwrite_x=True)
        lit = lyot[self._lyot_rows]
        lit *= self._lyot_band
        grid[:] = 0
        grid[self._lyot_rows] = scipy.fft.fft(lit, axis=1, norm="ortho", overwrite_x=True)
        return scipy.fft.fft(grid, axis=0, norm="ortho", overwrite_x=True)

    def _detect(self, expected: NDArray) -> NDArray:
        """Shot noise from the first photon drawn ahead and numpy's Poisson for the rest (8dcfdba)."""
        c = self.config
        self.prepare_noise()
        self._noise_ready = False
        first = self._first_photon
        photon = first <= expected  # pixels with at least one photon
        lit = np.flatnonzero(photon)
        image = photon.astype(np.float32)
        image.reshape(-1)[lit] += self._rng.poisson(expected.reshape(-1)[lit] - first.reshape(-1)[lit])
        if c.read_noise > 0:
            image += self._read_noise
        if c.full_well is not None:
            np.clip(image, None, c.full_well, out=image)
        return image

    def _draw_noise(self) -> None:
        self._rng.standard_exponential(out=self._first_photon)
        if self.config.read_noise > 0:
            self._rng.standard_normal(dtype=np.float32, out=self._read_noise)
            self._read_noise *= self.config.read_noise
        self._noise_ready = True
