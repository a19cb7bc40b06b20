"""ttlqg: optimal (LQG) tip-tilt control for adaptive optics.

Identify a disturbance model, design LQG and integrator controllers with loop delay,
predict and simulate their performance. The timing convention every module follows
is stated in :mod:`ttlqg.models`.
"""

from __future__ import annotations

import sys
import types
from importlib import import_module
from importlib.util import find_spec
from typing import TYPE_CHECKING, Any

from ._version import __version__

if TYPE_CHECKING:  # the same names, eagerly, for type checkers and IDEs
    from .analysis import (
        ClosedLoop,
        best_integrator,
        closed_loop,
        closed_loop_psd,
        predicted_variance,
        prediction_floor,
        rejection_transfer,
        variance_standard_error,
    )
    from .continuous import ContinuousModel, van_loan
    from .controller_file import load_controller, save_controller
    from .controllers import LQG, Controller, ControllerStateSpace, Integrator, OpenLoop
    from .disturbance import Atmosphere, AxisModel, DisturbanceModel, FitQuality, Residual, Vibration
    from .errors import (
        MissingFileError,
        NonFiniteError,
        NotCausalError,
        OutputError,
        ParameterError,
        RiccatiError,
        ShapeError,
        TelemetryFormatError,
        TtlqgError,
        UnstableClosedLoopError,
    )
    from .identification import (
        ADEQUACY_LIMIT,
        IdentificationResult,
        IdentifyOptions,
        InnovationFilter,
        axis_innovation_filter,
        identify,
        prediction_errors,
        refine_axis,
    )
    from .innovations_model import InnovationsForm, innovations_form
    from .markov_delay import (
        JumpPlant,
        MarkovDelay,
        ModeDependentLQG,
        compare_markov_delay,
        jump_variance,
        mode_independent_lqg,
        replay_markov_delay,
        simulate_markov_delay,
        solve_coupled_riccati,
    )
    from .models import (
        StateSpace,
        ar_component,
        block_diagonal,
        disturbance_model,
        parallel,
        vibration_coefficients,
        vibration_component,
    )
    from .multirate import MultiRateLaw, multirate_lqg, multirate_standard_error, multirate_variance
    from .prediction import (
        ARPredictor,
        decoupling_rotation,
        fit_ar_predictor,
        fit_ridge_predictor,
        heldout_prediction_floor,
    )
    from .predictive import AdaptivePredictive, Predictive
    from .realtime.asynchronous import Asynchronous
    from .riccati import DARE_METHODS, DareSolution, dare_residual, solve_dare, solve_filter_dare
    from .simulate import SimulationResult, integrator_replay_variance, replay, simulate, simulate_timed
    from .spectra import (
        ar_psd,
        empirical_rejection_transfer,
        frequency_response,
        statespace_psd,
        vibration_psd,
        welch_psd,
        welch_window_length,
    )
    from .telemetry.pol import pseudo_open_loop
    from .telemetry.readers import read_telemetry, read_telemetry_and_rate
    from .timing import FrameTiming, TimedPlant, TimingAwareLQG, timed_variance
    from .tuning.closed_loop_design import TuningEvent, design_from_closed_loop
    from .tuning.evaluation import replay_experiment, tune_controllers
    from .tuning.self_tuning import SelfTuning

# Names resolve on first use (PEP 562), so `ttlqg --help` and argument errors need not
# import scipy and matplotlib: each name below loads its module when asked for.
_LAZY: dict[str, str] = {
    "ClosedLoop": "analysis",
    "best_integrator": "analysis",
    "closed_loop": "analysis",
    "closed_loop_psd": "analysis",
    "predicted_variance": "analysis",
    "prediction_floor": "analysis",
    "rejection_transfer": "analysis",
    "variance_standard_error": "analysis",
    "Controller": "controllers",
    "ControllerStateSpace": "controllers",
    "Integrator": "controllers",
    "LQG": "controllers",
    "OpenLoop": "controllers",
    "ContinuousModel": "continuous",
    "FrameTiming": "timing",
    "TimedPlant": "timing",
    "TimingAwareLQG": "timing",
    "simulate_timed": "simulate",
    "timed_variance": "timing",
    "van_loan": "continuous",
    "JumpPlant": "markov_delay",
    "MarkovDelay": "markov_delay",
    "ModeDependentLQG": "markov_delay",
    "compare_markov_delay": "markov_delay",
    "jump_variance": "markov_delay",
    "mode_independent_lqg": "markov_delay",
    "simulate_markov_delay": "markov_delay",
    "replay_markov_delay": "markov_delay",
    "MultiRateLaw": "multirate",
    "multirate_lqg": "multirate",
    "multirate_variance": "multirate",
    "multirate_standard_error": "multirate",
    "Asynchronous": "realtime.asynchronous",
    "solve_coupled_riccati": "markov_delay",
    "Atmosphere": "disturbance",
    "AxisModel": "disturbance",
    "DisturbanceModel": "disturbance",
    "FitQuality": "disturbance",
    "Vibration": "disturbance",
    "Residual": "disturbance",
    "InnovationsForm": "innovations_model",
    "innovations_form": "innovations_model",
    "NonFiniteError": "errors",
    "MissingFileError": "errors",
    "NotCausalError": "errors",
    "OutputError": "errors",
    "ParameterError": "errors",
    "RiccatiError": "errors",
    "ShapeError": "errors",
    "TelemetryFormatError": "errors",
    "TtlqgError": "errors",
    "UnstableClosedLoopError": "errors",
    "ADEQUACY_LIMIT": "identification",
    "IdentificationResult": "identification",
    "IdentifyOptions": "identification",
    "identify": "identification",
    "read_telemetry": "telemetry.readers",
    "read_telemetry_and_rate": "telemetry.readers",
    "StateSpace": "models",
    "ar_component": "models",
    "block_diagonal": "models",
    "disturbance_model": "models",
    "parallel": "models",
    "vibration_coefficients": "models",
    "vibration_component": "models",
    "pseudo_open_loop": "telemetry.pol",
    "ARPredictor": "prediction",
    "decoupling_rotation": "prediction",
    "fit_ridge_predictor": "prediction",
    "Predictive": "predictive",
    "AdaptivePredictive": "predictive",
    "SelfTuning": "tuning.self_tuning",
    "TuningEvent": "tuning.closed_loop_design",
    "design_from_closed_loop": "tuning.closed_loop_design",
    "tune_controllers": "tuning.evaluation",
    "replay_experiment": "tuning.evaluation",
    "save_controller": "controller_file",
    "load_controller": "controller_file",
    "fit_ar_predictor": "prediction",
    "heldout_prediction_floor": "prediction",
    "InnovationFilter": "identification",
    "axis_innovation_filter": "identification",
    "prediction_errors": "identification",
    "refine_axis": "identification",
    "DARE_METHODS": "riccati",
    "DareSolution": "riccati",
    "dare_residual": "riccati",
    "solve_dare": "riccati",
    "solve_filter_dare": "riccati",
    "SimulationResult": "simulate",
    "integrator_replay_variance": "simulate",
    "replay": "simulate",
    "simulate": "simulate",
    "ar_psd": "spectra",
    "empirical_rejection_transfer": "spectra",
    "frequency_response": "spectra",
    "statespace_psd": "spectra",
    "vibration_psd": "spectra",
    "welch_psd": "spectra",
    "welch_window_length": "spectra",
}


