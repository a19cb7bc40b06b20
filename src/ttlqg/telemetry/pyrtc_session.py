r"""pyRTC telemetry sessions in: the modes' pseudo-open loop, its rate and the loop's delay.

A session of pyRTC's :class:`pyrtc.telemetry.Telemetry` (``Telemetry.save``, or a ring
buffer's dump) is a folder: ``session.json`` (its manifest: schema version, the streams, the
config it was given) and per stream ``frames.npy``, ``timestamps.npy`` (Unix seconds of each
publication), ``frame_ids.npy`` (the camera frame each publication derives from) and
``metadata.json``. This reader opens those files itself, so it needs no pyRTC.

What it rebuilds, in pyRTC's modal frame (:mod:`pyrtc.loop`: ``residual = cm @ signal``
and the pseudo-open loop ``pol_k = residual_k - applied_k``, the command sent ``delay``
frames earlier):

* **the residual modes**: the ``signal`` stream (slopes) times a control matrix: the
  pseudo-inverse of the interaction matrix in ``reconstructor`` (pyRTC's calibration file,
  ``.npz``, or a plain ``.npy``), or that file's transpose shape read as a control matrix
  ``(n_modes, n_signal)``; without ``reconstructor`` the file the session's config names as
  ``loop.im_file``, where it exists. A residual stream whose frames are as long as the
  command's is taken as modes already.
* **the applied commands**: the ``wfc`` stream (absolute modal commands), paired with the
  residual frames by frame id (the loop stamps each command with the id of the frame it
  was computed from), or, for sessions without ids, by position. A session without a
  command stream is open loop: its residual modes are the series.
* **the rate**: the median interval of the residual stream's timestamps.
* **the delay**: ``delay``, else the session config's ``loop.predictor.delay_frames``.

A residual stream that missed publications (a jump in its frame ids) is refused: the
pseudo-open loop of a series with a hole is not a series.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import MissingFileError, ParameterError, TelemetryFormatError
from ..persistence import DuplicateKeyError, loads
from .pol import pseudo_open_loop

__all__ = ["PyrtcSession", "is_pyrtc_session", "read_pyrtc_session", "SESSION_FILE"]

logger = logging.getLogger(__name__)

SESSION_FILE = "session.json"
"""The manifest's name in a session folder."""

_RESIDUAL_STREAM = "signal"
_COMMAND_STREAM = "wfc"


@dataclass(frozen=True)
class PyrtcSession:
    """The series :func:`read_pyrtc_session` rebuilt.

    Attributes
    ----------
    open_loop : ndarray, shape (n_samples, n_modes)
        The chosen modes' pseudo-open loop (open loop for an open-loop session), pyRTC's
        modal units, float64.
    fs : float
        Frame rate in Hz, from the timestamps.
    modes : tuple of int
        The modes' indices in pyRTC's mode vector.
    delay : int or None
        The loop delay used (None for an open-loop session).
    residual_stream, command_stream : str or None
        The streams read.
    source : str
        How the residual modes were obtained (for the log and the report).
    """

    open_loop: NDArray
    fs: float
    modes: tuple[int, ...]
    delay: int | None
    residual_stream: str
    command_stream: str | None
    source: str

    @property
    def closed(self) -> bool:
        """Whether the session was in closed loop (the series is a pseudo-open loop)."""
        return self.command_stream is not None


def _manifest_path(path: Path) -> Path | None:
    if path.is_dir() and (path / SESSION_FILE).is_file():
        return path / SESSION_FILE
    if path.is_file() and path.name == SESSION_FILE:
        return path
    return None


def is_pyrtc_session(path: str | Path) -> bool:
    """Whether ``path`` is a pyRTC telemetry session: its folder or its ``session.json``.

    Parameters
    ----------
    path : str or Path
        A folder or a file.
    """
    return _manifest_path(Path(path)) is not None


def _load_manifest(manifest: Path) -> dict[str, Any]:
    try:
        payload = loads(manifest.read_text(encoding="utf-8"))
    except DuplicateKeyError as error:
        raise TelemetryFormatError(f"{manifest}: {error}") from error
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise TelemetryFormatError(f"{manifest}: not a readable pyRTC session manifest ({error})") from error
    if not isinstance(payload, dict) or not isinstance(payload.get("streams"), list):
        raise TelemetryFormatError(f"{manifest}: a pyRTC session manifest holds a 'streams' list; this one does not")
    return payload


