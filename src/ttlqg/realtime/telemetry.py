"""Per-frame telemetry of an experiment, written in the loop without formatting, saved as HDF5.

Arrays (preallocated for every planned frame; ``n_done`` counts completed frames):

=====================  ===============  ==========================================
name                   shape, dtype     meaning
=====================  ===============  ==========================================
frame                  (n,) int64       bench frame counter used for this row
exposure_start_ns      (n,) int64       exposure start, ``time.monotonic_ns`` clock
image_ready_ns         (n,) int64       image available
received_ns            (n,) int64       image copied out by the control loop
measured_ns            (n,) int64       measurement done
command_ns             (n,) int64       command written to the mirror
disturbance_ns         (n,) int64       disturbance of this frame written
measurement            (n, m) float64   measured modes (command units)
command                (n, 2) float64   tip/tilt correction applied (after clipping)
disturbance            (n, 2) float64   tip/tilt disturbance applied
flags                  (n,) uint8       bit 0 dropped, 1 clipped, 2 non-finite
drop_cause             (n,) uint8       why a dropped frame was dropped (below)
drop_criterion         (n,) uint8       which test attributed it (below)
drop_value_ns          (n,) int64       what that test measured
drop_threshold_ns      (n,) int64       the threshold it exceeded
wake_late_ns           (n,) int64       how late the loop's wait before this frame returned
bench_compute_ns       (n,) int64       the camera's computation of this frame (0: not said)
bench_noise_ns         (n,) int64       the camera's latest noise draw then (0: not said)
=====================  ===============  ==========================================

Every dropped frame has one cause (:data:`DROP_CAUSES`, by code):

* ``startup`` (1): before the loop's first frame (the ready barrier makes these rare);
* ``bench`` (2): the camera (simulated bench) skipped the frame or delivered it too late
  through its own computation;
* ``loop`` (3): the image was on time, the control loop's command was not, and the loop
  had its CPU;
* ``host`` (4): a process lost its CPU for longer than the loop's slack: the bench's frame
  or noise draw took far longer than measured warm, or the loop woke late from its sleep,
  picked its image up late while polling, or computed far longer than its warm cost.

Each drop also records the test that attributed it (:data:`DROP_CRITERIA`, by code), the
quantity it measured and the threshold that quantity exceeded, so that an attribution can
be audited frame by frame:

* ``camera skipped`` (1): the camera said it skipped the frame (``Frame.skipped``; its note
  says bench or host); value: the frames it skipped;
* ``image late`` (2): the image came later after its exposure start than the read-out plus
  half the loop's slack; bench or host by the camera's note;
* ``woke late`` (3), ``picked up late`` (4), ``computed long`` (5): the host's, when the
  loop's wait returned, its image pick-up or its computation took longer than allowed;
* ``command late`` (6): the loop's own: none of the above, the command simply landed after
  the next exposure had begun; value: command time after the frame's exposure start,
  threshold: the period;
* ``missed`` (7): a published frame the loop never picked up while its wait was on time
  (the loop's; value: its wake lateness);
* ``before first`` (8): start-up.

Offline runs use the bench's simulated clock for exposure and read-out and add the
measured compute durations to it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..disturbance import AXIS_NAMES
from ..errors import MissingFileError, TelemetryFormatError
from ..outputs import hdf5_output
from ..persistence import check_header, header, to_jsonable

__all__ = [
    "Telemetry",
    "ExperimentResult",
    "DROPPED",
    "CLIPPED",
    "NONFINITE",
    "SCHEMA",
    "DROP_CAUSES",
    "DROP_STARTUP",
    "DROP_BENCH",
    "DROP_LOOP",
    "DROP_HOST",
    "DROP_CRITERIA",
]

DROPPED, CLIPPED, NONFINITE = 1, 2, 4
DROP_STARTUP, DROP_BENCH, DROP_LOOP, DROP_HOST = 1, 2, 3, 4
DROP_CAUSES = {DROP_STARTUP: "startup", DROP_BENCH: "bench", DROP_LOOP: "loop", DROP_HOST: "host"}
"""Drop cause codes of the ``drop_cause`` column and their names (module docstring)."""
(
    CRITERION_SKIPPED,
    CRITERION_IMAGE_LATE,
    CRITERION_WOKE_LATE,
    CRITERION_PICKED_UP_LATE,
    CRITERION_COMPUTED_LONG,
    CRITERION_COMMAND_LATE,
    CRITERION_MISSED,
    CRITERION_BEFORE_FIRST,
) = range(1, 9)
DROP_CRITERIA = {
    CRITERION_SKIPPED: "camera skipped",
    CRITERION_IMAGE_LATE: "image late",
    CRITERION_WOKE_LATE: "woke late",
    CRITERION_PICKED_UP_LATE: "picked up late",
    CRITERION_COMPUTED_LONG: "computed long",
    CRITERION_COMMAND_LATE: "command late",
    CRITERION_MISSED: "missed",
    CRITERION_BEFORE_FIRST: "before first",
}
"""Codes of the ``drop_criterion`` column and their names (module docstring)."""
SCHEMA = "ttlqg.experiment"
_TIMES = ("exposure_start_ns", "image_ready_ns", "received_ns", "measured_ns", "command_ns", "disturbance_ns")
_AUDIT = ("drop_value_ns", "drop_threshold_ns", "wake_late_ns", "bench_compute_ns", "bench_noise_ns")
INT_COLUMNS = (*_TIMES, *_AUDIT)
"""The int64 columns, in the order of the rows of :attr:`Telemetry.int_block`."""
MARK_COLUMNS = ("flags", "drop_cause", "drop_criterion")
"""The uint8 columns, in the order of the rows of :attr:`Telemetry.mark_block`."""
_COLUMNS = ("frame", *_TIMES, "measurement", "command", "disturbance", "flags", "drop_cause", "drop_criterion", *_AUDIT)


class Telemetry:
    """Preallocated telemetry arrays for ``n_frames`` frames of ``n_modes`` measured modes."""

    def __init__(self, n_frames: int, n_modes: int):
        self.frame = np.full(n_frames, -1, dtype=np.int64)
        # The int64 and the uint8 columns are the rows of two blocks (INT_COLUMNS, MARK_COLUMNS):
        # the compiled loop (ttlqg.realtime.compiled) takes each block as one array.
        self.int_block = np.zeros((len(INT_COLUMNS), n_frames), dtype=np.int64)
        self.mark_block = np.zeros((len(MARK_COLUMNS), n_frames), dtype=np.uint8)
        for row, name in enumerate(INT_COLUMNS):
            setattr(self, name, self.int_block[row])
        for row, name in enumerate(MARK_COLUMNS):
            setattr(self, name, self.mark_block[row])
        self.measurement = np.zeros((n_frames, n_modes))
        self.command = np.zeros((n_frames, 2))
        self.disturbance = np.zeros((n_frames, 2))
        self.n_done = 0

    def touch(self) -> None:
        """Write every array once, so the loop's first frames do not pay for fresh pages."""
        for name in _COLUMNS:
            array = getattr(self, name)
            array[...] = array

    def attribute(self, row: int, cause: int, criterion: int, value: int, threshold: int) -> None:
        """Record why frame ``row`` was dropped: its cause, the test that said so, its measure and threshold."""
        self.drop_cause[row] = cause
        self.drop_criterion[row] = criterion
        self.drop_value_ns[row] = value
        self.drop_threshold_ns[row] = threshold

    def arrays(self) -> dict[str, NDArray]:
        """Every array, cut to the completed frames."""
        n = self.n_done
        return {name: getattr(self, name)[:n].copy() for name in _COLUMNS}


