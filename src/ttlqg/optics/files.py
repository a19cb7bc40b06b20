"""Calibration files: one self-describing HDF5 file per calibration.

Layout (all arrays float64; attributes are JSON strings or scalars)::

    /                       attrs: schema="ttlqg.fast_calibration", version=1,
                                   software_version, units, modes (JSON),
                                   bench_config (JSON, when known), created_utc
    /command_matrix         (n_modes, n_features)
    /interaction            (n_features, n_modes)
    /reference_features     (n_features,)
    /best_flat              (n_modes,)
    /singular_values        (n_modes,)
    /validation_error       (n_modes,)
    /measurement_noise      (n_modes,)
    /geometry               attrs: shape, center, radius, central_radius, sampling,
                                   region_radius, n_kept, amplitude

Features are ``[Re I_-, Im I_-]`` over the pixels within ``region_radius`` lambda/D of
the image centre (row-major order), which :class:`~ttlqg.optics.FastSensor` rebuilds.
"""

from __future__ import annotations

import datetime
import json
from pathlib import Path

import numpy as np

from ..errors import TelemetryFormatError
from ..outputs import atomic_path
from .calibration import Calibration
from .config import BenchConfig
from .fast import FastSensor, SidelobeGeometry

__all__ = ["write_calibration", "read_calibration", "CALIBRATION_SCHEMA"]

CALIBRATION_SCHEMA = "ttlqg.fast_calibration"
_ARRAYS = (
    "command_matrix",
    "interaction",
    "reference_features",
    "best_flat",
    "singular_values",
    "validation_error",
    "measurement_noise",
)


def write_calibration(path: str | Path, calibration: Calibration, config: BenchConfig | None = None) -> None:
    """Write a calibration (module docstring) to ``path``."""
    import h5py

    from .. import __version__

    geometry = calibration.sensor.geometry
    with atomic_path(path) as temporary, h5py.File(temporary, "w") as handle:
        handle.attrs["schema"] = CALIBRATION_SCHEMA
        handle.attrs["version"] = 1
        handle.attrs["software_version"] = __version__
        handle.attrs["units"] = "mirror command units (radians RMS of wavefront phase on the simulated bench)"
        handle.attrs["modes"] = json.dumps(list(calibration.modes))
        handle.attrs["created_utc"] = datetime.datetime.now(datetime.timezone.utc).isoformat()
        if config is not None:
            handle.attrs["bench_config"] = json.dumps(config.to_dict())
        for name in _ARRAYS:
            handle[name] = getattr(calibration, name)
        group = handle.create_group("geometry")
        group.attrs["shape"] = list(geometry.shape)
        group.attrs["center"] = list(geometry.center)
        group.attrs["radius"] = geometry.radius
        group.attrs["central_radius"] = geometry.central_radius
        group.attrs["sampling"] = geometry.sampling
        group.attrs["region_radius"] = calibration.sensor.region_radius
        group.attrs["n_kept"] = calibration.n_kept
        group.attrs["amplitude"] = calibration.amplitude


def read_calibration(path: str | Path) -> Calibration:
    """Read a calibration written by :func:`write_calibration`."""
    import h5py

    with h5py.File(path, "r") as handle:
        if handle.attrs.get("schema") != CALIBRATION_SCHEMA:
            raise TelemetryFormatError(f"{Path(path).name}: not a ttlqg FAST calibration file")
        group = handle["geometry"].attrs
        geometry = SidelobeGeometry(
            shape=tuple(int(v) for v in group["shape"]),
            center=tuple(float(v) for v in group["center"]),
            radius=float(group["radius"]),
            central_radius=float(group["central_radius"]),
            sampling=float(group["sampling"]),
        )
        sensor = FastSensor(geometry, float(group["region_radius"]))
        arrays = {name: np.array(handle[name]) for name in _ARRAYS}
        return Calibration(
            sensor=sensor,
            modes=tuple(json.loads(handle.attrs["modes"])),
            n_kept=int(group["n_kept"]),
            amplitude=float(group["amplitude"]),
            **arrays,
        )
