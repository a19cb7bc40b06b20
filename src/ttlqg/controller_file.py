"""Controllers as versioned JSON files: what ``ttlqg tune`` writes and ``ttlqg run``/``replay`` read back.

Schema ``ttlqg.controller``, version 1::

    {"schema": "ttlqg.controller", "version": 1, "kind": "integrator" | "lqg" | "predictive" | ...,
     "delay": 1,                      # frames the controller was designed for
     "fs": 1000.0,                    # Hz
     "parameters": {...},             # per kind, below
     "scores": {...},                 # optional: what tune measured (free-form)
     "software_version": "0.1.0"}

- ``integrator``: ``{"gain": [g_tip, g_tilt], "leak": 1.0}``
- ``lqg``: ``{"model": <a ttlqg.disturbance_model document>}``; the LQG is designed on
  ``model.to_statespace(delay)`` when read.
- ``predictive``: ``{"coefficients": [[...]], "mean": [...], "order": p}``
- ``adaptive-predictive``: the same, with ``training_variance``, ``forgetting`` and
  ``initial_gain``
- ``openloop``: ``{"n_inputs": 2}``
- ``markov-lqg``: ``{"model": <disturbance model>, "chain": <a ttlqg.markov_delay document>}``;
  the mode-dependent LQG for a delay that jumps, designed when read (``delay`` is the
  chain's shortest whole delay, for information)

Each kind's class writes and reads its own ``parameters`` (``parameters()`` and
``from_parameters``: the registry of :mod:`ttlqg.controllers`); this module writes the
header around them and checks it (:func:`ttlqg.persistence.check_header`).

Files are written atomically (:mod:`ttlqg.outputs`) and read strictly: an unknown kind,
version or field is an error naming it.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np

from . import _validation as check
from . import markov_delay, predictive  # noqa: F401  (their kinds register on import: the registry is complete here)
from .controllers import LQG, controller_class, controller_kinds, kind_of
from .errors import ParameterError, TtlqgError
from .outputs import write_text
from .persistence import DuplicateKeyError, check_header, header, loads

__all__ = [
    "save_controller",
    "load_controller",
    "controller_document",
    "controller_from_document",
    "controller_kinds",
    "check_controller_file",
    "CONTROLLER_SCHEMA",
]

CONTROLLER_SCHEMA = "ttlqg.controller"
VERSION = 1
READS = (1,)
_FIELDS = frozenset({"schema", "version", "kind", "delay", "fs", "parameters", "scores", "software_version"})


def controller_document(
    controller: Any, *, delay: int, fs: float, model: Any = None, scores: dict[str, Any] | None = None
) -> dict[str, Any]:
    """The JSON document of a controller (module docstring).

    Parameters
    ----------
    controller : Controller
        A controller of a registered kind (:func:`controller_kinds`); its class writes
        its own ``parameters``.
    delay : int
        Frames of loop delay it is for.
    fs : float
        Sampling frequency in Hz.
    model : DisturbanceModel, optional
        For an LQG built from a plant alone: the model it was designed on (an LQG built
        by :meth:`ttlqg.LQG.from_model`, or by a workflow, keeps its own).
    scores : dict, optional
        What was measured of it, kept as it is.

    Returns
    -------
    dict
    """
    kind = kind_of(controller)
    if kind == LQG.KIND and controller.model is None and model is not None:
        controller = copy.copy(controller)
        controller.model = model
    return {
        **header(CONTROLLER_SCHEMA, VERSION),
        "kind": kind,
        "delay": int(delay),
        "fs": float(fs),
        "parameters": controller.parameters(),
        "scores": scores or {},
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
        document = loads(path.read_text(encoding="utf-8"))
    except DuplicateKeyError as error:
        raise ParameterError(f"{path}: {error}") from error
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ParameterError(f"{path}: not a valid controller JSON file ({error})") from error
    try:
        return controller_from_document(document), document
    except ParameterError as error:
        raise ParameterError(f"{path}: {error}") from error


def controller_from_document(document: Any) -> Any:
    """The controller a :func:`controller_document` describes, ready to step.

    Parameters
    ----------
    document : dict
        A controller file's content.

    Raises
    ------
    ParameterError
        Not a controller document, another version, an unknown kind or field, a wrong value.
    """
    check_header(document, CONTROLLER_SCHEMA, READS, "controller file")
    unknown = sorted(set(document) - _FIELDS)
    if unknown:
        raise ParameterError(f"unknown field(s) {unknown}")
    cls = controller_class(document.get("kind"))
    try:
        delay = check.frame_count(document.get("delay"), "delay", minimum=1)
        fs = check.positive(document.get("fs"), "fs")
        return cls.from_parameters(document.get("parameters"), delay=delay, fs=fs)
    except ParameterError:
        raise
    except TtlqgError as error:
        raise ParameterError(str(error)) from error


def check_controller_file(document: dict[str, Any], *, fs: float | None, delay: float | None, source: str) -> None:
    """Refuse a controller file made for another frame rate or (when one is asked for) another delay.

    With :func:`ttlqg.analysis.check_controller` (axes, stability), the check every command
    that closes a loop with a file's controller makes (``ttlqg replay --controller-file``,
    ``ttlqg run --controller-file``), before any work.

    Parameters
    ----------
    document : dict
        The file's content (:func:`load_controller`'s second value).
    fs : float or None
        The data's or the bench's frame rate in Hz; None when not known yet (checked later).
    delay : float or None
        The loop delay asked for (frames); None when none was asked for (the file's is used).
    source : str
        The file's name, for the message.

    Raises
    ------
    ParameterError
        Naming the file, what it is for and what it was asked to do.
    """
    if fs is not None and not np.isclose(float(document["fs"]), float(fs)):
        raise ParameterError(
            f"{source} is for {float(document['fs']):g} Hz, the loop runs at {float(fs):g} Hz: a controller's "
            "gains are per frame; tune one at this rate"
        )
    if delay is not None and not np.isclose(float(document["delay"]), float(delay)):
        raise ParameterError(
            f"{source} is for a delay of {document['delay']} frames, not {delay:g}: tune one for this delay "
            "(or leave the delay out to use the file's)"
        )
