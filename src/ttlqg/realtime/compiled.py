"""The compiled loop path: the real-time loop and the controllers' steps in numba, beside their Python reference.

In real time on a shared-memory bench (the simulated bench's process, or a lab's own
camera driver), a run whose controller has a compiled form runs its frames in one
compiled function (:func:`ttlqg.realtime._kernels.run_frames`): the pick-up of the frame
under its seqlock, the measurement (the single matrix), the controller's step, the clip,
the mirror's write, the timestamps and the attribution of every drop, with no Python
object made per frame. It returns to Python every :data:`CHUNK_NS` (right after a
command, in the frame's slack) so that signals and the partner processes are checked as
the Python loop checks them, and for the rare frame only Python can compute (a timed
LQG's interval off its table).

Compiled forms (:func:`compiled_form`): :class:`~ttlqg.OpenLoop`,
:class:`~ttlqg.Integrator`, :class:`~ttlqg.LQG`, :class:`~ttlqg.ModeDependentLQG` and
:class:`~ttlqg.TimingAwareLQG` (its table law). Each packs the controller's own matrices
and state buffers, not copies: the Python object and the compiled steps share the state,
so after a run (or a frame handed back to Python) the object stands where the loop left
it. The Python classes stay the reference: the compiled steps give the same commands to
1e-12 over long random sequences (``tests/test_compiled.py``). Any other controller (a
predictive, self-tuning or asynchronous law, a subclass, the timed LQG's exact law) runs
on the Python path, and the run says which path it used and why
(``metadata["realtime"]["loop_path"]``).

Offline runs, and real time on optics that are not the shared-memory layout, take the
Python path: there the frame comes from a Python object.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ..controllers import LQG, Integrator, OpenLoop
from ..errors import ParameterError
from ..markov_delay import ModeDependentLQG
from ..optics.protocol import DM_CHANNELS
from ..optics.shared import SharedMemoryOptics
from ..optics.shared_layout import Word
from ..timing import TimingAwareLQG
from .processes import _death
from .telemetry import Telemetry

if TYPE_CHECKING:
    from ..controllers import Controller
    from ..optics import Calibration
    from .experiment import Experiment
    from .loop import LoopTiming

__all__ = ["CompiledController", "compiled_form", "kernels", "loop_path", "check_loop_path", "compiled_loop",
           "warm_kernels", "LOOP_PATHS", "CHUNK_NS"]

LOOP_PATHS = ("auto", "compiled", "python")
"""``Experiment(loop_path=...)``: the compiled path where a run can take it, or the one named."""

CHUNK_NS = 20_000_000
"""How long the compiled loop runs before it returns to Python to check signals and processes (ns)."""


@functools.cache
def kernels() -> Any:
    """The compiled kernels (:mod:`ttlqg.realtime._kernels`), or the reason they are not available (a str)."""
    try:
        from . import _kernels
    except ImportError as error:
        return f"numba is not installed ({error}; pip install 'ttlqg[fast]')"
    # The header words the kernels name as constants must be the layout's.
    expected = {"W_SEQUENCE": Word.FRAME_SEQUENCE, "W_COUNTER": Word.FRAME_COUNTER, "W_START": Word.EXPOSURE_START,
                "W_READY": Word.FRAME_READY, "W_COMPUTE": Word.COMPUTE, "W_SKIPPED": Word.SKIPPED,
                "W_NOTE": Word.NOTE, "W_NOISE": Word.NOISE}  # fmt: skip
    for name, word in expected.items():
        if getattr(_kernels, name) != int(word):  # pragma: no cover - a layout change not carried over
            return f"the compiled loop's header word {name} is {getattr(_kernels, name)}, the layout's {int(word)}"
    return _kernels


@dataclass(eq=False)
class CompiledController:
    """A controller packed for the compiled steps: its kind, sizes and matrices, and its own state buffers.

    Attributes
    ----------
    controller : Controller
        The Python object packed (its buffers are :attr:`first` and :attr:`second`).
    kind : int
        The kernels' kind (open loop, integrator, fused, timed).
    ints, floats : ndarray
        Sizes, the buffers' phase, the mode a dropped frame predicts in; the leak, the
        timed table's inverse step.
    gain : ndarray
        The integrator's gains (empty otherwise).
    matrices, predictors : ndarray, 3-D
        The fused step's matrices (one per delay mode) and the dropped frame's; the timed
        table's interval pairs for a measured and a dropped frame.
    first, second : ndarray
        The controller's two state buffers (shared, not copied).
    mode_table : ndarray of int64
        Transport delay (whole frames) to delay mode; empty but for the mode-dependent LQG.
    nominal : float
        The interval (s) a dropped frame advances a timed controller by.
    """

    controller: Any
    kind: int
    ints: NDArray
    floats: NDArray
    gain: NDArray
    matrices: NDArray
    predictors: NDArray
    first: NDArray
    second: NDArray
    mode_table: NDArray
    nominal: float

    def arrays(self) -> tuple:
        """The step kernels' controller arguments, in their order."""
        return (self.kind, self.ints, self.floats, self.gain, self.matrices, self.predictors, self.first, self.second)

    def load_phase(self) -> None:
        """Take the controller's buffer phase (before compiled steps)."""
        k = kernels()
        if hasattr(self.controller, "_phase"):
            self.ints[k.I_PHASE] = int(self.controller._phase)

    def store_phase(self) -> None:
        """Give the controller the buffer phase the compiled steps left (after them)."""
        k = kernels()
        if hasattr(self.controller, "_phase"):
            self.controller._phase = int(self.ints[k.I_PHASE])

    def run(self, measurements: NDArray, intervals: NDArray | None = None, modes: NDArray | None = None) -> NDArray:
        """The commands of a sequence of frames through the compiled steps (a NaN row: a dropped frame).

        The reference's sequence is ``step`` (``step_timed``, ``step_mode``) per measured
        row and ``predict`` (``predict_timed``) per dropped one, on the same object.

        Parameters
        ----------
        measurements : ndarray, shape (n_frames, n_measurements)
            One row a frame.
        intervals : ndarray, shape (n_frames,), optional
            A timed controller's intervals (s); default the nominal one.
        modes : ndarray of int, shape (n_frames,), optional
            A mode-dependent LQG's delay modes; default its current :attr:`mode`.

        Raises
        ------
        ParameterError
            A frame the compiled form cannot take (a timed interval off its table).
        """
        k = kernels()
        ys = np.ascontiguousarray(measurements, dtype=np.float64)
        n = ys.shape[0]
        dts = np.full(n, self.nominal) if intervals is None else np.ascontiguousarray(intervals, dtype=np.float64)
        default = int(self.ints[k.I_MODE])
        chosen = np.full(n, default, dtype=np.int64) if modes is None else np.ascontiguousarray(modes, dtype=np.int64)
        commands = np.zeros((n, int(self.controller.n_inputs)))
        self.load_phase()
        done = k.run_steps(*self.arrays(), ys, dts, chosen, commands)
        self.store_phase()
        if done < n:
            raise ParameterError(f"frame {done}'s interval {dts[done]:.6g} s is off the compiled timed table")
        return commands


