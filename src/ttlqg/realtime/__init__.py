"""Real-time experiments on the FAST bench: schedules, the runner, telemetry, the measured delay.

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