@dataclass
class ExperimentResult:
    """What an experiment recorded, and why it ended.

    Attributes
    ----------
    arrays : dict of str to ndarray
        The telemetry of every completed frame (module docstring).
    reason : str
        ``"completed"`` or why the run stopped early.
    metadata : dict
        Configuration, controller, schedule, software version, host, start time (UTC).
    fs : float
        Frame rate in Hz.
    """

    arrays: dict[str, NDArray]
    reason: str
    metadata: dict[str, Any] = field(default_factory=dict)
    fs: float = 100.0

    @property
    def completed(self) -> bool:
        """True for a normal end."""
        return self.reason == "completed"

    def to_dict(self) -> dict[str, Any]:
        """The run as a document to nest in another (:mod:`ttlqg.persistence`; :meth:`save` is its own file)."""
        return {**header(SCHEMA, 1), "arrays": dict(self.arrays), "reason": self.reason,
                "metadata": to_jsonable(self.metadata, lenient=True), "fs": self.fs}  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ExperimentResult:
        """Build from :meth:`to_dict` output (arrays from lists or datasets)."""
        check_header(data, SCHEMA, (1,), "experiment")
        arrays = {name: np.asarray(values) for name, values in data["arrays"].items()}
        return cls(arrays, str(data["reason"]), dict(data["metadata"]), float(data["fs"]))

    @property
    def residuals(self) -> NDArray:
        """Measured tip/tilt, shape ``(n_frames, 2)``."""
        return self.arrays["measurement"][:, :2]

    @property
    def kept(self) -> NDArray:
        """Frames that were measured and commanded (not flagged :data:`DROPPED`), shape ``(n_frames,)``."""
        return (self.arrays["flags"] & DROPPED) == 0

    @property
    def rms(self) -> NDArray:
        """RMS of the measured tip/tilt over frames not dropped."""
        kept = self.kept
        return np.sqrt(np.mean(self.residuals[kept] ** 2, axis=0))

    def interpolated_residuals(self) -> NDArray:
        """Measured tip/tilt with the dropped frames filled by linear interpolation (for spectra).

        A dropped frame has no measurement; a spectrum needs a uniform series. With a few
        percent of frames dropped the filled values bias the PSD far less than zeros would.
        """
        residuals = self.residuals.copy()
        kept = self.kept
        if kept.all() or not kept.any():
            return residuals
        index = np.arange(residuals.shape[0])
        for axis in range(residuals.shape[1]):
            residuals[~kept, axis] = np.interp(index[~kept], index[kept], residuals[kept, axis])
        return residuals

    @property
    def n_dropped(self) -> int:
        """Frames flagged as dropped."""
        return int(np.count_nonzero(~self.kept))

    @property
    def budget_warning(self) -> str | None:
        """What a real-time run recorded when its bench process measured itself over budget (None: it did not)."""
        return (self.metadata.get("realtime") or {}).get("budget_warning")

    def drops_by_cause(self) -> dict[str, int]:
        """Dropped frames per cause (module docstring); every name present, zeros included.

        Files written before causes were recorded count all their drops as ``"unknown"``.
        """
        return self._drops_by("drop_cause", DROP_CAUSES)

    def drops_by_criterion(self) -> dict[str, int]:
        """Dropped frames per attributing test (:data:`DROP_CRITERIA`), as :meth:`drops_by_cause` counts causes."""
        return self._drops_by("drop_criterion", DROP_CRITERIA)

    def _drops_by(self, column: str, names: dict[int, str]) -> dict[str, int]:
        """Dropped frames per code of ``column``; code 0, or a file without the column, counted as ``"unknown"``."""
        dropped = ~self.kept
        codes = self.arrays.get(column)
        counts = {name: 0 for name in names.values()}
        if codes is None:
            counts["unknown"] = int(np.count_nonzero(dropped))
            return counts
        for code, name in names.items():
            counts[name] = int(np.count_nonzero(dropped & (codes == code)))
        unknown = int(np.count_nonzero(dropped & (codes == 0)))
        if unknown:
            counts["unknown"] = unknown
        return counts

    def latency_percentiles(self, percentiles: tuple[float, ...] = (50.0, 99.0, 100.0)) -> dict[str, list[float]]:
        """Delays of the measured frames at the percentiles, in frames.

        Keys: ``exposure_to_command`` and ``exposure_to_measurement`` (the paper's), and the
        control loop's own, from the image being ready: ``ready_to_received`` (pick-up and
        copy out of the camera), ``ready_to_measured`` and ``ready_to_command`` (measurement,
        controller and mirror write included).
        """
        period = 1e9 / self.fs
        kept = self.kept & (self.arrays["command_ns"] > 0)
        spans = (
            ("exposure_to_command", "exposure_start_ns", "command_ns"),
            ("exposure_to_measurement", "exposure_start_ns", "measured_ns"),
            ("ready_to_received", "image_ready_ns", "received_ns"),
            ("ready_to_measured", "image_ready_ns", "measured_ns"),
            ("ready_to_command", "image_ready_ns", "command_ns"),
        )
        result = {}
        for name, begin, end in spans:
            if begin not in self.arrays or end not in self.arrays:
                continue
            delays = (self.arrays[end][kept] - self.arrays[begin][kept]) / period
            result[name] = np.percentile(delays, percentiles).tolist() if delays.size else []
        return result

    def save(self, path: str | Path) -> None:
        """Write one HDF5 file: every array plus metadata (JSON attributes)."""
        with hdf5_output(path) as handle:
            handle.attrs["schema"] = SCHEMA
            handle.attrs["version"] = 1
            handle.attrs["reason"] = self.reason
            handle.attrs["fs"] = self.fs
            handle.attrs["metadata"] = json.dumps(self.metadata, default=_json_default)
            handle.attrs["axis_names"] = json.dumps(list(AXIS_NAMES))
            handle.attrs["units"] = "mirror command units (rad rms on the simulated bench); times in ns"
            for name, values in self.arrays.items():
                handle[name] = values

    @classmethod
    def load(cls, path: str | Path) -> ExperimentResult:
        """Read a file written by :meth:`save`."""
        import h5py

        name = Path(path).name
        try:
            with h5py.File(path, "r") as handle:
                if handle.attrs.get("schema") != SCHEMA:
                    raise TelemetryFormatError(f"{name}: not a ttlqg experiment file")
                arrays = {key: np.array(handle[key]) for key in handle}
                return cls(
                    arrays, str(handle.attrs["reason"]), json.loads(handle.attrs["metadata"]), float(handle.attrs["fs"])
                )
        except TelemetryFormatError:
            raise
        except FileNotFoundError:
            raise MissingFileError(f"experiment file not found: {path}") from None
        except (OSError, KeyError, ValueError, TypeError) as error:
            raise TelemetryFormatError(f"{name}: not a readable ttlqg experiment file (HDF5): {error}") from error

    def to_pandas(self) -> Any:
        """A ``pandas.DataFrame`` with one row per frame (needs pandas)."""
        try:
            import pandas as pd
        except ImportError as error:  # pragma: no cover - optional
            raise ImportError("to_pandas needs pandas: pip install pandas") from error
        columns: dict[str, NDArray] = {}
        for name, values in self.arrays.items():
            if values.ndim == 1:
                columns[name] = values
            else:
                for j in range(values.shape[1]):
                    columns[f"{name}_{j}"] = values[:, j]
        return pd.DataFrame(columns)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)