def compiled_form(controller: Controller) -> CompiledController | str:
    """``controller`` packed for the compiled steps, or why it has no compiled form (a str).

    Parameters
    ----------
    controller : Controller
        Any controller; only the exact classes of the module docstring have a compiled form.
    """
    available = kernels()
    if isinstance(available, str):
        return available
    k = available
    kind = type(controller)
    ints = np.zeros(k.N_INTS, dtype=np.int64)
    floats = np.zeros(k.N_FLOATS)
    none = np.zeros((1, 1, 1))
    empty_modes = np.zeros(0, dtype=np.int64)
    def constant(matrix: Any) -> NDArray:  # a writeable C-ordered copy: one array type for every kind's kernels
        return np.array(matrix, dtype=np.float64, order="C")

    if kind is OpenLoop:
        buffer = np.zeros(controller.n_inputs)
        return CompiledController(controller, k.KIND_OPEN, ints, floats, np.zeros(0), none, none, buffer, buffer,
                                  empty_modes, 0.0)  # fmt: skip
    if kind is Integrator:
        floats[k.F_LEAK] = controller.leak
        return CompiledController(controller, k.KIND_INTEGRATOR, ints, floats, constant(controller.gain),
                                  none, none, controller._u, controller._scaled, empty_modes, 0.0)  # fmt: skip
    if kind is LQG:
        ints[k.I_N], ints[k.I_P], ints[k.I_M] = controller._n, controller._p, controller._m
        first, second = controller._buffers
        return CompiledController(controller, k.KIND_FUSED, ints, floats, np.zeros(0),
                                  constant(controller._fused[None]), constant(controller._predictor[None]), first,
                                  second, empty_modes, 0.0)  # fmt: skip
    if kind is ModeDependentLQG:
        ints[k.I_N], ints[k.I_P], ints[k.I_M] = controller._n, controller._p, controller._m
        ints[k.I_MODE], ints[k.I_MODES] = controller.mode, controller.n_modes
        first, second = controller._buffers
        return CompiledController(controller, k.KIND_FUSED, ints, floats, np.zeros(0),
                                  constant(np.stack(controller._fused)), constant(np.stack(controller._predictors)),
                                  first, second,
                                  np.ascontiguousarray(controller._transport_modes, dtype=np.int64), 0.0)  # fmt: skip
    if kind is TimingAwareLQG:
        if controller.gains != "table":
            return "the timing-aware LQG's exact gain law runs in Python (its gains are computed each frame)"
        nominal = float(controller.plant.nominal)
        position = nominal * controller._inverse_step - 1.0
        if not 0 <= int(position) < controller._last_index:  # pragma: no cover - the table holds 0.01-4 periods
            return "the timing-aware LQG's nominal interval is off its own table"
        ints[k.I_N], ints[k.I_P] = controller._n, controller._p
        ints[k.I_M], ints[k.I_ROWS], ints[k.I_LAST] = controller._p, controller._rows, controller._last_index
        floats[k.F_INVERSE_STEP] = controller._inverse_step
        first, second = controller._buffers
        update, predict = controller._pairs
        return CompiledController(controller, k.KIND_TIMED, ints, floats, np.zeros(0), constant(update),
                                  constant(predict), first, second, empty_modes, nominal)  # fmt: skip
    return f"{type(controller).__name__} has no compiled form (it runs in Python)"


