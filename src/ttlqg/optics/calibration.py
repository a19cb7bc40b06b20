"""Calibration of the FAST sensor: interaction matrix, command matrix, single-matrix measurement.

From the best flat, each mode is poked by ``+-amplitude`` on the ``"calibration"``
channel; the change of the feature vector per unit command is one column of the
interaction matrix. The command matrix is its SVD pseudo-inverse, keeping the number
of singular values that minimises the reconstruction error of a separate set of random
small pokes (or a number given). A measurement is then
``CM @ (features(image) - features(reference))``, in the mirror's command units.

Because every step is linear in the image, :meth:`Calibration.linear_measurement`
folds the whole chain into one ``(n_modes, n_pixels)`` matrix and a constant (the
reference term): a measurement becomes one matrix-vector product.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import _validation as check
from .._version import __version__
from ..errors import ParameterError, ShapeError, TtlqgError
from ..persistence import Document, as_array
from .fast import FastSensor, SidelobeGeometry, validate_frame
from .files import is_version_1, read_calibration_fields
from .protocol import Optics

__all__ = ["Calibration", "CalibrationError", "LinearMeasurement", "calibrate", "average_frames"]

logger = logging.getLogger(__name__)

_ARRAYS = (
    "best_flat",
    "reference_features",
    "interaction",
    "command_matrix",
    "singular_values",
    "validation_error",
    "measurement_noise",
)


class CalibrationError(TtlqgError, RuntimeError):
    """Calibration failed: the sensor saw no response, or the response is degenerate."""


@dataclass(frozen=True)
class LinearMeasurement:
    """Zernike coefficients as one product: ``matrix @ image.ravel() + constant``.

    Attributes
    ----------
    matrix : ndarray, shape (n_modes, n_pixels)
        The folded chain (float32 or float64).
    constant : ndarray, shape (n_modes,)
        ``-CM @ features(reference)``: the reference image folded in.
    shape : tuple of int
        Image shape.
    """

    matrix: NDArray
    constant: NDArray
    shape: tuple[int, int]

    def __call__(self, image: NDArray, out: NDArray | None = None) -> NDArray:
        """Coefficients of one frame (no validation: the hot path; see :func:`validate_frame`)."""
        flat = image.reshape(-1)
        if out is None:
            return self.matrix @ flat + self.constant
        np.matmul(self.matrix, flat, out=out)
        out += self.constant
        return out


@dataclass(frozen=True)
class Calibration(Document):
    """A calibrated FAST sensor.

    Attributes
    ----------
    sensor : FastSensor
        The feature chain.
    modes : tuple of str
        Mode names.
    best_flat : ndarray, shape (n_modes,)
        The mirror shape of the reference.
    reference_features : ndarray, shape (n_features,)
        Features of the averaged reference image.
    interaction : ndarray, shape (n_features, n_modes)
        Feature change per unit command.
    command_matrix : ndarray, shape (n_modes, n_features)
        Truncated SVD pseudo-inverse of ``interaction``.
    singular_values : ndarray
        Of ``interaction``.
    n_kept : int
        Singular values kept.
    validation_error : ndarray
        RMS reconstruction error (command units) of the validation pokes, per number kept.
    amplitude : float
        Poke amplitude, command units.
    measurement_noise : ndarray, shape (n_modes,)
        RMS error per mode of the validation pokes with the kept command matrix: the
        uncertainty of one measurement averaged like the calibration's (reference noise
        and residual non-linearity included).
    """

    SCHEMA = "ttlqg.fast_calibration"
    VERSION = 2
    READS = (2,)  # version 1, the first HDF5 layout, is read by :meth:`load` (ttlqg.optics.files)
    WHAT = "FAST calibration"

    sensor: FastSensor
    modes: tuple[str, ...]
    best_flat: NDArray
    reference_features: NDArray
    interaction: NDArray
    command_matrix: NDArray
    singular_values: NDArray
    n_kept: int
    validation_error: NDArray
    amplitude: float
    measurement_noise: NDArray

    def measure(self, image: NDArray) -> NDArray:
        """Coefficients through the FFT chain (validating the frame)."""
        return self.command_matrix @ (self.sensor.features(image) - self.reference_features)

    def linear_measurement(self, dtype: type = np.float32) -> LinearMeasurement:
        """The single-matrix form of :meth:`measure` (module docstring)."""
        matrix = self.sensor.linear_map(self.command_matrix)
        constant = -self.command_matrix @ self.reference_features
        return LinearMeasurement(
            np.ascontiguousarray(matrix, dtype=dtype), constant.astype(dtype), self.sensor.geometry.shape
        )

    def to_dict(self) -> dict[str, Any]:
        """Header, every array, the sensor's geometry and region (``save`` to ``.h5``)."""
        return {
            **self.header(),
            "units": "mirror command units (radians RMS of wavefront phase on the simulated bench)",
            "modes": list(self.modes),
            "geometry": self.sensor.geometry.to_dict(),
            "region_radius": self.sensor.region_radius,
            "n_kept": self.n_kept,
            "amplitude": self.amplitude,
            **{name: getattr(self, name) for name in _ARRAYS},
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Calibration:
        """Build from :meth:`to_dict` output (or a file's)."""
        cls.check(data)
        return cls(
            sensor=FastSensor(SidelobeGeometry.from_dict(data["geometry"]), float(data["region_radius"])),
            modes=tuple(str(m) for m in data["modes"]),
            n_kept=int(data["n_kept"]),
            amplitude=float(data["amplitude"]),
            **{name: as_array(data[name], name) for name in _ARRAYS},
        )

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read a file written by :meth:`save`, or a version-1 calibration file."""
        return cls(**read_calibration_fields(path)) if is_version_1(path) else super().load(path)

    def summary(self) -> dict[str, Any]:
        """What the calibration found, JSON-ready, for metadata (the matrices are in :meth:`save`'s file)."""


        return {
            "modes": list(self.modes),
            "units": "radians RMS of wavefront phase per mode (simulated bench) / the bench's command units",
            "best_flat": self.best_flat.tolist(),
            "amplitude": self.amplitude,
            "singular_values": self.singular_values.tolist(),
            "n_kept": self.n_kept,
            "validation_error": self.validation_error.tolist(),
            "measurement_noise": self.measurement_noise.tolist(),
            "region_radius_lambda_over_d": self.sensor.region_radius,
            "software_version": __version__,
        }


def average_frames(optics: Optics, n_frames: int, *, settle: int | None = None) -> NDArray:
    """Mean of ``n_frames`` frames after dropping ``settle`` frames (mirror still moving).

    Call it after the mirror command it is to see. On an optics whose frames carry the
    host's ``time.monotonic_ns()`` (``optics.monotonic_clock`` true, as every
    shared-memory bench), frames whose exposure began before this call are dropped as
    well, however many there are: a free-running camera has one frame in flight and
    may hold one more, published but not yet read, that a busy client reaches late.
    Without the clock only the ``settle`` frames guard against them.

    Parameters
    ----------
    optics : Optics
        The bench.
    n_frames : int
        Frames averaged.
    settle : int, optional
        Frames read and dropped first, after any exposed before the call. Default: as many
        as the optics say their mirror needs (``optics.settle_frames`` where they have it,
        as the simulated bench does: five time constants of its lag), at least 1. (At
        1 kHz a 1.5 ms mirror is still half its way from a new command after one frame: a
        calibration that dropped one frame measured a mirror still moving to its flat as
        frame noise, four times the real one, and refused a mode that responds.)
    """
    n_frames = check.frame_count(n_frames, "n_frames", minimum=1)
    if settle is None:
        settle = max(1, int(getattr(optics, "settle_frames", 1)))
    called = time.monotonic_ns()
    frame = optics.get_frame()
    if getattr(optics, "monotonic_clock", False):
        while frame.exposure_start_ns < called:  # exposed under the previous command
            frame = optics.get_frame()
    for _ in range(settle):
        frame = optics.get_frame()
    total = validate_frame(frame.image, optics.frame_shape).astype(float)
    for _ in range(n_frames - 1):
        total += validate_frame(optics.get_frame().image, optics.frame_shape)
    return total / n_frames


def calibrate(
    optics: Optics,
    sensor: FastSensor,
    best_flat: NDArray,
    *,
    amplitude: float = 0.08,
    n_average: int = 12,
    n_validation: int = 12,
    n_kept: int | None = None,
    seed: int | None = 0,
) -> Calibration:
    """Poke every mode around the best flat and build the command matrix.

    Parameters
    ----------
    optics : Optics
        The bench (its ``"flat"`` channel is set to ``best_flat``, ``"calibration"`` used
        for pokes and left at zero).
    sensor : FastSensor
        The feature chain.
    best_flat : ndarray, shape (n_modes,)
        Mirror shape of the reference (from alignment).
    amplitude : float, optional
        Poke amplitude in command units. Default 0.08 (inside the linear range; large
        enough that frame noise in the interaction matrix adds under 2% cross-talk).
    n_average : int, optional
        Frames averaged per poke. Default 12.
    n_validation : int, optional
        Random combinations (each mode uniform in ``+-amplitude``) used to choose the SVD
        cut-off.
    n_kept : int, optional
        Singular values to keep; chosen automatically when None.
    seed : int, optional
        Seed of the validation pokes.

    Returns
    -------
    Calibration

    Raises
    ------
    CalibrationError
        If a mode's response is indistinguishable from the frame-to-frame noise.
    """
    amplitude = check.positive(amplitude, "amplitude")
    flat = check.as_finite(best_flat, "best_flat").reshape(-1)
    n_modes = len(optics.modes)
    if flat.size != n_modes:
        raise ShapeError(f"best_flat must have shape ({n_modes},), got {flat.shape}")
    optics.set_dm("flat", flat)
    optics.set_dm("calibration", np.zeros(n_modes))
    reference = sensor.features(average_frames(optics, n_average))
    repeat = sensor.features(average_frames(optics, n_average, settle=0))
    noise = float(np.linalg.norm(repeat - reference))
    interaction = np.empty((sensor.n_features, n_modes))
    for mode in range(n_modes):
        poke = np.zeros(n_modes)
        responses = []
        for sign in (1.0, -1.0):
            poke[mode] = sign * amplitude
            optics.set_dm("calibration", poke)
            responses.append(sensor.features(average_frames(optics, n_average)))
        difference = responses[0] - responses[1]
        # Both are differences of two n_average-frame means: with no response their norms
        # agree to about 1/sqrt(n_features); 1.5 times is a response beyond doubt.
        if np.linalg.norm(difference) < 1.5 * noise:
            optics.set_dm("calibration", np.zeros(n_modes))
            raise CalibrationError(
                f"mode {optics.modes[mode]!r} shows no response to a ±{amplitude:g} poke (signal "
                f"{np.linalg.norm(difference):.3g} vs frame noise {noise:.3g}): did the mirror move?"
            )
        interaction[:, mode] = difference / (2 * amplitude)
    U, singular, Vt = np.linalg.svd(interaction, full_matrices=False)
    if singular[0] <= 0:
        raise CalibrationError("the interaction matrix is zero")
    rng = np.random.default_rng(seed)
    truths, measured = [], []
    for _ in range(check.frame_count(n_validation, "n_validation", minimum=1)):
        combination = rng.uniform(-amplitude, amplitude, n_modes)
        optics.set_dm("calibration", combination)
        truths.append(combination)
        measured.append(sensor.features(average_frames(optics, n_average)) - reference)
    optics.set_dm("calibration", np.zeros(n_modes))
    truths_array, measured_array = np.array(truths), np.array(measured)
    errors = np.empty(n_modes)
    for keep in range(1, n_modes + 1):
        command = (Vt[:keep].T / singular[:keep]) @ U[:, :keep].T
        errors[keep - 1] = np.sqrt(np.mean((measured_array @ command.T - truths_array) ** 2))
    if n_kept is None:
        keep = int(np.argmin(errors)) + 1
    else:
        keep = check.count(n_kept, "n_kept", minimum=1)
        if keep > n_modes:
            raise ParameterError(f"n_kept must be <= {n_modes}, got {keep}")
    command_matrix = (Vt[:keep].T / singular[:keep]) @ U[:, :keep].T
    noise = np.sqrt(np.mean((measured_array @ command_matrix.T - truths_array) ** 2, axis=0))
    logger.info("calibration: kept %d of %d singular values, validation error %.3g", keep, n_modes, errors[keep - 1])
    return Calibration(
        sensor=sensor,
        modes=tuple(optics.modes),
        best_flat=flat.copy(),
        reference_features=reference,
        interaction=interaction,
        command_matrix=command_matrix,
        singular_values=singular,
        n_kept=keep,
        validation_error=errors,
        amplitude=amplitude,
        measurement_noise=noise,
    )