def _resolve(records: dict[str, dict[str, Any]], name: str | None, default: str, folder: Path, what: str) -> str | None:
    """The stream ``name``; else ``default``, or the one stream named ``*_default`` (a prefixed alias)."""
    if name is not None:
        if name not in records:
            raise TelemetryFormatError(
                f"{folder.name}: no {what} stream {name!r} in the session (it holds {sorted(records)})"
            )
        return name
    if default in records:
        return default
    suffixed = [stream for stream in records if stream.endswith(f"_{default}")]
    return suffixed[0] if len(suffixed) == 1 else None


def _stream(folder: Path, records: dict[str, dict[str, Any]], name: str) -> dict[str, NDArray | None]:
    record = records[name]
    loaded: dict[str, NDArray | None] = {}
    for key, required in (("frames_file", True), ("timestamps_file", True), ("frame_ids_file", False)):
        if key not in record:
            if required:
                raise TelemetryFormatError(f"the session's stream {name!r} names no {key}")
            loaded[key] = None
            continue
        path = folder / str(record[key])
        if not path.is_file():
            raise MissingFileError(f"the session's stream {name!r}: {path} is missing")
        try:
            loaded[key] = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as error:
            raise TelemetryFormatError(f"{path}: not a readable .npy file ({error})") from error
    frames = np.asarray(loaded["frames_file"])
    if frames.dtype.kind not in "biuf" or frames.ndim < 1 or frames.shape[0] < 2:
        raise TelemetryFormatError(
            f"the session's stream {name!r} holds no numeric frames ({frames.dtype}, {frames.shape})"
        )
    loaded["frames_file"] = frames.reshape(frames.shape[0], -1).astype(np.float64)
    return loaded


def _control_matrix(source: str | Path | NDArray, n_signal: int, n_modes: int | None) -> NDArray:
    """The control matrix (n_modes, n_signal) from an interaction matrix (pseudo-inverse) or a control matrix."""
    if isinstance(source, str | Path):
        path = Path(source)
        if not path.is_file():
            raise MissingFileError(f"reconstructor file not found: {path}")
        try:
            loaded = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as error:
            raise TelemetryFormatError(f"{path}: not a .npy or pyRTC calibration (.npz) file ({error})") from error
        if isinstance(loaded, np.lib.npyio.NpzFile):
            with loaded:  # pyRTC's calibration file: the array under "data", its record beside it
                names = list(loaded.files)
                if "data" not in names and len(names) != 1:
                    raise TelemetryFormatError(
                        f"{path}: a calibration archive holds its array as 'data'; found {names}"
                    )
                matrix = np.asarray(loaded["data" if "data" in names else names[0]], dtype=float)
        else:
            matrix = np.asarray(loaded, dtype=float)
    else:
        matrix = np.asarray(source, dtype=float)
    matrix = matrix.reshape(matrix.shape[0], -1) if matrix.ndim > 2 else matrix
    if matrix.ndim != 2 or not np.all(np.isfinite(matrix)):
        raise TelemetryFormatError(f"reconstructor must be a finite 2-D matrix, got shape {matrix.shape}")
    if matrix.shape[0] == n_signal:  # an interaction matrix (signal x modes), as pyRTC saves
        control = np.linalg.pinv(matrix)
    elif matrix.shape[1] == n_signal:
        control = matrix
    else:
        raise TelemetryFormatError(
            f"reconstructor has shape {matrix.shape}: an interaction matrix is ({n_signal}, n_modes) and a control "
            f"matrix (n_modes, {n_signal}) for this session's {n_signal}-value signal"
        )
    if n_modes is not None and control.shape[0] < n_modes:
        raise TelemetryFormatError(
            f"reconstructor gives {control.shape[0]} modes; the session's commands have {n_modes}"
        )
    return control[:n_modes] if n_modes is not None else control


def _config_value(manifest: dict[str, Any], *keys: str) -> Any:
    node: Any = manifest.get("config")
    for key in keys:
        if not isinstance(node, dict) or key not in node:
            return None
        node = node[key]
    return node


