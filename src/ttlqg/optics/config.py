"""Configuration of the simulated FAST bench, in physical units, validated on construction.

Defaults resemble SEAL: a 320 x 320 detector sampled at 5.4 pixels per lambda/D, 100 Hz
frames. Geometry is in units of the pupil diameter D (Lyot plane) or of lambda/D
(focal plane); mirror commands are radians RMS of wavefront phase per Zernike mode.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from .. import _validation as check
from ..errors import ParameterError
from ..persistence import Document
from .zernike import MODE_NAMES

__all__ = ["BenchConfig", "FIDELITIES", "MAX_PUPIL_PIXELS"]

MAX_PUPIL_PIXELS = 1024
"""Largest pupil sampling: a 1024-pixel pupil at 5.4 px per lambda/D is already a 5530^2 grid."""

FIDELITIES = ("fourier", "quadratic")
"""Image models of the simulated bench (:attr:`BenchConfig.fidelity`)."""


@dataclass(frozen=True)
class BenchConfig(Document):
    """Everything that defines the simulated bench.

    Attributes
    ----------
    pupil_pixels : int
        Samples across the pupil diameter.
    pixels_per_lambda_over_d : float
        Detector sampling: the FFT grid is ``round(pupil_pixels * this)`` wide, rounded
        up to the next fast FFT length (factors 2, 3, 5, 7, 11: a prime factor such as
        the 43 of 86 makes each transform ten times slower), so the actual sampling
        (:attr:`sampling`) can be up to a few percent finer.
    detector_pixels : int
        Side of the square detector image (a centred crop of the focal plane).
    lyot_diameter : float
        Diameter of the undersized Lyot stop, in units of D.
    pinhole_offset : float
        Distance of the Lyot-stop pinhole from the pupil centre along x, in D.
    pinhole_diameter : float
        Pinhole diameter, in D.
    fpm_width : float
        Standard deviation of the Gaussian envelope of the focal-plane phase mask, in
        lambda/D: light within it is steered to the pinhole.
    modes : tuple of str
        Mirror modes (Zernike names, :mod:`ttlqg.optics.zernike`).
    max_command : float
        Actuator range per mode, radians RMS.
    static_aberration : dict of str to float
        Non-common-path aberration per mode, radians RMS.
    misalignment : tuple of float
        Static tip and tilt between the beam and the focal-plane mask, radians RMS:
        what alignment must find (the best flat cancels it).
    source_flux : float
        Photons per second entering the pupil.
    exposure : float
        Exposure time, seconds.
    frame_rate : float
        Frames per second.
    readout_time : float
        Seconds from the end of an exposure to the image being available.
    read_noise : float
        Read noise, electrons RMS.
    full_well : float or None
        Saturation level in electrons (None: no saturation).
    dm_time_constant : float
        First-order lag of the mirror, seconds.
    seed : int or None
        Seed of the detector noise.
    fidelity : {"fourier", "quadratic"}
        How images are made: ``"fourier"`` propagates every frame through the optics
        (three planes of FFTs); ``"quadratic"`` evaluates the second-order expansion of
        that image in the mirror modes around the aligned flat
        (:mod:`ttlqg.optics.quadratic`: one matrix product a frame, exact to second
        order, its error growing as the cube of the distance from the flat).
    """

    SCHEMA = "ttlqg.bench_config"
    WHAT = "bench configuration"

    pupil_pixels: int = 60
    pixels_per_lambda_over_d: float = 5.4
    detector_pixels: int = 320
    lyot_diameter: float = 0.85
    pinhole_offset: float = 1.5
    pinhole_diameter: float = 0.25
    fpm_width: float = 0.9
    modes: tuple[str, ...] = ("tip", "tilt", "focus", "astig_oblique", "astig_vertical")
    max_command: float = 1.0
    static_aberration: dict[str, float] = field(
        default_factory=lambda: {"focus": 0.04, "astig_oblique": -0.03, "astig_vertical": 0.02}
    )
    misalignment: tuple[float, float] = (0.31, -0.22)
    source_flux: float = 1e9
    exposure: float = 0.005
    frame_rate: float = 100.0
    readout_time: float = 0.003
    read_noise: float = 2.0
    full_well: float | None = None
    dm_time_constant: float = 0.0015
    seed: int | None = 0
    fidelity: str = "fourier"

    def __post_init__(self) -> None:
        # Sizes first, with upper bounds: a 100 000-pixel pupil would ask for terabytes of grid.
        check.count(self.pupil_pixels, "pupil_pixels", minimum=16)
        check.count(self.detector_pixels, "detector_pixels", minimum=32)
        if self.pupil_pixels > MAX_PUPIL_PIXELS:
            raise ParameterError(f"pupil_pixels must be <= {MAX_PUPIL_PIXELS}, got {self.pupil_pixels}")
        if isinstance(self.modes, str) or not isinstance(self.modes, tuple | list):
            raise ParameterError(f"modes must be a list of mode names, got {self.modes!r:.60}")
        if not isinstance(self.static_aberration, dict) or not all(isinstance(k, str) for k in self.static_aberration):
            raise ParameterError(
                f"static_aberration must map mode names to radians rms, got {self.static_aberration!r:.60}"
            )
        for mode, value in self.static_aberration.items():
            check.real_scalar(value, f"static_aberration[{mode!r}]")
        if not isinstance(self.misalignment, tuple | list) or len(self.misalignment) != 2:
            raise ParameterError(f"misalignment must be [tip, tilt] in radians rms, got {self.misalignment!r:.60}")
        for index, value in enumerate(self.misalignment):
            check.real_scalar(value, f"misalignment[{index}]")
        if self.seed is not None:
            check.count(self.seed, "seed", what="an integer or null")
        if self.full_well is not None:
            check.real_scalar(self.full_well, "full_well")
        for name in (
            "pixels_per_lambda_over_d",
            "lyot_diameter",
            "pinhole_offset",
            "pinhole_diameter",
            "fpm_width",
            "max_command",
            "source_flux",
            "exposure",
            "frame_rate",
            "dm_time_constant",
        ):
            check.positive(getattr(self, name), name)
        check.positive(self.read_noise, "read_noise", allow_zero=True)
        check.positive(self.readout_time, "readout_time", allow_zero=True)
        if self.pixels_per_lambda_over_d < 2.0:
            raise ParameterError(
                f"pixels_per_lambda_over_d must be >= 2 (Nyquist), got {self.pixels_per_lambda_over_d}"
            )
        if self.n_fft < self.detector_pixels:
            raise ParameterError(
                f"detector_pixels={self.detector_pixels} must fit the focal grid of {self.n_fft} pixels "
                "(pupil_pixels * pixels_per_lambda_over_d)"
            )
        if self.lyot_diameter > 1.0:
            raise ParameterError(f"lyot_diameter must be <= 1 (undersized stop), got {self.lyot_diameter}")
        if self.pinhole_offset - self.pinhole_diameter / 2 <= self.lyot_diameter / 2:
            raise ParameterError("the pinhole must lie outside the Lyot aperture: pinhole_offset is too small")
        # The MTF side lobe (radius (d + p)/2 around the offset) must clear the central lobe
        # (radius d) and stay below the detector's Nyquist frequency (sampling / 2, in D).
        clearance = 1.5 * self.lyot_diameter + self.pinhole_diameter / 2
        if self.pinhole_offset <= clearance:
            raise ParameterError(
                f"pinhole_offset={self.pinhole_offset} D must exceed 1.5 lyot_diameter + pinhole_diameter/2 "
                f"= {clearance:g} D so the MTF side lobe clears the central lobe"
            )
        if self.pinhole_offset + (self.lyot_diameter + self.pinhole_diameter) / 2 >= self.pixels_per_lambda_over_d / 2:
            raise ParameterError(
                "the MTF side lobe must lie below Nyquist: pinhole_offset is too large for the sampling"
            )
        unknown = [m for m in self.modes if m not in MODE_NAMES] + [
            m for m in self.static_aberration if m not in MODE_NAMES
        ]
        if unknown:
            raise ParameterError(f"modes must be among {MODE_NAMES}, got {unknown}")
        if self.modes[:2] != ("tip", "tilt"):
            raise ParameterError(f"modes must start with ('tip', 'tilt'), got {self.modes[:2]}")
        if self.exposure + self.readout_time > 1.0 / self.frame_rate + 1e-12:
            raise ParameterError(
                f"exposure + readout_time = {self.exposure + self.readout_time:g} s must fit in a frame "
                f"(1/frame_rate = {1 / self.frame_rate:g} s)"
            )
        if self.full_well is not None:
            check.positive(self.full_well, "full_well")
        if self.fidelity not in FIDELITIES:
            raise ParameterError(f"fidelity must be one of {FIDELITIES}, got {self.fidelity!r}")
        object.__setattr__(self, "modes", tuple(self.modes))
        object.__setattr__(self, "misalignment", tuple(float(v) for v in self.misalignment))

    @property
    def n_fft(self) -> int:
        """Side of the FFT grid, in pixels (a fast FFT length, see ``pixels_per_lambda_over_d``)."""
        import scipy.fft

        return int(scipy.fft.next_fast_len(round(self.pupil_pixels * self.pixels_per_lambda_over_d)))

    @property
    def sampling(self) -> float:
        """Actual detector sampling in pixels per lambda/D (``n_fft / pupil_pixels``)."""
        return self.n_fft / self.pupil_pixels

    def to_dict(self) -> dict[str, Any]:
        """The header (:mod:`ttlqg.persistence`) and all fields, JSON-ready."""
        data = {**self.header(), **asdict(self)}
        data["modes"] = list(self.modes)
        data["misalignment"] = list(self.misalignment)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> BenchConfig:
        """Build from :meth:`to_dict` output (unknown keys are an error).

        A dictionary without a header is read as the first files were written: the
        fields alone.
        """
        if not isinstance(data, dict):
            raise ParameterError(f"a bench configuration is a JSON object, got {type(data).__name__}")
        values = dict(data)
        if "schema" in values:
            cls.check(values)
            for key in ("schema", "version", "software_version"):
                values.pop(key, None)
        names = set(cls.__dataclass_fields__)
        unknown = sorted(set(values) - names)
        if unknown:
            raise ParameterError(f"unknown bench configuration keys {unknown}; known: {sorted(names)}")
        for key, what in (("modes", "a list of mode names"), ("misalignment", "a list of numbers")):
            if key in values:
                if not isinstance(values[key], list | tuple):
                    raise ParameterError(f"{key} must be {what}, got {values[key]!r:.60}")
                values[key] = tuple(values[key])
        return cls(**values)
