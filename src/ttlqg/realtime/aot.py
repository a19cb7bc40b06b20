"""Export a run to the Adaptive Optics Telemetry (AOT) standard (FITS), through ``aotpy``.

AOT has no focal-plane sensor type: the FAST sensor is written as a one-subaperture
Shack-Hartmann sensor (its two "slopes" are the tip/tilt measurement), the mirror's tip/tilt
channel as a tip-tilt mirror, and the loop with its commands, frame rate and timestamps.
``aotpy`` is an optional extra: ``pip install ttlqg[aot]``.
"""

from __future__ import annotations

import datetime
import json
from pathlib import Path

import numpy as np

from ..aot_input import COMMANDS_KEY
from ..outputs import atomic_path
from .telemetry import ExperimentResult

__all__ = ["export_aot"]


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
