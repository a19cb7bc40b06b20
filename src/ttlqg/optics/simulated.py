r"""A physically simulated FAST bench (Fourier optics), implementing :class:`Optics`.

Image formation, each plane one discrete Fourier transform (``norm="ortho"``, so energy is
conserved); :meth:`SimulatedBench.fields` computes them as full FFTs in double precision,
the frames as matrix transforms over each plane's lit part only, in single precision
(:mod:`ttlqg.optics.propagation`, the same sums):

1. **Pupil**: a circular aperture of ``pupil_pixels`` across, field
   :math:`A\,e^{i\phi}` with :math:`\phi = \sum_j (c_j + s_j + m_j) Z_j`: mirror
   commands :math:`c`, static aberration :math:`s`, tip/tilt misalignment :math:`m`.
2. **Focal-plane mask** (FAST's coronagraph): a phase ramp under a Gaussian envelope,
   :math:`\exp(-i 2\pi \xi_0 u_x\, e^{-|u|^2 / 2w^2})` (:math:`u` in lambda/D), which
   shifts the PSF core by :math:`\xi_0` in the next pupil plane and leaves the halo.
3. **Lyot stop**: an undersized aperture (``lyot_diameter``) plus a pinhole at
   :math:`(\xi_0, 0)` that catches the steered core: the reference beam.
4. **Detector**: intensity of the final focal plane, a centred ``detector_pixels``
   square crop, in photo-electrons (``source_flux * exposure`` photons enter the pupil),
   with Poisson noise, Gaussian read noise and optional saturation.

Shot noise is drawn exactly, most of it off the critical path
(:meth:`SimulatedBench.prepare_noise`, called while the bench is idle): each pixel's first
photon arrival, and the uniforms that invert tabulated Poisson distributions for the pixels
that see one (:mod:`ttlqg.optics.photons`). The read noise is drawn ahead too.

The interference of the halo with the pinhole beam puts fringes on the image; in its
Fourier transform they form side lobes at :math:`\pm\xi_0` (:mod:`ttlqg.optics.fast`).

Time: frame ``k`` is exposed over ``[k/frame_rate, k/frame_rate + exposure]`` and is
ready ``readout_time`` later. The mirror follows the clipped sum of its channels with a
first-order lag (``dm_time_constant``); the image uses its mean position over the
exposure. A command set after frame ``k`` is read thus acts on frame ``k + 1``.
"""

from __future__ import annotations

import logging
import math

import numpy as np
import scipy.fft
from numpy.typing import ArrayLike, NDArray

from .. import _validation as check
from ..errors import ParameterError, ShapeError
from ._compiled import power_kernel
from .config import BenchConfig
from .frame_kernel import FrameKernel, frame_kernel_reason
from .photons import ShotNoise, standard_exponential
from .propagation import MatrixPropagator
from .protocol import DM_CHANNELS, Frame
from .quadratic import QuadraticImage
from .zernike import zernike_basis

__all__ = ["SimulatedBench"]

logger = logging.getLogger(__name__)