class _Package(types.ModuleType):
    """The package's module type: a submodule never takes the name of the function it holds.

    ``ttlqg.simulate`` is a function that lives in a module of the same name. Importing
    such a module binds it as an attribute of the package, which would hide the function
    once the lazy lookup below had returned it; this keeps the function, as the eager
    imports did.
    """

    def __setattr__(self, name: str, value: Any) -> None:
        if isinstance(value, types.ModuleType) and _LAZY.get(name) == name:
            return
        super().__setattr__(name, value)


sys.modules[__name__].__class__ = _Package


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        # A submodule (tt.optics, tt.telemetry): as after `import ttlqg.optics`, which the eager
        # package imported as a side effect.
        if not name.startswith("_") and find_spec(f"{__name__}.{name}") is not None:
            return import_module(f".{name}", __name__)
        raise AttributeError(f"module 'ttlqg' has no attribute {name!r}")
    value = getattr(import_module(f".{module}", __name__), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


__all__ = [
    "__version__",
    # models
    "StateSpace",
    "ar_component",
    "vibration_component",
    "vibration_coefficients",
    "parallel",
    "block_diagonal",
    "disturbance_model",
    # Riccati
    "solve_dare",
    "solve_filter_dare",
    "dare_residual",
    "DareSolution",
    "DARE_METHODS",
    # controllers
    "Controller",
    "ControllerStateSpace",
    "OpenLoop",
    "Integrator",
    "LQG",
    # simulation and analysis
    "simulate",
    "replay",
    "integrator_replay_variance",
    "SimulationResult",
    "ClosedLoop",
    "closed_loop",
    "predicted_variance",
    "variance_standard_error",
    "closed_loop_psd",
    "rejection_transfer",
    "prediction_floor",
    "best_integrator",
    # spectra
    "welch_psd",
    "welch_window_length",
    "ar_psd",
    "vibration_psd",
    "statespace_psd",
    "frequency_response",
    "empirical_rejection_transfer",
    # identification and telemetry
    "identify",
    "IdentificationResult",
    "IdentifyOptions",
    "ADEQUACY_LIMIT",
    "refine_axis",
    "prediction_errors",
    "axis_innovation_filter",
    "InnovationFilter",
    "ARPredictor",
    "fit_ar_predictor",
    "heldout_prediction_floor",
    "decoupling_rotation",
    "fit_ridge_predictor",
    "Predictive",
    "AdaptivePredictive",
    "SelfTuning",
    "TuningEvent",
    "design_from_closed_loop",
    "tune_controllers",
    "replay_experiment",
    "save_controller",
    "load_controller",
    "DisturbanceModel",
    "ContinuousModel",
    "van_loan",
    "FrameTiming",
    "TimedPlant",
    "TimingAwareLQG",
    "simulate_timed",
    "timed_variance",
    # a delay that jumps
    "MarkovDelay",
    "JumpPlant",
    "ModeDependentLQG",
    "mode_independent_lqg",
    "jump_variance",
    "simulate_markov_delay",
    "replay_markov_delay",
    "compare_markov_delay",
    "solve_coupled_riccati",
    # a control law slower than a frame
    "MultiRateLaw",
    "multirate_lqg",
    "multirate_variance",
    "multirate_standard_error",
    "Asynchronous",
    "AxisModel",
    "Atmosphere",
    "Vibration",
    "Residual",
    "InnovationsForm",
    "innovations_form",
    "FitQuality",
    "read_telemetry",
    "read_telemetry_and_rate",
    "pseudo_open_loop",
    # errors
    "TtlqgError",
    "ShapeError",
    "NonFiniteError",
    "ParameterError",
    "NotCausalError",
    "MissingFileError",
    "OutputError",
    "UnstableClosedLoopError",
    "RiccatiError",
    "TelemetryFormatError",
]