def check_loop_path(requested: Any) -> str:
    """``requested`` if it is one of :data:`LOOP_PATHS`; otherwise a :class:`ParameterError` naming them.

    Parameters
    ----------
    requested : object
        ``Experiment(loop_path=...)``'s value.
    """
    if requested not in LOOP_PATHS:
        raise ParameterError(f"loop_path must be one of {LOOP_PATHS}, got {requested!r}")
    return requested


def loop_path(requested: str, optics: Any, controller: Controller) -> tuple[CompiledController | None, str]:
    """The compiled form a real-time run takes, or None for the Python path, and why.

    Parameters
    ----------
    requested : {"auto", "compiled", "python"}
        ``Experiment(loop_path=...)``.
    optics : Optics
        The run's optics (the compiled loop reads the shared-memory layout).
    controller : Controller
        The run's controller.

    Raises
    ------
    ParameterError
        ``"compiled"`` asked for where the run cannot take it (the message says why).
    """
    if check_loop_path(requested) == "python":
        return None, "the Python loop was asked for (loop_path='python')"
    if not isinstance(optics, SharedMemoryOptics):
        form: CompiledController | str = "the optics are not the shared-memory layout (the frame is a Python object)"
    else:
        form = compiled_form(controller)
    if isinstance(form, str):
        if requested == "compiled":
            raise ParameterError(f"loop_path='compiled' cannot be had: {form}")
        return None, form
    return form, f"{controller.name!r} has a compiled form and the bench is in shared memory"


