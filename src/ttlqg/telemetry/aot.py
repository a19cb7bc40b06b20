"""AO Telemetry (AOT) files in and out: a tip/tilt loop's series, its frame rate and its delay.

AOT is the FITS-based telemetry standard ESO distributes AO data in; ``aotpy`` (the
optional ``aot`` extra) reads it. A file holds an :class:`aotpy.AOSystem` with its
sensors, correctors and loops. :func:`read_aot` picks the tip/tilt control loop (the
loop commanding a ``TipTiltMirror``, or the one named), takes its sensor's
measurements (two per frame) and, for a closed loop, its commands, and rebuilds the
pseudo-open-loop series with the loop's delay (:func:`ttlqg.pseudo_open_loop`):

* the frame rate is the loop's ``framerate``, checked against the timestamps (which
  must be there: they are how an uneven or gapped series is caught);
* the delay is the loop's ``delay`` (frames, from mid-exposure to mid-command) rounded
  to whole frames, unless one is given;
* the commands follow the AO convention (the correction subtracts) unless the file's
  metadata say ``TTLQG-COMMANDS = add``, as ttlqg's own exporter writes for its runs,
  whose corrector position adds (:mod:`ttlqg.telemetry.pol`).

:func:`export_aot` writes a real-time run the other way. AOT has no focal-plane sensor
type: the FAST sensor is written as a one-subaperture Shack-Hartmann sensor (its two
"slopes" are the tip/tilt measurement), the mirror's tip/tilt channel as a tip-tilt
mirror, and the loop with its commands, frame rate and timestamps, and the metadata key
:data:`COMMANDS_KEY` saying that the commands add. Reader and writer share that key here.
"""

from __future__ import annotations

import datetime
import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ..errors import TelemetryFormatError
from ..outputs import atomic_path
from .pol import pseudo_open_loop

if TYPE_CHECKING:
    from ..realtime.telemetry import ExperimentResult

__all__ = ["AOTTelemetry", "read_aot", "is_aot_file", "export_aot", "COMMANDS_KEY"]

COMMANDS_KEY = "TTLQG-COMMANDS"
"""Metadata key ttlqg's exporter sets to ``add``: its commands add to the measurement."""

RATE_TOLERANCE = 0.01
"""Relative disagreement allowed between a loop's frame rate and its timestamps."""


@dataclass(frozen=True)
class AOTTelemetry:
    """The tip/tilt series of one AOT loop.

    Attributes
    ----------
    open_loop : ndarray, shape (n_samples, 2)
        The open-loop series (pseudo-open-loop for a closed loop), in the file's units.
    fs : float
        Frame rate in Hz.
    loop : str
        The loop's name (``uid``).
    closed : bool
        Whether the loop was closed (and ``open_loop`` rebuilt).
    delay : int or None
        Whole frames of delay used to rebuild it (None for an open loop).
    commands_add : bool
        The sign convention used (see the module docstring).
    """

    open_loop: NDArray
    fs: float
    loop: str
    closed: bool
    delay: int | None
    commands_add: bool


def is_aot_file(path: str | Path) -> bool:
    """Whether a FITS file declares itself AOT (``AOT-VERS`` in its primary header).

    Parameters
    ----------
    path : str or Path
        A FITS file.
    """
    from astropy.io import fits
    from astropy.utils.exceptions import AstropyWarning

    try:
        with warnings.catch_warnings():  # a damaged file is for the FITS reader to name, not to print about
            warnings.simplefilter("ignore", AstropyWarning)
            return "AOT-VERS" in fits.getheader(str(path), 0)
    except (OSError, ValueError, TypeError, KeyError, IndexError):
        return False


