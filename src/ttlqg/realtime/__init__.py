"""Real-time experiments on the FAST bench: schedules, the runner, telemetry, the measured delay.

In the order a run meets them: :mod:`~ttlqg.realtime.schedules` (the disturbance),
:mod:`~ttlqg.realtime.experiment` (the runner: processes, priority, the ready barrier),
:mod:`~ttlqg.realtime.loop` (the frames, in Python: the reference) and
:mod:`~ttlqg.realtime.compiled` (the same frames compiled, where the controller and the
bench allow), :mod:`~ttlqg.realtime.telemetry` (what every frame recorded, every drop's
cause), :mod:`~ttlqg.realtime.delay` (the delay measured from it).

Depends on the core and on :mod:`ttlqg.optics`; nothing below depends on it.
"""

from __future__ import annotations

from .._priority import DEFAULT_PRIORITY, PriorityGrant
from .asynchronous import Asynchronous, measure_compute
from .bench_run import ControllerChoice, run_on_bench
from .clock import SCHEDULING_MODES, wait_until
from .delay import DelayEstimate, StepSequence, estimate_delay, estimate_delay_modes, transport_delays
from .experiment import Experiment
from .schedules import (
    ImpulseTrain,
    NoDisturbance,
    Replay,
    Schedule,
    Sine,
    Step,
    Stochastic,
    Sum,
    WhiteNoise,
    parse_schedule,
)
from .telemetry import CLIPPED, DROP_CRITERIA, DROPPED, NONFINITE, ExperimentResult, Telemetry

__all__ = [
    "Asynchronous",
    "measure_compute",
    "Experiment",
    "ControllerChoice",
    "run_on_bench",
    "DelayEstimate",
    "StepSequence",
    "estimate_delay",
    "estimate_delay_modes",
    "transport_delays",
    "ExperimentResult",
    "Telemetry",
    "Schedule",
    "NoDisturbance",
    "Step",
    "ImpulseTrain",
    "Sine",
    "WhiteNoise",
    "Stochastic",
    "Replay",
    "Sum",
    "parse_schedule",
    "wait_until",
    "SCHEDULING_MODES",
    "DROPPED",
    "CLIPPED",
    "NONFINITE",
    "DROP_CRITERIA",
    "PriorityGrant",
    "DEFAULT_PRIORITY",
]