def compiled_loop(
    experiment: Experiment,
    optics: SharedMemoryOptics,
    compiled: CompiledController,
    calibration: Calibration,
    telemetry: Telemetry,
    stop: dict,
    realtime: LoopTiming,
) -> str:
    """The real-time branch of :func:`ttlqg.realtime.loop.control_loop` on the compiled path (module docstring).

    The caller resets the controller, flattens the mirror and flattens it again however
    this ends.

    Parameters
    ----------
    experiment : Experiment
        The run: its frames, rate, schedule and scheduling.
    optics : SharedMemoryOptics
        The shared-memory bench the frames come from and the mirror goes to.
    compiled : CompiledController
        The controller's compiled form (:func:`compiled_form`).
    calibration : Calibration
        The bench's linear measurement.
    telemetry : Telemetry
        Where every frame is recorded.
    stop : dict
        Set by the signal handlers; checked every :data:`CHUNK_NS`.
    realtime : LoopTiming
        The real-time clock and partner processes.

    Returns
    -------
    str
        The same reason string the Python loop gives (``"completed"``, or why it stopped).
    """
    k = kernels()
    period = round(1e9 / experiment.fs)
    limits = realtime.thresholds(period)
    measure = calibration.linear_measurement(np.float32)
    params = np.zeros(k.N_PARAMS, dtype=np.int64)
    params[k.P_N_FRAMES], params[k.P_PERIOD], params[k.P_START] = experiment.n_frames, period, realtime.start_ns
    params[k.P_READY_AFTER], params[k.P_LEAD], params[k.P_MARGIN] = (realtime.ready_after_ns, realtime.lead_ns,
                                                                     realtime.margin_ns)  # fmt: skip
    params[k.P_STALLED], params[k.P_IMAGE_LATE] = limits["stalled"], limits["image_late"]
    params[k.P_COMPUTED_STALL] = limits["computed_long"]
    params[k.P_TIMEOUT] = round(1e9 * optics.timeout)
    params[k.P_SPIN_WINDOW], params[k.P_POLL] = round(1e9 * optics.spin_window), round(1e9 * optics.poll_interval)
    params[k.P_POLL_SPIN] = int(optics.spins)
    params[k.P_WAIT_SPIN] = int(experiment.scheduling == "spin")
    params[k.P_CHUNK], params[k.P_CHANNEL] = CHUNK_NS, DM_CHANNELS.index("correction")
    arrival = realtime.disturbance_times
    params[k.P_HAS_TIMES] = int(arrival is not None)
    params[k.P_BASE] = realtime.first_counter
    state = np.zeros(k.N_STATE, dtype=np.int64)
    state[k.S_LAST_COUNTER] = optics.last_counter
    disturbance = np.ascontiguousarray(experiment.disturbance, dtype=np.float64)
    times = np.zeros(1, dtype=np.int64) if arrival is None else arrival
    shared = optics.layout_arrays()
    arguments, y, out, held = _arguments(params, state, shared, measure, compiled, telemetry, disturbance, times,
                                   float(optics.max_command))  # fmt: skip
    writer = realtime.disturbance_process
    compiled.load_phase()
    try:
        while True:
            if stop["signal"]:
                return f"interrupted by {stop['signal']}"
            if writer is not None and not writer.is_alive():
                return _death("disturbance", writer.exitcode, int(state[k.S_N_DONE]))
            status = k.run_frames(*arguments)
            telemetry.n_done = int(state[k.S_N_DONE])
            row = int(state[k.S_ROW])
            if status == k.RETURN_CHUNK:
                continue
            if status == k.RETURN_COMPLETED:
                return "completed"
            if status == k.RETURN_TIMEOUT:
                return f"BenchProcessError: no new frame within {optics.timeout:g} s: is the bench process running?"
            if status == k.RETURN_MEASUREMENT:
                return f"non-finite measurement at frame {row}"
            if status in (k.RETURN_COMMAND, k.RETURN_PREDICTION):
                return f"non-finite command at frame {row}"
            if status == k.RETURN_OFF_TABLE and state[k.S_RESUME]:
                # A measured frame whose interval only the Python controller has matrices for.
                compiled.store_phase()
                dt = float(held[0])  # the interval as the kernel took it
                try:
                    out[:] = compiled.controller.step_timed(y.copy(), dt)
                except Exception as error:
                    return f"controller raised {type(error).__name__} at frame {row}: {error}"
                compiled.load_phase()
                continue
            return f"the compiled loop stopped at frame {row} (status {status})"  # pragma: no cover
    finally:
        compiled.store_phase()
        optics.last_counter = int(state[k.S_LAST_COUNTER])


