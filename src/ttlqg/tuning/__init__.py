"""Everything that identifies a model and then judges or chooses controllers with it.

The layer above identification and below the real-time runner:

- :mod:`.evaluation`: replay open loop, an integrator, LQG and the predictive controller on
  held-back telemetry against the d-step floor (:func:`replay_experiment`), and choose
  among them (:func:`tune_controllers`).
- :mod:`.sweep` and :mod:`.sweep_report`: a grid of replays over files, delays and
  options, on Dask, with its table and report.
- :mod:`.closed_loop_design`: a design from closed-loop telemetry (the pseudo-open loop,
  identification, the switch rule).
- :mod:`.self_tuning`: :class:`SelfTuning`, a controller that re-designs itself from its
  own closed loop in a worker process.
- :mod:`.figures`: the self-tuning figure.
"""

from .closed_loop_design import TuningDesign, TuningEvent, design_from_closed_loop
from .evaluation import ReplayResult, TuneResult, replay_experiment, tune_controllers
from .self_tuning import SelfTuning
from .sweep import SweepCell, SweepResult, plan_sweep, run_sweep

__all__ = [
    "replay_experiment",
    "ReplayResult",
    "tune_controllers",
    "TuneResult",
    "plan_sweep",
    "run_sweep",
    "SweepCell",
    "SweepResult",
    "design_from_closed_loop",
    "TuningDesign",
    "TuningEvent",
    "SelfTuning",
]
