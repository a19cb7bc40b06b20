"""Today's frame, kept as the benchmark's baseline: the simulated bench as of commit 8dcfdba.

This is ttlqg's own ``SimulatedBench`` (``src/ttlqg/optics/simulated.py`` at 8dcfdba, the
code the bench-speed issue measured), unchanged but for its imports, so that
``benchmarks/bench_fast.py`` times today's frame against it in the same run on the same
machine instead of quoting figures measured elsewhere. Three planes of pruned FFTs in
single precision, numpy's Poisson after a first photon drawn ahead, numpy's float32
normals for the read noise. Not part of the package; nothing else imports it.
"""

from __future__ import annotations

import numpy as np
import scipy.fft
from numpy.typing import ArrayLike, NDArray

from ttlqg import _validation as check
from ttlqg.errors import ParameterError, ShapeError
from ttlqg.optics.config import BenchConfig
from ttlqg.optics.protocol import DM_CHANNELS, Frame
from ttlqg.optics.zernike import zernike_basis

__all__ = ["BaselineBench"]


class BaselineBench:
    """The simulated FAST bench (module docstring). Runs offline: time advances per frame.

    Parameters
    ----------
    config : BenchConfig, optional
        The bench; SEAL-like defaults if omitted.
    """

    def __init__(self, config: BenchConfig | None = None):
        self.config = config or BenchConfig()
        c = self.config
        n, pupil = c.n_fft, c.pupil_pixels
        index = np.arange(n) - n // 2
        y, x = np.meshgrid(index, index, indexing="ij")
        # Pupil plane (units of D) and focal plane (units of lambda/D), centred grids.
        px, py = x / pupil, y / pupil
        radius = np.hypot(px, py) * 2
        inside = radius <= 1.0
        modes = zernike_basis(c.modes, np.where(inside, radius, 0.0), np.arctan2(py, px)) * inside
        static = np.zeros(len(c.modes))
        uncorrectable = np.zeros((n, n))  # aberrations in modes the mirror does not have
        for name, value in c.static_aberration.items():
            if name in c.modes:
                static[c.modes.index(name)] += value
            else:
                extra = zernike_basis((name,), np.where(inside, radius, 0.0), np.arctan2(py, px))[0] * inside
                uncorrectable += value * extra
        static[0] += c.misalignment[0]
        static[1] += c.misalignment[1]
        self._offset = static
        # Only pupil pixels carry light: keep the modes there (FFT layout, flat indices).
        uncorrectable = np.fft.ifftshift(uncorrectable).reshape(-1)
        self._pupil_index = np.flatnonzero(np.fft.ifftshift(inside))
        self._modes = np.fft.ifftshift(modes, axes=(1, 2)).reshape(len(c.modes), -1)[:, self._pupil_index]
        self._uncorrectable = uncorrectable[self._pupil_index]
        self._pupil_value = float(1.0 / np.sqrt(inside.sum()))
        self._pupil_field = np.zeros(n * n, dtype=np.complex64)
        ux, uy = x / c.sampling, y / c.sampling
        envelope = np.exp(-(ux**2 + uy**2) / (2 * c.fpm_width**2))
        self._fpm = np.fft.ifftshift(np.exp(-2j * np.pi * c.pinhole_offset * ux * envelope)).astype(np.complex64)
        main = np.hypot(px, py) <= c.lyot_diameter / 2
        pinhole = np.hypot(px - c.pinhole_offset, py) <= c.pinhole_diameter / 2
        self._set_lyot_stop(np.fft.ifftshift((main | pinhole).astype(np.float32)))
        self._lyot_main = np.fft.ifftshift(main.astype(float))
        # Rows the pupil and the Lyot stop light (FFT layout), for the pruned transforms.
        self._pupil_rows = np.unique(self._pupil_index // n)
        self._pupil_band = np.zeros((self._pupil_rows.size, n), dtype=np.complex64)
        rows, columns = np.divmod(self._pupil_index, n)
        self._pupil_in_band = np.searchsorted(self._pupil_rows, rows) * n + columns
        self._grid = np.zeros((n, n), dtype=np.complex64)
        # The centred detector crop in FFT layout: rows (and columns) -d/2 .. d/2 - 1,
        # two contiguous blocks of the grid, read without shifting the whole plane.
        half = c.detector_pixels // 2
        self._crop_blocks = (
            (slice(0, half), slice(n - half, n)),
            (slice(half, c.detector_pixels), slice(0, c.detector_pixels - half)),
        )
        self._rng = np.random.default_rng(c.seed)
        self._first_photon = np.empty(self.frame_shape)
        self._read_noise = np.empty(self.frame_shape, dtype=np.float32)
        self._noise_ready = False
        self._channels = {name: np.zeros(len(c.modes)) for name in DM_CHANNELS}
        self._position = np.zeros(len(c.modes))
        self._exposure = c.exposure
        self._time = 0.0
        self._counter = -1
        self.clipped = False

    # ------------------------------------------------------------------ Optics protocol

    @property
    def modes(self) -> tuple[str, ...]:
        """Mirror modes, in command order."""
        return self.config.modes

    @property
    def frame_shape(self) -> tuple[int, int]:
        """Detector image shape."""
        return (self.config.detector_pixels, self.config.detector_pixels)

    @property
    def max_command(self) -> float:
        """Actuator range per mode, radians RMS."""
        return self.config.max_command

    @property
    def exposure(self) -> float:
        """Exposure time in seconds."""
        return self._exposure

    @exposure.setter
    def exposure(self, seconds: float) -> None:
        seconds = check.positive(seconds, "exposure")
        limit = 1.0 / self.config.frame_rate - self.config.readout_time
        if seconds > limit + 1e-12:
            raise ParameterError(f"exposure must be <= 1/frame_rate - readout_time = {limit:g} s, got {seconds:g}")
        self._exposure = seconds

    def set_dm(self, channel: str, command: ArrayLike) -> None:
        """Set one mirror channel (one value per mode, radians RMS)."""
        if channel not in self._channels:
            raise ParameterError(f"channel must be one of {tuple(self._channels)}, got {channel!r}")
        values = check.as_finite(command, "command").reshape(-1)
        if values.size != len(self.modes):
            raise ShapeError(f"command must have shape ({len(self.modes)},), got {np.shape(command)}")
        self._channels[channel][:] = values

    def dm_channel(self, channel: str) -> NDArray:
        """A copy of one channel's command."""
        if channel not in self._channels:
            raise ParameterError(f"channel must be one of {tuple(self._channels)}, got {channel!r}")
        return self._channels[channel].copy()

    def dm_shape(self) -> NDArray:
        """The commanded shape: the sum of the channels clipped to ``max_command``."""
        total = sum(self._channels.values())
        limit = self.config.max_command
        self.clipped = bool(np.any(np.abs(total) > limit))
        return np.clip(total, -limit, limit)

    def get_frame(self) -> Frame:
        """Expose, read and return the next frame (advancing the simulated clock)."""
        c = self.config
        self._counter += 1
        start = self._counter / c.frame_rate
        target = self.dm_shape()
        tau = c.dm_time_constant
        if start > self._time:
            self._position = target + (self._position - target) * np.exp(-(start - self._time) / tau)
        exposure = self._exposure
        fraction = tau / exposure * (1.0 - np.exp(-exposure / tau))
        mean_position = target + (self._position - target) * fraction
        self._position = target + (self._position - target) * np.exp(-exposure / tau)
        image = self._detect(self.intensity(mean_position) * (c.source_flux * exposure))
        self._time = start + exposure + c.readout_time
        return Frame(image, self._counter, round(start * 1e9), round(self._time * 1e9))

    # ------------------------------------------------------------------ physics

    def intensity(self, command: ArrayLike) -> NDArray:
        """Noise-free detector intensity for a mirror shape, normalised to unit input energy.

        Parameters
        ----------
        command : array_like, shape (n_modes,)
            Mirror shape, radians RMS per mode (misalignment and static aberration are added).

        Returns
        -------
        ndarray, shape (detector_pixels, detector_pixels)
            Fraction of the input energy per pixel.
        """
        final = self._detector_field(command)
        image = np.empty(self.frame_shape)
        for out_rows, rows in self._crop_blocks:
            for out_columns, columns in self._crop_blocks:
                block = final[rows, columns]
                image[out_rows, out_columns] = block.real**2 + block.imag**2
        return image

    def _detector_field(self, command: ArrayLike) -> NDArray:
        """The last plane of :meth:`fields`, computed with pruned transforms (the hot path).

        The pupil and the Lyot stop light only a band of rows of the grid (a fifth of it
        on the default bench), so the first pass of the first and last 2-D transforms
        runs over those rows alone; each 2-D transform is two 1-D passes with
        ``norm="ortho"`` (their product is the 2-D ``ortho`` scale). Preallocated
        buffers are transformed in place.
        """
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

    def fields(self, command: ArrayLike) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """The complex field in each plane (FFT layout, origin at index 0): pupil, focal, Lyot, detector.

        Parameters
        ----------
        command : array_like, shape (n_modes,)
            Mirror shape, radians RMS per mode.

        Returns
        -------
        tuple of ndarray
            Pupil field, focal field after the mask, Lyot field after the stop, final focal field.
        """
        coefficients = check.as_finite(command, "command").reshape(-1) + self._offset
        n = self.config.n_fft
        phase = coefficients @ self._modes + self._uncorrectable
        field = self._pupil_field
        field[self._pupil_index] = self._pupil_value * np.exp(1j * phase)
        pupil = field.reshape(n, n).copy()
        focal = scipy.fft.fft2(pupil, norm="ortho") * self._fpm
        lyot = scipy.fft.ifft2(focal, norm="ortho") * self._lyot
        final = scipy.fft.fft2(lyot, norm="ortho")
        return pupil, focal, lyot, final

    def _set_lyot_stop(self, stop: NDArray) -> None:
        """Set the Lyot-stop transmission (FFT layout) and the rows it lights."""
        self._lyot = stop.astype(np.float32)
        self._lyot_rows = np.flatnonzero(self._lyot.any(axis=1))
        self._lyot_band = self._lyot[self._lyot_rows]

    def _detect(self, expected: NDArray) -> NDArray:
        """Photo-electrons for mean counts ``expected``: shot noise, read noise, saturation."""
        c = self.config
        self.prepare_noise()  # drawn ahead already, or now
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

    def prepare_noise(self) -> None:
        """Draw the image-independent part of the next frame's noise now (module docstring).

        A real-time bench calls it while idle; :meth:`get_frame` draws it itself otherwise,
        in the same order, so a seed gives the same frames either way.
        """
        if not self._noise_ready:
            self._draw_noise()

    def _draw_noise(self) -> None:
        self._rng.standard_exponential(out=self._first_photon)
        if self.config.read_noise > 0:
            self._rng.standard_normal(dtype=np.float32, out=self._read_noise)
            self._read_noise *= self.config.read_noise
        self._noise_ready = True

    def __repr__(self) -> str:
        c = self.config
        size = f"{c.detector_pixels}x{c.detector_pixels}"
        return f"SimulatedBench({size}, {c.sampling:.2f} px per lambda/D, {c.frame_rate:g} Hz)"
