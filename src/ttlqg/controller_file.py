"""Controllers as versioned JSON files: what ``ttlqg tune`` writes and ``ttlqg run``/``replay`` read back.

Schema ``ttlqg.controller``, version 1::

    {"schema": "ttlqg.controller", "version": 1, "kind": "integrator" | "lqg" | "predictive",
     "delay": 1,                      # frames the controller was designed for
     "fs": 1000.0,                    # Hz
     "parameters": {...},             # per kind, below
     "scores": {...},                 # optional: what tune measured (free-form)
     "software_version": "0.1.0"}

- ``integrator``: ``{"gain": [g_tip, g_tilt], "leak": 1.0}``
- ``lqg``: ``{"model": <a ttlqg.disturbance_model document>}``; the LQG is designed on
  ``model.to_statespace(delay)`` when read.
- ``predictive``: ``{"coefficients": [[...]], "mean": [...], "order": p}``

Files are written atomically (:mod:`ttlqg.outputs`) and read strictly: an unknown kind,
version or field is an error naming it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ParameterError, TtlqgError
from .outputs import write_text

__all__ = [
    "save_controller",
    "load_controller",
    "controller_document",
    "controller_from_document",
    "CONTROLLER_SCHEMA",
]

CONTROLLER_SCHEMA = "ttlqg.controller"
VERSION = 1
KINDS = ("integrator", "lqg", "predictive")


def controller_document(
    controller: Any, *, delay: int, fs: float, model: Any = None, scores: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The JSON document of a controller (module docstring).

    Parameters
    ----------
    controller : Integrator, LQG or Predictive
        The controller.
    delay : int
        Frames of loop delay it is for.
    fs : float
        Sampling frequency in Hz.
    model : DisturbanceModel, optional
        For an LQG: the model it was designed on (required).
    scores : dict, optional
        What was measured of it, kept as it is.

    Returns
    -------
    dict
    """
    from ._version import __version__
    from .controllers import LQG, Integrator
    from .predictive import Predictive

    if isinstance(controller, Integrator):
        kind, parameters = "integrator", {"gain": controller.gain.tolist(), "leak": controller.leak}
    elif isinstance(controller, LQG):
        if model is None:
            raise ParameterError("model must be given to save an LQG (the file holds the model, not the gains)")
        kind, parameters = "lqg", {"model": model.to_dict()}
    elif isinstance(controller, Predictive):
        p = controller.predictor
        if p.fraction:
            raise ParameterError(
                f"a controller file holds a whole-frame delay; this predictive controller is for "
                f"{p.delay + p.fraction:g} frames"
            )
        kind = "predictive"
        parameters = {"coefficients": np.asarray(p.coefficients).tolist(), "mean": p.mean.tolist(), "order": p.order}
    else:
        raise ParameterError(f"controller must be an Integrator, LQG or Predictive, got {type(controller).__name__}")
    return {
        "schema": CONTROLLER_SCHEMA,
        "version": VERSION,
        "kind": kind,
        "delay": int(delay),
        "fs": float(fs),
        "parameters": parameters,
        "scores": scores or {},
        "software_version": __version__,
    }


def save_controller(path: str | Path, controller: Any, **options: Any) -> Path:
    """Write a controller to ``path`` atomically (:func:`controller_document`).

    Parameters
    ----------
    path : str or Path
        The JSON file.
    controller : Integrator, LQG or Predictive
        The controller.
    **options
        ``delay``, ``fs``, ``model``, ``scores``: as for :func:`controller_document`.

    Returns
    -------
    Path
    """
    document = controller_document(controller, **options)
    path = Path(path)
    write_text(path, json.dumps(document, indent=1) + "\n")
    return path


def load_controller(path: str | Path) -> tuple[Any, dict[str, Any]]:
    """Read a controller file; the controller, ready to step, and its document.

    Parameters
    ----------
    path : str or Path
        A file written by :func:`save_controller` (or ``ttlqg tune``).

    Returns
    -------
    controller : Controller
        Built from the file (an LQG is designed on the file's model and delay).
    document : dict
        The file's content.

    Raises
    ------
    ParameterError
        Not a controller file, another version, an unknown kind or field, a wrong value.
    """
    path = Path(path)
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ParameterError(f"{path}: not a valid controller JSON file ({error})") from error
    try:
        return controller_from_document(document), document
    except ParameterError as error:
        raise ParameterError(f"{path}: {error}") from error


def controller_from_document(document: Any) -> Any:
    """The controller a :func:`controller_document` describes, ready to step.

    Raises
    ------
    ParameterError
        Not a controller document, another version, an unknown kind or field, a wrong value.
    """
    from . import _validation as check
    from .controllers import LQG, Integrator
    from .disturbance import DisturbanceModel
    from .prediction import ARPredictor
    from .predictive import Predictive

    if not isinstance(document, dict) or document.get("schema") != CONTROLLER_SCHEMA:
        raise ParameterError(f"not a ttlqg controller file (schema must be {CONTROLLER_SCHEMA!r})")
    version = document.get("version")
    if type(version) is not int or version != VERSION:
        raise ParameterError(f"version must be the integer {VERSION}, got {version!r}")
    known = {"schema", "version", "kind", "delay", "fs", "parameters", "scores", "software_version"}
    unknown = sorted(set(document) - known)
    if unknown:
        raise ParameterError(f"unknown field(s) {unknown}")
    kind = document.get("kind")
    if kind not in KINDS:
        raise ParameterError(f"kind must be one of {KINDS}, got {kind!r}")
    try:
        delay = check.frame_count(document.get("delay"), "delay", minimum=1)
        fs = check.positive(document.get("fs"), "fs")
        parameters = document["parameters"]
        if not isinstance(parameters, dict):
            raise ParameterError("parameters must be an object")
        if kind == "integrator":
            controller: Any = Integrator(parameters["gain"], parameters.get("leak", 1.0))
        elif kind == "lqg":
            model = DisturbanceModel.from_dict(parameters["model"])
            if not np.isclose(model.fs, fs):
                raise ParameterError(f"the model's fs {model.fs:g} Hz differs from the file's {fs:g} Hz")
            controller = LQG(model.to_statespace(delay=delay))
        else:
            coefficients = check.as_finite(parameters["coefficients"], "coefficients")
            mean = check.as_finite(parameters["mean"], "mean").reshape(-1)
            order = check.count(parameters["order"], "order", minimum=1)
            controller = Predictive(ARPredictor(coefficients, mean, order, delay, np.zeros(mean.size)))
    except KeyError as error:
        raise ParameterError(f"{kind} parameters lack {error}") from error
    except ParameterError:
        raise
    except TtlqgError as error:
        raise ParameterError(str(error)) from error
    return controller
