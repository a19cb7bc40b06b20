"""Calibration files of version 1, the first layout: read so that old calibrations still load.

:meth:`ttlqg.optics.Calibration.save` writes version 2 (:mod:`ttlqg.persistence`: the
same arrays, the rest as one JSON document). Version 1 held all arrays as float64
datasets and the rest as attributes (JSON strings or scalars)::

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

import json
from pathlib import Path

import numpy as np

from ..errors import TelemetryFormatError
from .calibration import _ARRAYS, Calibration
from .fast import FastSensor, SidelobeGeometry

__all__ = ["read_calibration", "is_version_1", "CALIBRATION_SCHEMA"]

CALIBRATION_SCHEMA = "ttlqg.fast_calibration"


def is_version_1(path: str | Path) -> bool:
    """Whether ``path`` is an HDF5 calibration file of version 1 (no JSON document)."""
    import h5py

    try:
        with h5py.File(path, "r") as handle:
            return handle.attrs.get("schema") == CALIBRATION_SCHEMA and "document" not in handle.attrs
    except OSError:  # not HDF5, or missing: the general reader says which
        return False


def read_calibration(path: str | Path) -> Calibration:
    """Read a version-1 calibration file (module docstring)."""
    import h5py

    with h5py.File(path, "r") as handle:
        if handle.attrs.get("schema") != CALIBRATION_SCHEMA:
            raise TelemetryFormatError(f"{Path(path).name}: not a ttlqg FAST calibration file")
        group = handle["geometry"].attrs
        sensor = FastSensor(SidelobeGeometry.from_dict(group), float(group["region_radius"]))
        arrays = {name: np.array(handle[name]) for name in _ARRAYS}
        return Calibration(
            sensor=sensor,
            modes=tuple(json.loads(handle.attrs["modes"])),
            n_kept=int(group["n_kept"]),
            amplitude=float(group["amplitude"]),
            **arrays,
        )
