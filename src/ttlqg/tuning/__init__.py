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
- :mod:`.delay_modes`: tuning for a delay that jumps between modes
  (:func:`tune_for_delay_modes`, ``ttlqg tune --delay-model``).
- :mod:`.figures`: the self-tuning figure.
"""

from typing import TYPE_CHECKING

from .._lazy import lazy_names

if TYPE_CHECKING:  # the same names, eagerly, for type checkers and IDEs
    from .closed_loop_design import TuningDesign, TuningEvent, design_from_closed_loop
    from .delay_modes import DelayModesTuning, tune_for_delay_modes
    from .evaluation import ReplayResult, TuneResult, replay_experiment, tune_controllers
    from .self_tuning import SelfTuning
    from .sweep import SweepCell, SweepResult, plan_sweep, run_sweep

# Names resolve on first use (PEP 562): the real-time processes import .self_tuning and
# must not load the identification (scipy.optimize) that .evaluation needs when they start.
_LAZY = {
    "TuningDesign": "closed_loop_design",
    "TuningEvent": "closed_loop_design",
    "design_from_closed_loop": "closed_loop_design",
    "ReplayResult": "evaluation",
    "TuneResult": "evaluation",
    "replay_experiment": "evaluation",
    "tune_controllers": "evaluation",
    "SelfTuning": "self_tuning",
    "DelayModesTuning": "delay_modes",
    "tune_for_delay_modes": "delay_modes",
    "SweepCell": "sweep",
    "SweepResult": "sweep",
    "plan_sweep": "sweep",
    "run_sweep": "sweep",
}


__getattr__, __dir__ = lazy_names(__name__, _LAZY)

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
    "DelayModesTuning",
    "tune_for_delay_modes",
]
