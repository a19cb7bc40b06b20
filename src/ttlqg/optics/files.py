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
from typing import Any

import numpy as np

from ..errors import TelemetryFormatError
from .fast import FastSensor, SidelobeGeometry

__all__ = ["read_calibration_fields", "is_version_1", "CALIBRATION_SCHEMA", "VERSION_1_ARRAYS"]

CALIBRATION_SCHEMA = "ttlqg.fast_calibration"

VERSION_1_ARRAYS = (
    "best_flat",
    "reference_features",
    "interaction",
    "command_matrix",
    "singular_values",
    "validation_error",
    "measurement_noise",
)
"""The datasets of version 1, frozen with it: today's calibration may hold other arrays."""


def is_version_1(path: str | Path) -> bool:
    """Whether ``path`` is an HDF5 calibration file of version 1 (no JSON document).

    Parameters
    ----------
    path : str or Path
        A calibration file.
    """
    import h5py

    try:
        with h5py.File(path, "r") as handle:
            return handle.attrs.get("schema") == CALIBRATION_SCHEMA and "document" not in handle.attrs
    except OSError:  # not HDF5, or missing: the general reader says which
        return False


def read_calibration_fields(path: str | Path) -> dict[str, Any]:
    """Read a version-1 calibration file (module docstring) as the fields of :class:`~ttlqg.optics.Calibration`.

    Parameters
    ----------
    path : str or Path
        A calibration file of version 1.

    Returns
    -------
    dict
        ``sensor``, ``modes``, ``n_kept``, ``amplitude`` and the arrays of
        :data:`VERSION_1_ARRAYS`: the calibration's keyword arguments.
    """
    import h5py

    with h5py.File(path, "r") as handle:
        if handle.attrs.get("schema") != CALIBRATION_SCHEMA:
            raise TelemetryFormatError(f"{Path(path).name}: not a ttlqg FAST calibration file")
        group = handle["geometry"].attrs
        sensor = FastSensor(SidelobeGeometry.from_dict(group), float(group["region_radius"]))
        return {
            "sensor": sensor,
            "modes": tuple(json.loads(handle.attrs["modes"])),
            "n_kept": int(group["n_kept"]),
            "amplitude": float(group["amplitude"]),
            **{name: np.array(handle[name]) for name in VERSION_1_ARRAYS},
        }