class SimulatedBench:
    """The simulated FAST bench (module docstring). Runs offline: time advances per frame.

    Parameters
    ----------
    config : BenchConfig, optional
        The bench; SEAL-like defaults if omitted.
    compiled_noise : bool, optional
        Draw the shot noise with the compiled sampler (:mod:`ttlqg.optics.photons`; the
        same counts as numpy's, faster). Default: when numba is installed.
    compiled_frame : bool, optional
        Compute each frame of the quadratic image in one compiled call
        (:mod:`ttlqg.optics.frame_kernel`; the same frames as the numpy path's, in less
        than half its time at 32 x 32). Default: where it can (quadratic fidelity, numba,
        compiled shot noise). True where it cannot is an error that says why.
    """

    def __init__(
        self, config: BenchConfig | None = None, *, compiled_noise: bool | None = None,
        compiled_frame: bool | None = None,
    ):  # fmt: skip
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
        ux, uy = x / c.sampling, y / c.sampling
        envelope = np.exp(-(ux**2 + uy**2) / (2 * c.fpm_width**2))
        fpm = np.fft.ifftshift(np.exp(-2j * np.pi * c.pinhole_offset * ux * envelope)).astype(np.complex64)
        main = np.hypot(px, py) <= c.lyot_diameter / 2
        pinhole = np.hypot(px - c.pinhole_offset, py) <= c.pinhole_diameter / 2
        self._lyot_main = np.fft.ifftshift(main.astype(float))
        self._set_masks(fpm, np.fft.ifftshift((main | pinhole).astype(np.float32)))
        # The centred detector crop in FFT layout: rows (and columns) -d/2 .. d/2 - 1,
        # two contiguous blocks of the grid, read without shifting the whole plane.
        half = c.detector_pixels // 2
        self._crop_blocks = (
            (slice(0, half), slice(n - half, n)),
            (slice(half, c.detector_pixels), slice(0, c.detector_pixels - half)),
        )
        self._rng = np.random.default_rng(c.seed)
        self._read_noise = np.empty(self.frame_shape, dtype=np.float32)
        half = (self._read_noise.size + 1) // 2
        self._box_muller = tuple(np.empty(half, dtype=np.float32) for _ in range(3))
        self._noise_ready = False
        # The channels as rows of one array (one sum a frame), each also by name.
        self._channel_rows = np.zeros((len(DM_CHANNELS), len(c.modes)))
        self._channels = dict(zip(DM_CHANNELS, self._channel_rows, strict=True))
        self._position = np.zeros(len(c.modes))
        self._exposure = c.exposure
        self._time = 0.0
        self._counter = -1
        self.clipped = False
        self._quadratic: QuadraticImage | None = None
        if c.fidelity == "quadratic":  # expanded around the flat that cancels the static offset
            self._quadratic = QuadraticImage(self, -self._offset)
        # The shot-noise pools are sized for the image at the flat (most frames are near it).
        flat_counts = self.exact_intensity(-self._offset) * (c.source_flux * c.exposure)
        self._shot_noise = ShotNoise.for_image(flat_counts, self._rng, compiled=compiled_noise)
        self._power_kernel = power_kernel() if self._shot_noise.sampler == "compiled" else None
        self._frame_kernel: FrameKernel | None = None
        if compiled_frame or (compiled_frame is None and frame_kernel_reason(self) is None):
            self._frame_kernel = FrameKernel(self)  # compiled_frame=True where it cannot: its reason, raised

    @property
    def shot_noise_sampler(self) -> str:
        """Which shot-noise sampler runs: ``"compiled"`` (numba) or ``"numpy"`` (the same counts)."""
        return self._shot_noise.sampler

    def fourier_twin(self) -> SimulatedBench:
        """This bench with the full Fourier image (itself when it has it).

        Alignment searches far from the flat, where the quadratic image is wrong
        (:mod:`ttlqg.optics.quadratic`): a quadratic bench is aligned on its twin, then
        calibrated on itself near the flat, where the two agree.
        """
        if self._quadratic is None:
            return self
        from dataclasses import replace

        compiled = self.shot_noise_sampler == "compiled"
        return SimulatedBench(replace(self.config, fidelity="fourier"), compiled_noise=compiled)

    def restart(self) -> None:
        """Put the bench's clock and mirror back to their state at construction (frame 0 next).

        The noise generator goes on (a restarted bench does not repeat its noise). For a
        bench that warmed up (:func:`~ttlqg.optics.budget.measure_frame_cost`) before the
        frames that count.
        """
        self._counter = -1
        self._time = 0.0
        self._position[:] = 0.0

    @property
    def settle_frames(self) -> int:
        """Frames the mirror needs to settle after a command: five time constants of its lag, at least one.

        Read by :func:`~ttlqg.optics.calibration.average_frames` (alignment, calibration,
        linearity): a lag of a frame or more (1.5 ms at 1 kHz) still moves the mirror
        through the next few exposures.
        """
        return max(1, math.ceil(5.0 * self.config.dm_time_constant * self.config.frame_rate))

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
        total = self._channel_rows.sum(axis=0)  # row by row, in the channels' order
        limit = self.config.max_command
        self.clipped = bool(np.abs(total).max() > limit)
        return np.clip(total, -limit, limit, out=total)

    @property
    def frame_kernel(self) -> FrameKernel | None:
        """The compiled frame that :meth:`get_frame` runs (:mod:`~ttlqg.optics.frame_kernel`), or None: numpy's."""
        return self._frame_kernel

    def get_frame(self) -> Frame:
        """Expose, read and return the next frame (advancing the simulated clock)."""
        if self._frame_kernel is not None:
            return self._frame_kernel.frame()
        c = self.config
        self._counter += 1
        start = self._counter / c.frame_rate
        target = self.dm_shape()
        tau = c.dm_time_constant
        lag = self._position - target  # the mirror relaxes towards its target (scalar decays: cheap)
        if start > self._time:
            lag *= math.exp(-(start - self._time) / tau)
        exposure = self._exposure
        decay = math.exp(-exposure / tau)
        mean_position = target + lag * (tau / exposure * (1.0 - decay))  # its mean over the exposure
        self._position = target + lag * decay
        image = self._detect(self._expected_counts(mean_position, c.source_flux * exposure))
        self._time = start + exposure + c.readout_time
        return Frame(image, self._counter, round(start * 1e9), round(self._time * 1e9))

    # ------------------------------------------------------------------ physics

    def _expected_counts(self, command: NDArray, photons: float) -> NDArray:
        """Mean photo-electrons per pixel for mirror shape ``command`` (the hot path's image).

        :meth:`intensity` times ``photons`` (the photons a frame sends through the pupil),
        with the product folded into the image's own pass: the quadratic image's monomials,
        or the Fourier image's squared modulus.
        """
        if self._quadratic is not None:
            return self._quadratic.intensity(command, scale=photons)
        return self._power(self._detector_field(command), photons)

    def intensity(self, command: ArrayLike) -> NDArray:
        """Noise-free detector intensity for a mirror shape, normalised to unit input energy.

        The bench's image model (``config.fidelity``): the Fourier optics, by
        single-precision matrix transforms over the lit pixels, or their second-order expansion
        (:mod:`ttlqg.optics.quadratic`).

        Parameters
        ----------
        command : array_like, shape (n_modes,)
            Mirror shape, radians RMS per mode (misalignment and static aberration are added).

        Returns
        -------
        ndarray, shape (detector_pixels, detector_pixels)
            Fraction of the input energy per pixel.
        """
        if self._quadratic is not None:
            return self._quadratic.intensity(check.as_finite(command, "command"))
        return self._power(self._detector_field(command), 1.0)

    def _power(self, field: NDArray, scale: float) -> NDArray:
        """``scale |field|^2`` as a new float32 array (``field``, the hot path's buffer, is overwritten).

        One compiled pass where the shot noise is compiled too, else numpy's three; the
        same float32 operations either way (:func:`ttlqg.optics._compiled.power_kernel`).
        """
        if self._power_kernel is not None:
            image = np.empty(field.shape, dtype=np.float32)
            self._power_kernel(field, np.float32(scale), image)
            return image
        parts = field.view(np.float32)  # interleaved real, imaginary
        squares = np.square(parts, out=parts)
        image = squares[:, 0::2] + squares[:, 1::2]
        if scale != 1.0:
            image *= np.float32(scale)
        return image

    def exact_intensity(self, command: ArrayLike) -> NDArray:
        """The Fourier image in double precision, unpruned (:meth:`fields`), whatever the fidelity.

        Parameters
        ----------
        command : array_like, shape (n_modes,)
            Mirror shape, radians RMS per mode.

        Returns
        -------
        ndarray, shape (detector_pixels, detector_pixels)
            Fraction of the input energy per pixel.
        """
        return self._crop_intensity(self.fields(command)[3])

    def _crop_intensity(self, final: NDArray) -> NDArray:
        """|field|^2 on the centred detector crop of a final plane in FFT layout."""
        image = np.empty(self.frame_shape, dtype=final.real.dtype)
        for out_rows, rows in self._crop_blocks:
            for out_columns, columns in self._crop_blocks:
                block = final[rows, columns]
                image[out_rows, out_columns] = block.real**2 + block.imag**2
        return image

    def _detector_field(self, command: ArrayLike) -> NDArray:
        """The detector crop of :meth:`fields`' last plane, centred, in natural order (the hot path).

        Matrix Fourier transforms over the lit parts of each plane only
        (:mod:`ttlqg.optics.propagation`), in single precision. A buffer overwritten by
        the next call.
        """
        coefficients = check.as_finite(command, "command").reshape(-1) + self._offset
        phase = coefficients @ self._modes + self._uncorrectable
        return self._propagator.detector_field(self._pupil_value * np.exp(1j * phase))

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
        pupil = np.zeros(n * n, dtype=np.complex128)  # double precision: the reference
        pupil[self._pupil_index] = self._pupil_value * np.exp(1j * phase)
        pupil = pupil.reshape(n, n)
        focal = scipy.fft.fft2(pupil, norm="ortho") * self._fpm
        lyot = scipy.fft.ifft2(focal, norm="ortho") * self._lyot
        final = scipy.fft.fft2(lyot, norm="ortho")
        return pupil, focal, lyot, final

    def _set_masks(self, fpm: NDArray | None = None, stop: NDArray | None = None) -> None:
        """Set the focal-plane mask and the Lyot-stop transmission (FFT layout; None keeps one).

        Rebuilds the hot path's transforms, which hold only the parts of each plane the
        masks light (:mod:`ttlqg.optics.propagation`).
        """
        if fpm is not None:
            self._fpm = np.asarray(fpm, dtype=np.complex64)
        if stop is not None:
            self._lyot = np.asarray(stop, dtype=np.float32)
        c = self.config
        self._propagator = MatrixPropagator(c.n_fft, self._pupil_index, self._fpm, self._lyot, c.detector_pixels)

    def _detect(self, expected: NDArray) -> NDArray:
        """Photo-electrons for mean counts ``expected``: shot noise, read noise, saturation."""
        c = self.config
        self.prepare_noise()  # drawn ahead already, or now
        self._noise_ready = False
        image = np.empty(self.frame_shape, dtype=np.float32)
        self._shot_noise.sample(np.asarray(expected, dtype=np.float32), image)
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
        self._shot_noise.prepare()
        if self.config.read_noise > 0:
            self._draw_read_noise()
        self._noise_ready = True

    def _draw_read_noise(self) -> None:
        r"""Gaussian read noise by Box-Muller, twice as fast here as numpy's float32 normals.

        With :math:`E \sim \mathrm{Exp}(1)` and :math:`\theta \sim U(0, 2\pi)`
        independent, :math:`\sqrt{2E}\,(\cos\theta, \sin\theta)` are two independent
        standard normals exactly (:math:`R^2 = 2E` is chi-square with two degrees of
        freedom); the square root and the sines are vectorised in single precision. ``E``
        is drawn by inversion of a float32 uniform
        (:func:`~ttlqg.optics.photons.standard_exponential`), so no draw lies beyond
        :math:`\sqrt{48 \ln 2} = 5.8` standard deviations (:math:`P = 8 \times 10^{-9}`).
        """
        out = self._read_noise.reshape(-1)
        radius, angle, scratch = self._box_muller
        half = radius.size
        standard_exponential(self._rng, radius)
        self._rng.random(dtype=np.float32, out=angle)
        np.multiply(radius, np.float32(2.0 * self.config.read_noise**2), out=radius)
        np.sqrt(radius, out=radius)
        np.multiply(angle, np.float32(2.0 * np.pi), out=angle)
        np.cos(angle, out=scratch)
        np.multiply(radius, scratch, out=out[:half])
        np.sin(angle, out=scratch)
        rest = out.size - half
        np.multiply(radius[:rest], scratch[:rest], out=out[half:])

    def __repr__(self) -> str:
        c = self.config
        size = f"{c.detector_pixels}x{c.detector_pixels}"
        return f"SimulatedBench({size}, {c.sampling:.2f} px per lambda/D, {c.frame_rate:g} Hz, {c.fidelity})"
