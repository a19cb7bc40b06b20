"""Telemetry in and out: the file readers, AOT, the pseudo-open loop and the series checks.

The layer above the core and below identification: nothing here fits a model.

- :mod:`.checks`: checks on a series that need no fit (dead or unresolvable axes, the
  sampling rate), run before any costly work.
- :mod:`.pol`: the pseudo-open loop of residuals and commands, either sign convention.
- :mod:`.aot`: AO Telemetry (FITS, through ``aotpy``) in and out, with the metadata key
  that says which sign a file's commands have.
- :mod:`.pyrtc_session`: pyRTC telemetry sessions (read from their files, no pyRTC
  needed): the modes' pseudo-open loop, its rate and the loop's delay.
- :mod:`.readers`: ``.npy``, text, FITS, HDF5, AOT files and pyRTC sessions as
  ``(n_samples, n_axes)`` float64, and the pseudo-open loop of residual and command files.
"""

from .aot import AOTTelemetry, export_aot, is_aot_file, read_aot
from .checks import MIN_SAMPLES, check_resolvable, check_sampling_frequency
from .pol import pseudo_open_loop
from .pyrtc_session import PyrtcSession, is_pyrtc_session, read_pyrtc_session
from .readers import pseudo_open_loop_from_files, read_telemetry, read_telemetry_and_rate, resolve_rate

__all__ = [
    "read_telemetry",
    "read_telemetry_and_rate",
    "resolve_rate",
    "pseudo_open_loop",
    "pseudo_open_loop_from_files",
    "AOTTelemetry",
    "read_aot",
    "is_aot_file",
    "export_aot",
    "PyrtcSession",
    "read_pyrtc_session",
    "is_pyrtc_session",
    "check_resolvable",
    "check_sampling_frequency",
    "MIN_SAMPLES",
]