def _arguments(
    params: NDArray,
    state: NDArray,
    shared: tuple[NDArray, NDArray, NDArray, NDArray],
    measure: Any,
    compiled: CompiledController,
    telemetry: Telemetry,
    disturbance: NDArray,
    times: NDArray,
    limit: float,
) -> tuple[tuple, NDArray, NDArray, NDArray]:
    """:func:`~ttlqg.realtime._kernels.run_frames`'s arguments, and its measurement, command and interval buffers."""
    n_frames, n_modes = telemetry.measurement.shape
    image = np.zeros(shared[3].size, dtype=np.float32)
    coefficients = np.zeros(n_modes, dtype=np.float32)
    correction = np.zeros(n_modes)
    y, out, held = np.zeros(2), np.zeros(2), np.zeros(1)
    written = np.zeros(n_frames + 1, dtype=np.int64)
    arguments = (
        params, state, *shared, measure.matrix, measure.constant, *compiled.arrays(), compiled.mode_table,
        telemetry.int_block, telemetry.mark_block, telemetry.frame, telemetry.measurement, telemetry.command,
        telemetry.disturbance, disturbance, times, written, image, coefficients, correction, y, out, held,
        limit, compiled.nominal,
    )  # fmt: skip
    return arguments, y, out, held


def warm_kernels(compiled: CompiledController, calibration: Calibration, frame_shape: tuple[int, int]) -> None:
    """Load (or compile) the frame loop's kernel for these argument types now, before frame 0.

    A first call compiles for the types it meets (seconds); numba's disk cache serves every
    later process. A run of no frames on arrays of the run's types does it, and touches no
    state of the controller.

    Parameters
    ----------
    compiled : CompiledController
        The run's controller, packed.
    calibration : Calibration
        The run's calibration (the measurement's shape).
    frame_shape : tuple of int
        The camera's image shape.
    """
    k = kernels()
    n_modes = len(calibration.modes)
    params = np.zeros(k.N_PARAMS, dtype=np.int64)  # P_N_FRAMES = 0: the loop returns at once
    state = np.zeros(k.N_STATE, dtype=np.int64)
    channels = np.zeros((4, n_modes))
    shared = (np.zeros(32, dtype=np.int64), np.zeros(4, dtype=np.int64), channels,
              np.zeros(frame_shape[0] * frame_shape[1], dtype=np.float32))  # fmt: skip
    measure = calibration.linear_measurement(np.float32)
    arguments, _, _, _ = _arguments(params, state, shared, measure, compiled, Telemetry(1, n_modes),
                                 np.zeros((1, 2)), np.zeros(1, dtype=np.int64), 1.0)  # fmt: skip
    k.run_frames(*arguments)