def read_aot(path: str | Path, *, loop: str | None = None, delay: int | None = None) -> AOTTelemetry:
    """Read the tip/tilt loop of an AOT file (module docstring).

    Parameters
    ----------
    path : str or Path
        The AOT FITS file.
    loop : str, optional
        The loop's name when the file has several tip/tilt loops.
    delay : int, optional
        Whole frames of loop delay for a closed loop, instead of the file's ``delay``.

    Returns
    -------
    AOTTelemetry

    Raises
    ------
    TelemetryFormatError
        No tip/tilt loop, several (listed) and none named, no timestamps, a frame rate
        the timestamps contradict, measurements that are not two per frame, or a closed
        loop with no delay.
    """
    try:
        import aotpy
    except ImportError as error:
        raise TelemetryFormatError(
            f"{Path(path).name}: reading AOT files needs aotpy: pip install 'ttlqg[aot]'"
        ) from error
    name = Path(path).name
    try:
        system = aotpy.AOSystem.read_from_file(str(path))
    except Exception as error:  # aotpy fails in many ways on a file it cannot parse
        raise TelemetryFormatError(f"{name}: not a readable AOT file ({type(error).__name__}: {error})") from error
    chosen = _tip_tilt_loop(system, name, loop, aotpy)
    sensor = chosen.input_sensor
    image = getattr(sensor, "measurements", None)
    if image is None or image.data is None:
        raise TelemetryFormatError(f"{name}: loop {chosen.uid!r}: its sensor {sensor.uid!r} holds no measurements")
    measurements = _two_per_frame(np.asarray(image.data, dtype=float), name, f"sensor {sensor.uid!r} measurements")
    fs = _frame_rate(chosen, image, measurements.shape[0], name)
    commands_add = any(m.key == COMMANDS_KEY and str(m.value).strip().lower() == "add" for m in system.metadata or [])
    if not chosen.closed:
        return AOTTelemetry(measurements, fs, chosen.uid, False, None, commands_add)
    if chosen.commands is None or chosen.commands.data is None:
        raise TelemetryFormatError(
            f"{name}: loop {chosen.uid!r} is closed but holds no commands to rebuild the open loop"
        )
    commands = _two_per_frame(np.asarray(chosen.commands.data, dtype=float), name, f"loop {chosen.uid!r} commands")
    if commands.shape != measurements.shape:
        raise TelemetryFormatError(
            f"{name}: loop {chosen.uid!r}: {commands.shape[0]} commands for {measurements.shape[0]} measurements"
        )
    frames = _loop_delay(chosen, name, delay)
    open_loop = pseudo_open_loop(measurements, commands, frames, commands_add=commands_add)
    return AOTTelemetry(open_loop, fs, chosen.uid, True, frames, commands_add)


def _tip_tilt_loop(system: Any, name: str, wanted: str | None, aotpy: Any) -> Any:
    loops = list(system.loops or [])
    control = [item for item in loops if isinstance(item, aotpy.ControlLoop)]
    tip_tilt = [item for item in control if isinstance(item.commanded_corrector, aotpy.TipTiltMirror)]
    if wanted is not None:
        named = [item for item in control if item.uid == wanted]
        if not named:
            raise TelemetryFormatError(f"{name}: no control loop {wanted!r}; loops are {[item.uid for item in loops]}")
        return named[0]
    if not tip_tilt:
        raise TelemetryFormatError(
            f"{name}: no tip/tilt loop (a control loop commanding a TipTiltMirror); loops are "
            f"{[f'{item.uid} ({type(item.commanded_corrector).__name__})' for item in loops]}; name one with --dataset"
        )
    if len(tip_tilt) > 1:
        raise TelemetryFormatError(
            f"{name}: {len(tip_tilt)} tip/tilt loops {[item.uid for item in tip_tilt]}; name one with --dataset (loop=)"
        )
    return tip_tilt[0]


def _two_per_frame(values: NDArray, name: str, what: str) -> NDArray:
    """Frames x 2 from (t, 2), (t, 2, 1) or (t, 1, 2) arrays."""
    if values.ndim == 3 and 1 in values.shape[1:]:
        values = values.reshape(values.shape[0], -1)
    if values.ndim != 2 or values.shape[1] != 2:
        raise TelemetryFormatError(f"{name}: {what} have shape {values.shape}; a tip/tilt loop has two per frame")
    if not np.all(np.isfinite(values)):
        raise TelemetryFormatError(f"{name}: {what} hold {int((~np.isfinite(values)).sum())} non-finite value(s)")
    return np.ascontiguousarray(values)