def _rate(timestamps: NDArray, name: str) -> float:
    intervals = np.diff(np.asarray(timestamps, dtype=float))
    intervals = intervals[np.isfinite(intervals)]
    period = float(np.median(intervals)) if intervals.size else 0.0
    if not period > 0:
        raise TelemetryFormatError(f"the session's stream {name!r} has no increasing timestamps to give its rate")
    return 1.0 / period


def _check_consecutive(ids: NDArray | None, name: str) -> None:
    if ids is None:
        return
    steps = np.diff(np.asarray(ids, dtype=np.int64))
    holes = np.flatnonzero(steps != 1)
    if holes.size:
        raise TelemetryFormatError(
            f"the session's stream {name!r} missed frames: its frame ids jump {holes.size} time(s), first after id "
            f"{int(ids[holes[0]])} (to {int(ids[holes[0] + 1])}); a pseudo-open loop cannot be rebuilt across a hole"
        )


def read_pyrtc_session(
    path: str | Path,
    *,
    modes: Sequence[int] | None = None,
    delay: int | None = None,
    reconstructor: str | Path | NDArray | None = None,
    residual_stream: str | None = None,
    command_stream: str | None = _COMMAND_STREAM,
) -> PyrtcSession:
    """Read a pyRTC telemetry session and rebuild its modes' pseudo-open loop (module docstring).

    Parameters
    ----------
    path : str or Path
        The session's folder or its ``session.json``.
    modes : sequence of int, optional
        Modes to return (pyRTC's mode indices). Default ``(0, 1)``, tip and tilt (every
        mode of a one-mode loop).
    delay : int, optional
        Loop delay in frames (>= 1): the command applied during exposure ``k`` was
        computed from frame ``k - delay``. Default: the session config's
        ``loop.predictor.delay_frames``.
    reconstructor : path or ndarray, optional
        Interaction matrix (``(n_signal, n_modes)``, pyRTC's ``.npz`` calibration file or
        ``.npy``) or control matrix (``(n_modes, n_signal)``) that turns the residual
        stream into modes. Default: the config's ``loop.im_file`` where that file exists.
    residual_stream : str, optional
        The residual stream. Default ``"signal"``, or the one stream named ``*_signal``.
    command_stream : str or None, optional
        The command stream. Default ``"wfc"`` (or the one ``*_wfc``); a session without
        it is open loop, and None reads a closed-loop session's residuals alone.

    Returns
    -------
    PyrtcSession

    Raises
    ------
    MissingFileError
        The session, a stream's file or the reconstructor is missing.
    TelemetryFormatError
        Not a session, a stream missing or unreadable, slopes without a reconstructor, a
        hole in the frame ids.
    ParameterError
        ``modes`` or ``delay`` out of range, or no delay known for a closed-loop session.

    See Also
    --------
    ttlqg.read_telemetry_and_rate : reads a session like any telemetry file.
    ttlqg.integrations.pyrtc : ttlqg as a predictor inside pyRTC's loop.
    """
    path = Path(path)
    if not path.exists():
        raise MissingFileError(f"pyRTC session not found: {path}")
    manifest_path = _manifest_path(path)
    if manifest_path is None:
        raise TelemetryFormatError(f"{path} is not a pyRTC telemetry session (no {SESSION_FILE})")
    folder = manifest_path.parent
    manifest = _load_manifest(manifest_path)
    records = {str(r.get("name")): r for r in manifest["streams"] if isinstance(r, dict)}
    residual_name = _resolve(records, residual_stream, _RESIDUAL_STREAM, folder, "residual")
    if residual_name is None:
        raise TelemetryFormatError(
            f"{folder.name}: no {_RESIDUAL_STREAM!r} stream in the session (it holds {sorted(records)}); name the "
            "residual stream"
        )
    residual = _stream(folder, records, residual_name)
    _check_consecutive(residual["frame_ids_file"], residual_name)
    signal = residual["frames_file"]
    # The default command stream may be absent (an open-loop session); one named must be there.
    named = None if command_stream == _COMMAND_STREAM else command_stream
    command_name = None if command_stream is None else _resolve(records, named, _COMMAND_STREAM, folder, "command")
    commands = _stream(folder, records, command_name) if command_name else None
    n_command = None if commands is None else commands["frames_file"].shape[1]

    if reconstructor is None:
        im_file = _config_value(manifest, "loop", "im_file")
        candidates = [] if not im_file else [folder / str(im_file), Path(str(im_file))]
        config_path = manifest.get("config_path")
        if im_file and config_path:
            candidates.insert(1, Path(str(config_path)).parent / str(im_file))
        found = next((candidate for candidate in candidates if candidate.is_file()), None)
        if found is not None and (n_command is None or signal.shape[1] != n_command):
            reconstructor = found
    if reconstructor is not None:
        control = _control_matrix(reconstructor, signal.shape[1], n_command)
        residual_modes = signal @ control.T
        named = Path(reconstructor).name if isinstance(reconstructor, str | Path) else "an array"
        source = f"{residual_name} x the reconstructor ({named})"
    elif n_command is None or signal.shape[1] == n_command:
        residual_modes = signal
        source = f"{residual_name}, taken as modes"
    else:
        raise TelemetryFormatError(
            f"{folder.name}: stream {residual_name!r} holds {signal.shape[1]} values a frame and the commands "
            f"{n_command} modes: give reconstructor= (pyRTC's interaction-matrix file) to turn it into modes"
        )

    n_modes = residual_modes.shape[1]
    chosen = (
        tuple(int(m) for m in ((0, 1) if n_modes >= 2 else (0,))) if modes is None else tuple(int(m) for m in modes)
    )
    if not chosen or len(set(chosen)) != len(chosen) or not all(0 <= m < n_modes for m in chosen):
        raise ParameterError(f"modes must be distinct indices in [0, {n_modes}), got {chosen}")
    fs = _rate(residual["timestamps_file"], residual_name)

    if commands is None:
        logger.info("%s: open-loop pyRTC session, modes %s of %s at %.6g Hz", folder.name, chosen, source, fs)
        return PyrtcSession(residual_modes[:, chosen].copy(), fs, chosen, None, residual_name, None, source)
    if delay is None:
        delay = _config_value(manifest, "loop", "predictor", "delay_frames")
        if delay is None:
            raise ParameterError(
                f"{folder.name}: a closed-loop session needs the loop's delay; its config has no "
                "loop.predictor.delay_frames: give delay (frames)"
            )
    if isinstance(delay, bool) or not isinstance(delay, int | np.integer) or delay < 1:
        raise ParameterError(f"delay must be a whole number of frames >= 1, got {delay!r}")
    applied = commands["frames_file"][:, list(chosen)]
    ids, command_ids = residual["frame_ids_file"], commands["frame_ids_file"]
    if ids is not None and command_ids is not None:
        # The command applied during exposure f was computed from frame f - delay.
        by_id = {int(i): row for row, i in enumerate(command_ids)}
        rows = [by_id.get(int(i) - delay) for i in ids]
        have = [row is not None for row in rows]
        if not any(have):
            raise TelemetryFormatError(
                f"{folder.name}: no command matches a residual frame at delay {delay} (frame ids "
                f"{int(ids[0])}..{int(ids[-1])}, commands {int(command_ids[0])}..{int(command_ids[-1])})"
            )
        first, last = have.index(True), len(have) - 1 - have[::-1].index(True)
        if not all(have[first : last + 1]):
            missing = [int(ids[k]) for k in range(first, last + 1) if not have[k]]
            raise TelemetryFormatError(
                f"{folder.name}: the session's stream {command_name!r} missed frames inside the residual's "
                f"span: {len(missing)} residual frame(s) have no command at delay {delay}, first id {missing[0]}; "
                "a pseudo-open loop cannot be rebuilt across a hole"
            )
        picked = applied[[rows[k] for k in range(first, last + 1)]]
        open_loop = residual_modes[first : last + 1, chosen] - picked
    else:
        if applied.shape[0] != residual_modes.shape[0]:
            raise TelemetryFormatError(
                f"{folder.name}: without frame ids the streams pair by position, but they hold "
                f"{residual_modes.shape[0]} and {applied.shape[0]} frames"
            )
        open_loop = pseudo_open_loop(residual_modes[:, chosen], applied, int(delay), commands_add=True)
    logger.info("%s: closed-loop pyRTC session, modes %s of %s, pseudo-open loop at delay %d, %.6g Hz",
                folder.name, chosen, source, delay, fs)  # fmt: skip
    return PyrtcSession(np.ascontiguousarray(open_loop), fs, chosen, int(delay), residual_name, command_name, source)
