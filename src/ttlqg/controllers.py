r"""Controllers: functions from the measurement ``y_k`` to the command ``u_k``.

Every controller follows the timing convention of :mod:`ttlqg.models`: at frame ``k``
it receives :math:`y_k` and returns the absolute corrector position :math:`u_k`, in the
measurement's units. A controller holds its own state and nothing else.

Each controller is also a linear system, exposed by :meth:`state_space` as

.. math::

    \xi_{k+1} = A_c \xi_k + B_c y_k, \qquad u_k = C_c \xi_k + D_c y_k,

which is what :mod:`ttlqg.analysis` closes around a plant.

``step`` writes into preallocated buffers and returns a read-only view of one of
them, valid until the next call: copy it if you keep it longer.

``predict()`` (every controller here has it; the protocol leaves it optional) tells
a controller that a frame went by without a measurement and returns the command for
it: a real-time loop that drops a frame calls it, so the controller stays on the frame
grid and the mirror gets the best command it can have without that frame.

**Kinds.** Each concrete controller class is one *kind* (``"integrator"``, ``"lqg"``, ...),
registered by :func:`register_controller`: the class says how it is designed from what
a workflow has (:class:`DesignInputs`: a model, gains, a training series), how it is
written to a controller file and read back (``parameters``/``from_parameters``), and
which workflows use it (replayed and swept, a candidate of ``tune``, buildable without
training data). ``ttlqg replay``, ``tune``, ``sweep``, ``run`` and the controller files
all read the registry (:func:`controller_kinds`), so a new kind is one class.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol, TypeVar, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from . import _validation as check
from .disturbance import DisturbanceModel
from .errors import ParameterError, ShapeError
from .models import StateSpace
from .riccati import DareSolution, solve_dare, solve_filter_dare

__all__ = [
    "LQG",
    "Controller",
    "ControllerStateSpace",
    "Integrator",
    "OpenLoop",
    "DesignInputs",
    "register_controller",
    "controller_kinds",
    "controller_class",
    "kind_of",
    "check_parameters",
]

K = TypeVar("K", bound=type)


@dataclass(frozen=True)
class ControllerStateSpace:
    """The linear realisation ``(Ac, Bc, Cc, Dc)`` of a controller (module docstring)."""

    Ac: NDArray
    Bc: NDArray
    Cc: NDArray
    Dc: NDArray


@runtime_checkable
class Controller(Protocol):
    """What every controller provides."""

    name: str

    @property
    def n_inputs(self) -> int:
        """Number of commands ``u_k`` the controller returns."""

    @property
    def n_measurements(self) -> int:
        """Length of the measurement ``y_k`` the controller expects."""

    def reset(self) -> None:
        """Forget all past measurements and commands."""

    def step(self, y: NDArray) -> NDArray:
        """Return the command ``u_k`` for the measurement ``y_k``."""

    def __call__(self, y: NDArray) -> NDArray:
        """Same as :meth:`step`."""

    def state_space(self) -> ControllerStateSpace:
        """The controller as a linear system."""


@dataclass(frozen=True)
class DesignInputs:
    """What a controller of any kind can be designed from; each workflow fills in what it has.

    Attributes
    ----------
    n_axes : int
        Number of measured (and corrected) axes.
    delay : float
        Loop delay in frames (whole for the file-able kinds; an LQG on a given plant uses
        the plant's own).
    fs : float, optional
        Sampling frequency in Hz.
    model : DisturbanceModel, optional
        The identified disturbance model (an LQG is designed on it).
    plant : StateSpace, optional
        ``model.to_statespace(delay)`` when the workflow has built it already (one build
        serves every controller and the predicted variances).
    gain : float or array_like, optional
        Integrator gain, one or one per axis (the tuned gains of a replay).
    leak : float
        Integrator leak. Default 1.
    training : ndarray, shape (n_samples, n_axes), optional
        An open-loop (or pseudo-open-loop) series, as the loop will see it, for the kinds
        that learn from data (:attr:`TRAINED` kinds).
    delay_chain : MarkovDelay, optional
        The loop's delay modes and their chain, for the kinds designed for a delay that
        jumps (:class:`ttlqg.ModeDependentLQG`).
    """

    n_axes: int
    delay: float
    fs: float | None = None
    model: DisturbanceModel | None = None
    plant: StateSpace | None = None
    gain: float | ArrayLike | None = None
    leak: float = 1.0
    training: NDArray | None = None
    delay_chain: Any = None

    def require(self, field: str, kind: str) -> Any:
        """The value of ``field``, or a :class:`ParameterError` saying that ``kind`` needs it."""
        value = getattr(self, field)
        if value is None:
            needs = {
                "model": "a disturbance model (a model file from `ttlqg identify`, or DisturbanceModel.load)",
                "gain": "a gain",
                "training": "an open-loop training series (or a controller file from `ttlqg tune`)",
                "delay_chain": "the loop's delay modes (a file from `ttlqg delay-modes`, or MarkovDelay.load)",
            }
            raise ParameterError(f"the {kind} controller needs {needs.get(field, field)}")
        return value


_KINDS: dict[str, type] = {}


def register_controller(cls: K) -> K:
    """Class decorator: make ``cls`` a controller kind, under its ``KIND``.

    The class sets ``KIND`` (its name in files and on the command line), the flags
    ``REPLAYED`` (a row of every replay and sweep), ``TUNED`` (a candidate of
    :func:`ttlqg.tune_controllers`) and ``TRAINED`` (its design needs a training
    series, so it cannot be built by name on the bench), and defines
    ``design(inputs: DesignInputs)`` (a class method), ``parameters()`` (its controller
    file's ``parameters``, JSON-ready) and ``from_parameters(parameters, *, delay, fs)``.

    Raises
    ------
    ParameterError
        No ``KIND``, a kind taken by another class, or a missing method.
    """
    kind = getattr(cls, "KIND", None)
    if not isinstance(kind, str) or not kind:
        raise ParameterError(f"{cls.__name__} must set KIND (a non-empty str) to be registered")
    if kind in _KINDS and _KINDS[kind].__qualname__ != cls.__qualname__:
        raise ParameterError(f"controller kind {kind!r} is taken by {_KINDS[kind].__name__}")
    for method in ("design", "parameters", "from_parameters"):
        if not callable(getattr(cls, method, None)):
            raise ParameterError(f"{cls.__name__} must define {method}() to be a controller kind")
    _KINDS[kind] = cls
    return cls


def controller_kinds(
    *, replayed: bool | None = None, tuned: bool | None = None, trained: bool | None = None
) -> tuple[str, ...]:
    """The registered kinds, in registration order, optionally only those with the given flags.

    The kinds of :mod:`ttlqg.predictive` join when that module is imported (as
    :mod:`ttlqg.controller_file` does): ask there for the complete list.

    Parameters
    ----------
    replayed : bool, optional
        Only the kinds replayed (or, False, not replayed) by every replay and sweep.
    tuned : bool, optional
        Only the candidates (or not) of :func:`ttlqg.tune_controllers`.
    trained : bool, optional
        Only the kinds whose design needs (or does not need) a training series.
    """
    wanted = {"REPLAYED": replayed, "TUNED": tuned, "TRAINED": trained}
    return tuple(
        kind
        for kind, cls in _KINDS.items()
        if all(flag is None or bool(getattr(cls, name)) == flag for name, flag in wanted.items())
    )


def controller_class(kind: str) -> type:
    """The class registered as ``kind``.

    Parameters
    ----------
    kind : str
        A registered kind.

    Raises
    ------
    ParameterError
        An unknown kind (the known ones are listed).
    """
    if kind not in _KINDS:
        raise ParameterError(f"kind must be one of {list(_KINDS)}, got {kind!r:.60}")
    return _KINDS[kind]


def kind_of(controller: object) -> str:
    """The registered kind of ``controller`` (its exact class: a subclass is a kind of its own).

    Parameters
    ----------
    controller : object
        A controller.

    Raises
    ------
    ParameterError
        A controller whose class is not a registered kind.
    """
    for kind, cls in _KINDS.items():
        if type(controller) is cls:
            return kind
    raise ParameterError(
        f"controller must be one of the registered kinds {[c.__name__ for c in _KINDS.values()]}, "
        f"got {type(controller).__name__}"
    )


def check_parameters(parameters: Any, kind: str, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> None:
    """Refuse a kind's ``parameters`` that is not an object, lacks a field or has an unknown one.

    Parameters
    ----------
    parameters : object
        A controller file's ``parameters``.
    kind : str
        The kind, for the messages.
    required : tuple of str
        Fields it must have.
    optional : tuple of str, optional
        Fields it may have.
    """
    if not isinstance(parameters, Mapping):
        raise ParameterError("parameters must be an object")
    missing = [name for name in required if name not in parameters]
    if missing:
        raise ParameterError(f"{kind} parameters lack {missing}")
    unknown = sorted(set(parameters) - set(required) - set(optional))
    if unknown:
        raise ParameterError(f"unknown field(s) {unknown} in the {kind} parameters")


class _Sized:
    """Sizes shared by the concrete controllers: ``_m`` commands from ``_p`` measurements."""

    _m: int
    _p: int

    def _wrong_measurement(self, y: object, error: ValueError) -> ShapeError:
        """The error for a measurement ``step`` could not take (raised from numpy's own, which names no argument)."""
        return ShapeError(
            f"y must be a measurement of shape ({self._p},) for {getattr(self, 'name', type(self).__name__)!r}, "
            f"got shape {np.shape(y)} ({error})"
        )

    @property
    def n_inputs(self) -> int:
        """Number of commands."""
        return self._m

    @property
    def n_measurements(self) -> int:
        """Length of the measurement vector."""
        return self._p


@register_controller
class OpenLoop(_Sized):
    """No correction: ``u_k = 0``.

    Parameters
    ----------
    n_inputs : int, optional
        Number of commands (and measurements). Default 2 (tip and tilt).
    """

    KIND: ClassVar[str] = "openloop"
    REPLAYED: ClassVar[bool] = True
    TUNED: ClassVar[bool] = False
    TRAINED: ClassVar[bool] = False

    @classmethod
    def design(cls, inputs: DesignInputs) -> OpenLoop:
        """No correction on ``inputs.n_axes`` axes."""
        return cls(inputs.n_axes)

    def parameters(self) -> dict[str, Any]:
        """The controller file's parameters: the number of axes."""
        return {"n_inputs": self._m}

    @classmethod
    def from_parameters(cls, parameters: Mapping[str, Any], *, delay: int, fs: float) -> OpenLoop:
        """Read back :meth:`parameters`."""
        check_parameters(parameters, cls.KIND, (), ("n_inputs",))
        return cls(parameters.get("n_inputs", 2))

    def __init__(self, n_inputs: int = 2):
        self._m = self._p = check.count(n_inputs, "n_inputs", minimum=1)
        self.name = "open loop"
        self._command = check.freeze(np.zeros(self._m))

    def reset(self) -> None:
        """Nothing to forget."""

    def step(self, y: NDArray) -> NDArray:
        """Return zeros, whatever ``y`` is."""
        return self._command

    def predict(self) -> NDArray:
        """A frame without measurement: still zeros."""
        return self._command

    __call__ = step

    def state_space(self) -> ControllerStateSpace:
        """A static zero gain with no state."""
        m = self._m
        return ControllerStateSpace(np.zeros((0, 0)), np.zeros((0, m)), np.zeros((m, 0)), np.zeros((m, m)))

    def __repr__(self) -> str:
        return f"OpenLoop(n_inputs={self._m})"


@register_controller
class Integrator(_Sized):
    r"""Leaky integrator :math:`u_k = \ell\, u_{k-1} - g\, y_k`.

    The leak multiplies the controller's own last command, never the disturbance.

    Parameters
    ----------
    gain : float or array_like, shape (n_inputs,)
        Loop gain ``g`` (dimensionless), one for all axes or one per axis.
    leak : float, optional
        Leak factor ``0 <= leak <= 1``; 1 is a pure integrator. Default 1.
    n_inputs : int, optional
        Number of axes when ``gain`` is a scalar. Default 2 (tip and tilt).
    """

    KIND: ClassVar[str] = "integrator"
    REPLAYED: ClassVar[bool] = True
    TUNED: ClassVar[bool] = True
    TRAINED: ClassVar[bool] = False

    @classmethod
    def design(cls, inputs: DesignInputs) -> Integrator:
        """The integrator of ``inputs.gain`` and ``inputs.leak`` on ``inputs.n_axes`` axes."""
        return cls(inputs.require("gain", cls.KIND), inputs.leak, n_inputs=inputs.n_axes)

    def parameters(self) -> dict[str, Any]:
        """The controller file's parameters: ``gain`` (one per axis) and ``leak``."""
        return {"gain": self.gain.tolist(), "leak": self.leak}

    @classmethod
    def from_parameters(cls, parameters: Mapping[str, Any], *, delay: int, fs: float) -> Integrator:
        """Read back :meth:`parameters`."""
        check_parameters(parameters, cls.KIND, ("gain",), ("leak",))
        return cls(parameters["gain"], parameters.get("leak", 1.0))

    def __init__(self, gain: float | ArrayLike, leak: float = 1.0, *, n_inputs: int | None = None):
        gains = check.as_finite(gain, "gain")
        if gains.ndim > 1:
            raise ShapeError(f"gain must be a scalar or a 1-D array, got shape {gains.shape}")
        if gains.ndim == 1:
            if n_inputs is not None and gains.size != n_inputs:
                raise ShapeError(f"gain must have shape ({n_inputs},) to match n_inputs, got {gains.shape}")
            m = gains.size
        else:
            m = check.count(2 if n_inputs is None else n_inputs, "n_inputs", minimum=1)
        if np.any(gains < 0):
            raise ParameterError(f"gain must be >= 0 (the sign of the correction is built in), got {gains.tolist()}")
        leak = check.real_scalar(leak, "leak")
        if not 0.0 <= leak <= 1.0:
            raise ParameterError(f"leak must be in [0, 1], got {leak!r}")
        self._m = self._p = m
        self.gain = check.freeze(np.broadcast_to(gains, (m,)).copy())
        self.leak = leak
        g = self.gain.tolist()
        gain_text = f"{g[0]:.3g}" if len(set(g)) == 1 else "[" + ", ".join(f"{x:.3g}" for x in g) + "]"
        self.name = f"integrator (g={gain_text}" + (")" if leak == 1.0 else f", leak={leak:.4g})")
        self._u = np.zeros(m)
        self._scaled = np.zeros(m)
        self._command = self._u.view()
        self._command.setflags(write=False)

    def reset(self) -> None:
        """Set the last command to zero."""
        self._u[:] = 0.0

    def __setstate__(self, state: dict) -> None:
        # The returned command is a view of the state: rebuild it, as pickling or copying
        # gives the two arrays apart.
        self.__dict__.update(state)
        self._command = self._u.view()
        self._command.setflags(write=False)

    def step(self, y: NDArray) -> NDArray:
        """Return ``leak * u_{k-1} - gain * y_k`` (no allocation)."""
        try:  # free unless it raises: the check costs nothing on the hot path
            np.multiply(self.gain, y, out=self._scaled)
        except ValueError as error:
            raise self._wrong_measurement(y, error) from error
        self._u *= self.leak
        self._u -= self._scaled
        return self._command

    def predict(self) -> NDArray:
        """A frame without measurement: the last command again (an integrator has no model to predict with)."""
        return self._command

    __call__ = step

    def state_space(self) -> ControllerStateSpace:
        """State ``u_{k-1}``: ``Ac = Cc = leak I``, ``Bc = Dc = -diag(gain)``."""
        leak = self.leak * np.eye(self._m)
        gain = np.diag(self.gain)
        return ControllerStateSpace(leak, -gain, leak.copy(), -gain.copy())

    def __repr__(self) -> str:
        return f"Integrator(gain={self.gain.tolist()}, leak={self.leak})"


@register_controller
class LQG(_Sized):
    r"""Linear-quadratic-Gaussian controller with the measurement as the cost.

    Design (paper, section 2.1 and appendix B, with its sign slips corrected: the
    conventions of :mod:`ttlqg.models`):

    .. math::

        P_o &= \mathrm{dare}(A^T, C^T, W, V), \quad K = P_o C^T (C P_o C^T + V)^{-1},\\
        P_c &= \mathrm{dare}(A, B, C^T C, D^T D, C^T D), \quad
        L = -(D^T D + B^T P_c B)^{-1}(D^T C + B^T P_c A).

    Each step is the current-estimator form: predict
    :math:`\tilde x_k = A \hat x_{k-1} + B u_{k-1}`, update
    :math:`\hat x_k = \tilde x_k + K (y_k - C \tilde x_k - D u_{k-1})`, control
    :math:`u_k = L \hat x_k`. The ``D u_{k-1}`` term matters only for a design model
    with feedthrough (the undelayed disturbance model): the command acting on ``y_k``
    cannot be ``u_k``, which is computed from ``y_k``, so the estimator removes its last
    command, which is what a loop with one frame of delay holds.

    With ``u_{k-1} = L \hat x_{k-1}`` the step fuses into one product

    .. math::

        \begin{bmatrix} \hat x_k \\ u_k \end{bmatrix} =
        \begin{bmatrix} F & K \\ L F & L K \end{bmatrix}
        \begin{bmatrix} \hat x_{k-1} \\ y_k \end{bmatrix}, \qquad
        F = (I - K C)(A + B L) - K D L,

    computed into two preallocated buffers that take turns as input and output.

    :meth:`predict` (a dropped frame, no measurement) is the Kalman time update
    alone, :math:`\hat x_{k+1} = (A + B L) \hat x_k`, with the command
    :math:`u_{k+1} = L \hat x_{k+1}`: one more product, into the same buffers.

    Parameters
    ----------
    plant : StateSpace
        Design model, usually ``disturbance_model(...).with_delay(d)``.
    name : str, optional
        Label used in results. Default ``"LQG"``.
    model : DisturbanceModel, optional
        The disturbance model ``plant`` was built from (:meth:`from_model` keeps it): what a
        controller file holds, since the gains follow from it.
    **dare_options
        Passed to :func:`ttlqg.solve_dare` (``methods``, ``rtol``, ``max_iterations``).

    Attributes
    ----------
    K : ndarray, shape (n, p)
        Kalman (filter) gain.
    L : ndarray, shape (m, n)
        LQR gain.
    observer, regulator : DareSolution
        The verified Riccati solutions behind ``K`` and ``L``.
    model : DisturbanceModel or None
        The model the design came from, where known.
    """

    KIND: ClassVar[str] = "lqg"
    REPLAYED: ClassVar[bool] = True
    TUNED: ClassVar[bool] = True
    TRAINED: ClassVar[bool] = False

    def __init__(
        self, plant: StateSpace, *, name: str = "LQG", model: DisturbanceModel | None = None, **dare_options: object
    ):
        if not isinstance(plant, StateSpace):
            raise ParameterError(f"plant must be a ttlqg.StateSpace, got {type(plant).__name__}")
        A, B, C, D, V = plant.A, plant.B, plant.C, plant.D, plant.V
        self.plant = plant
        self.model = model
        self.name = name
        # Closed-form candidates, verified before any solver runs: an innovations-form model
        # (no measurement noise, ttlqg.innovations_model) has its filter solution in W, and a
        # delayed plant's regulator is deadbeat (_deadbeat_cost). Both fall back to the solvers.
        self.observer: DareSolution = solve_filter_dare(plant, **dare_options)
        self.regulator: DareSolution = solve_dare(
            A, B, C.T @ C, D.T @ D, C.T @ D, candidate=_deadbeat_cost(A, B, C, D), **dare_options
        )
        P = self.observer.P
        innovation = C @ P @ C.T + V
        self.K = check.freeze(np.linalg.lstsq(innovation, C @ P, rcond=None)[0].T)
        self.L = check.freeze(-self.regulator.gain)
        self._build()

    def _build(self) -> None:
        """The fused step's matrices and its two buffers, from the plant and the gains."""
        plant = self.plant
        A, B, C, D = plant.A, plant.B, plant.C, plant.D
        n, p, m = plant.n_states, plant.n_outputs, plant.n_inputs
        F = (np.eye(n) - self.K @ C) @ (A + B @ self.L) - self.K @ D @ self.L
        self._F = check.freeze(F)
        # Square, zero-padded fused matrix acting on [x_hat, y] and producing [x_hat, u] in
        # a buffer of the same layout, so two buffers can take turns as input and output
        # and no copy is needed between steps.
        q = max(m, p)
        fused = np.zeros((n + q, n + q))
        fused[:n, :n] = F
        fused[:n, n : n + p] = self.K
        fused[n : n + m, :n] = self.L @ F
        fused[n : n + m, n : n + p] = self.L @ self.K
        self._fused = check.freeze(fused)
        self._n, self._p, self._m = n, p, m
        self._buffers = (np.zeros(n + q), np.zeros(n + q))
        phases = []
        for index in (0, 1):
            source, target = self._buffers[index], self._buffers[1 - index]
            command = target[n : n + m]
            command.setflags(write=False)
            phases.append((source[n : n + p], source, target, command))
        self._phases = tuple(phases)
        self._phase = 0
        closed = A + B @ self.L
        self._predictor = check.freeze(np.vstack([closed, self.L @ closed]))
        # The estimator of start_from, with the commands given: x_hat_j from
        # [x_hat_{j-1}, u_{j-1}, y_j] (measured) or [x_hat_{j-1}, u_{j-1}] (dropped).
        update = np.eye(n) - self.K @ C
        self._estimator = (
            check.freeze(np.hstack([update @ A, update @ B - self.K @ D, self.K])),
            check.freeze(np.hstack([A, B])),
        )

    @classmethod
    def from_model(cls, model: DisturbanceModel, delay: float, **options: Any) -> LQG:
        """The LQG designed on ``model.to_statespace(delay=delay)``, keeping the model.

        Parameters
        ----------
        model : DisturbanceModel
            The disturbance model.
        delay : float
            Loop delay in frames (whole, or fractional: :meth:`ttlqg.StateSpace.with_delay`).
        **options
            Passed to :class:`LQG` (``name``, the Riccati options).
        """
        return cls(model.to_statespace(delay=delay), model=model, **options)

    @classmethod
    def design(cls, inputs: DesignInputs) -> LQG:
        """The LQG on ``inputs.plant``, or on the model at ``inputs.delay``; the model is kept where given."""
        if inputs.plant is not None:
            return cls(inputs.plant, model=inputs.model)
        return cls.from_model(inputs.require("model", cls.KIND), inputs.delay)

    def parameters(self) -> dict[str, Any]:
        """The controller file's parameters: the model (the gains follow from it and the delay).

        Raises
        ------
        ParameterError
            An LQG built from a plant alone (no model to write): build it with
            :meth:`from_model`, or pass ``model=``.
        """
        if self.model is None:
            raise ParameterError(
                "this LQG was built from a plant alone: a controller file holds the model, not the gains "
                "(build it with LQG.from_model(model, delay), or pass model=)"
            )
        return {"model": self.model.to_dict()}

    @classmethod
    def from_parameters(cls, parameters: Mapping[str, Any], *, delay: int, fs: float) -> LQG:
        """Design the LQG on the file's model at the file's delay; the model must be for ``fs``."""
        check_parameters(parameters, cls.KIND, ("model",))
        model = DisturbanceModel.from_dict(parameters["model"])
        if not np.isclose(model.fs, fs):
            raise ParameterError(f"the model's fs {model.fs:g} Hz differs from the file's {fs:g} Hz")
        return cls.from_model(model, delay)

    def __getstate__(self) -> dict:
        """The design, not its buffers: the step's views into them do not survive pickling or copying."""
        state = {key: self.__dict__[key] for key in ("plant", "model", "name", "observer", "regulator", "K", "L")}
        state["estimate"] = self._phases[self._phase][1].copy()
        return state

    def __setstate__(self, state: dict) -> None:
        estimate = state.pop("estimate")
        state.setdefault("model", None)  # pickled before LQG kept its model
        self.__dict__.update(state)
        self._build()  # no Riccati solve: the gains travel with the design
        self._buffers[0][:] = estimate

    @property
    def state_estimate(self) -> NDArray:
        """Current estimate :math:`\\hat x_k` (a copy)."""
        return self._phases[self._phase][1][: self._n].copy()

    def reset(self) -> None:
        """Set the state estimate and the last command to zero."""
        for buffer in self._buffers:
            buffer[:] = 0.0
        self._phase = 0

    def step(self, y: NDArray) -> NDArray:
        """Return ``u_k`` for ``y_k``: one fused matrix-vector product, no allocation.

        The result is a read-only view into an internal buffer, valid until the next call.
        """
        measurement_slot, source, target, command = self._phases[self._phase]
        try:  # free unless it raises: the check costs nothing on the hot path
            measurement_slot[...] = y
        except ValueError as error:
            raise self._wrong_measurement(y, error) from error
        np.dot(self._fused, source, out=target)
        self._phase ^= 1
        return command

    __call__ = step

    def predict(self) -> NDArray:
        """A dropped frame: the time update alone; return the command for that frame (no allocation)."""
        _, source, target, command = self._phases[self._phase]
        np.dot(self._predictor, source[: self._n], out=target[: self._n + self._m])
        self._phase ^= 1
        return command

    def start_from(self, measurements: ArrayLike, previous_commands: ArrayLike) -> NDArray:
        r"""Take over a running loop: estimate the state from its recent frames, return this frame's command.

        Runs the estimator of the class docstring over the frames with the commands the
        loop really applied (another controller's, for a bumpless switch), from
        :math:`\hat x = 0`: :math:`\tilde x_j = A \hat x_{j-1} + B u_{j-1}`,
        :math:`\hat x_j = \tilde x_j + K (y_j - C \tilde x_j - D u_{j-1})`. The estimate
        forgets its start at the rate of the estimator's poles, :math:`(I - K C) A`
        (:meth:`settling_frames`), so enough frames give the estimate a controller that
        had run all along would hold. The next :meth:`step` goes on from it.

        Parameters
        ----------
        measurements : array_like, shape (n_frames, n_measurements)
            ``y_0 .. y_{M-1}``, the last being this frame's. A row with a NaN is a frame
            without a measurement (a dropped frame): the estimate takes its time update alone.
        previous_commands : array_like, shape (n_frames, n_inputs)
            ``u_{-1} .. u_{M-2}``: row ``j`` is the command issued at the frame before ``y_j``.

        Returns
        -------
        ndarray, shape (n_inputs,)
            :math:`u_{M-1} = L \hat x_{M-1}`, the command for this frame (a read-only view,
            valid until the next call, as from :meth:`step`).
        """
        y = np.asarray(measurements, dtype=float)
        y = y[:, None] if y.ndim == 1 else y
        if y.ndim != 2 or y.shape[0] < 1 or np.isinf(y).any():
            raise ShapeError(f"measurements must be a non-empty (n, {self._p}) array without infinities, got {y.shape}")
        u = check.as_series(previous_commands, "previous_commands", min_length=1)
        if y.shape[1] != self._p or u.shape != (y.shape[0], self._m):
            raise ShapeError(
                f"measurements must have shape (n, {self._p}) and previous_commands (n, {self._m}) with the same n, "
                f"got {y.shape} and {u.shape}"
            )
        n, m = self._n, self._m
        measured, predicted_only = self._estimator
        # One product a frame on [x_hat_{j-1}, u_{j-1}, y_j], in one buffer.
        stacked = np.zeros(n + m + self._p)
        x, previous, measurement = stacked[:n], stacked[n : n + m], stacked[n + m :]
        missing = np.isnan(y).any(axis=1)
        for y_j, u_previous, dropped in zip(y, u, missing, strict=True):
            previous[:] = u_previous
            if dropped:
                x[:] = predicted_only @ stacked[: n + m]
            else:
                measurement[:] = y_j
                x[:] = measured @ stacked
        _, source, _, _ = self._phases[self._phase]
        # The buffer the next step reads holds [x_hat, u]: the layout a step leaves it in.
        source[: self._n] = x
        source[self._n : self._n + self._m] = self.L @ x
        command = source[self._n : self._n + self._m].view()
        command.setflags(write=False)
        return command

    def settling_frames(self, tolerance: float = 1e-6) -> int:
        """Frames for the estimator's start to fade below ``tolerance`` (:meth:`start_from`).

        From the spectral radius :math:`\\rho` of :math:`(I - K C) A`:
        ``ceil(log(tolerance) / log(rho))``, at least 1.
        """
        plant = self.plant
        radius = float(np.max(np.abs(np.linalg.eigvals((np.eye(self._n) - self.K @ plant.C) @ plant.A))))
        if radius <= 0.0:
            return 1
        if radius >= 1.0:
            raise ParameterError(f"the estimator does not converge (spectral radius {radius:.6g})")
        return max(1, int(np.ceil(np.log(tolerance) / np.log(radius))))

    def state_space(self) -> ControllerStateSpace:
        """State :math:`\\hat x_{k-1}`: ``Ac = F``, ``Bc = K``, ``Cc = L F``, ``Dc = L K``."""
        return ControllerStateSpace(self._F.copy(), self.K.copy(), self.L @ self._F, self.L @ self.K)

    def __repr__(self) -> str:
        return f"LQG(name={self.name!r}, plant={self.plant!r})"


def _deadbeat_cost(A: NDArray, B: NDArray, C: NDArray, D: NDArray) -> NDArray | None:
    r"""The regulator's cost matrix when the output can be cancelled from the first frame a command reaches.

    For a strictly proper plant whose commands first reach the output after ``d`` frames
    (:math:`C A^j B = 0` for :math:`j < d - 1`, :math:`C A^{d-1} B` invertible), the outputs
    :math:`y_0 .. y_{d-1}` are set by the state alone and every later one can be made zero,
    so the cost of the state is :math:`P = \sum_{j<d} (C A^j)^T C A^j`. That is the
    regulator DARE's solution when the cancelling law is stable (a whole-frame delay
    always: it commands the disturbance's prediction); :func:`ttlqg.solve_dare` verifies it.
    None when the structure does not hold (feedthrough, a non-square or singular first
    Markov parameter, no command reaching the output within ``n`` frames).
    """
    n, m = B.shape
    if np.any(D) or C.shape[0] != m:
        return None
    row, cost = C.copy(), np.zeros((n, n))
    for _ in range(n):
        cost += row.T @ row
        markov = row @ B
        if np.any(markov):
            if np.linalg.cond(markov) > 1e12:
                return None
            return cost
        row = row @ A
    return None