def _frame_rate(chosen: Any, image: Any, n_frames: int, name: str) -> float:
    time = chosen.time or getattr(image, "time", None)
    stamps = None if time is None else getattr(time, "timestamps", None)
    if stamps is None or len(stamps) == 0:
        raise TelemetryFormatError(
            f"{name}: loop {chosen.uid!r} has no timestamps: they are how ttlqg checks that the series is "
            "evenly sampled"
        )
    seconds = np.asarray(stamps, dtype=float)
    if seconds.size != n_frames:
        raise TelemetryFormatError(f"{name}: {seconds.size} timestamps for {n_frames} frames")
    steps = np.diff(seconds)
    if steps.size == 0 or np.any(steps <= 0):
        raise TelemetryFormatError(f"{name}: timestamps must increase from frame to frame")
    from_stamps = 1.0 / float(np.median(steps))
    if np.max(np.abs(steps / np.median(steps) - 1.0)) > 0.5:
        raise TelemetryFormatError(
            f"{name}: timestamps are uneven (steps from {steps.min():.3g} to {steps.max():.3g} s): frames are missing"
        )
    declared = chosen.framerate
    if declared is None:
        return from_stamps
    if abs(float(declared) / from_stamps - 1.0) > RATE_TOLERANCE:
        raise TelemetryFormatError(
            f"{name}: loop {chosen.uid!r} declares {float(declared):g} Hz but its timestamps say {from_stamps:.6g} Hz"
        )
    return float(declared)


def _loop_delay(chosen: Any, name: str, delay: int | None) -> int:
    if delay is not None:
        return int(delay)
    if chosen.delay is None or not np.isfinite(chosen.delay):
        raise TelemetryFormatError(
            f"{name}: loop {chosen.uid!r} is closed but the file gives no loop delay to rebuild the open loop; "
            "give it (--loop-delay, in whole frames)"
        )
    return max(1, round(float(chosen.delay)))


def export_aot(result: ExperimentResult, path: str | Path) -> None:
    """Write ``result`` as an AOT FITS file.

    Parameters
    ----------
    result : ExperimentResult
        A run (for example ``ExperimentResult.load("run.h5")``).
    path : str or Path
        Output FITS file.
    """
    try:
        import aotpy
    except ImportError as error:
        raise ImportError("AOT export needs aotpy: pip install 'ttlqg[aot]'") from error
    arrays = result.arrays
    start_text = result.metadata.get("start_utc")
    start = datetime.datetime.fromisoformat(start_text) if start_text else None
    seconds = (arrays["exposure_start_ns"] - arrays["exposure_start_ns"][:1].min(initial=0)) / 1e9
    time = aotpy.Time("loop frames", timestamps=seconds.tolist(), frame_numbers=arrays["frame"].astype(float).tolist())
    system = aotpy.AOSystem(
        ao_mode="SCAO",
        name="ttlqg FAST tip/tilt loop",
        date_beginning=start,
        config=json.dumps({"reason": result.reason, **result.metadata}, default=str)[:60000],
    )
    system.main_telescope = aotpy.MainTelescope("FAST bench")
    source = aotpy.NaturalGuideStar("bench source")
    system.sources = [source]
    measurements = np.ascontiguousarray(arrays["measurement"][:, :2, None])
    # AOT's sensor types are concrete (Shack-Hartmann, pyramid): a one-subaperture
    # Shack-Hartmann carries a tip/tilt measurement with the right shape and meaning.
    sensor = aotpy.ShackHartmann(
        "FAST tip/tilt",
        source=source,
        n_valid_subapertures=1,
        measurements=aotpy.Image("FAST tip/tilt measurements", data=measurements, unit="rad", time=time),
    )
    system.wavefront_sensors = [sensor]
    mirror = aotpy.TipTiltMirror("DM tip/tilt", telescope=system.main_telescope)
    system.wavefront_correctors = [mirror]
    loop = aotpy.ControlLoop(
        "tip/tilt loop",
        input_sensor=sensor,
        commanded_corrector=mirror,
        commands=aotpy.Image("tip/tilt commands", data=np.ascontiguousarray(arrays["command"]), unit="rad", time=time),
        framerate=float(result.fs),
        closed=True,
        # A command computed from frame k acts on frame k + 1 (the timing convention).
        delay=1.0,
    )
    system.loops = [loop]
    # ttlqg's commands are corrector positions that add to the measurement, where AO
    # telemetry's corrections subtract: say so, for readers that rebuild the open loop.
    system.metadata = [aotpy.Metadatum(COMMANDS_KEY, "add", "commands add to the measurement")]
    with atomic_path(path, create=False) as temporary:
        system.write_to_file(str(temporary))
