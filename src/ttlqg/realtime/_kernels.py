"""The compiled loop path's kernels: the controllers' steps and the real-time frame loop (numba).

Imported only where numba is installed, by :mod:`ttlqg.realtime.compiled`, which packs the
controllers and the loop's arrays for them and documents the path. Every function is
module-level and cached on disk, so a new process loads it instead of compiling it.

The kernels mirror the Python reference line by line (:mod:`ttlqg.controllers`,
:class:`ttlqg.TimingAwareLQG`, :class:`ttlqg.ModeDependentLQG` and
:func:`ttlqg.realtime.loop.control_loop`): the same operations on the same buffers, so the
commands agree to rounding (tested to 1e-12 over long random sequences), and every drop is
attributed by the same tests with the same thresholds. Nothing here allocates: the frame,
the measurement and the controller's state live in arrays made before frame 0.
"""

from __future__ import annotations

import numba
import numpy as np

from .._native import compiler_barrier, monotonic_ns, sleep_until_ns

# Controller kinds (ttlqg.realtime.compiled.CompiledController.kind).
KIND_OPEN, KIND_INTEGRATOR, KIND_FUSED, KIND_TIMED = 0, 1, 2, 3
# The controller's integer words: sizes, the buffer phase, the mode a dropped frame predicts in.
I_N, I_P, I_M, I_ROWS, I_PHASE, I_MODE, I_LAST, I_MODES = 0, 1, 2, 3, 4, 5, 6, 7
N_INTS = 8
# ... and its float words.
F_LEAK, F_INVERSE_STEP = 0, 1
N_FLOATS = 2
STEP_DONE, STEP_OFF_TABLE = 0, 1

# The loop's parameters (int64 words).
(P_N_FRAMES, P_PERIOD, P_START, P_READY_AFTER, P_LEAD, P_MARGIN, P_STALLED, P_IMAGE_LATE, P_COMPUTED_STALL,
 P_TIMEOUT, P_SPIN_WINDOW, P_POLL, P_POLL_SPIN, P_WAIT_SPIN, P_CHUNK, P_CHANNEL, P_HAS_TIMES,
 P_BASE) = range(18)  # fmt: skip
N_PARAMS = 18
# The loop's state between calls (int64 words): where it stands, and a frame held for Python.
(S_N_DONE, S_NEXT, S_STANDS_AT, S_HAS_STANDS, S_LAST_COUNTER, S_ROW, S_RESUME, S_WOKE_LATE, S_WALL, S_MEASURED,
 S_COUNTER, S_START, S_READY, S_SKIPPED, S_NOTE, S_COMPUTE, S_NOISE) = range(17)  # fmt: skip
N_STATE = 17
# Why the frame loop returned.
(RETURN_CHUNK, RETURN_COMPLETED, RETURN_TIMEOUT, RETURN_MEASUREMENT, RETURN_COMMAND, RETURN_PREDICTION,
 RETURN_OFF_TABLE) = range(7)  # fmt: skip

# Header words, as in ttlqg.optics.shared_layout.Word (checked against it in ttlqg.realtime.compiled).
W_SEQUENCE, W_COUNTER, W_START, W_READY, W_COMPUTE, W_SKIPPED, W_NOTE, W_NOISE = 6, 7, 8, 9, 12, 20, 21, 25
# Telemetry's int64 block rows (ttlqg.realtime.telemetry.INT_COLUMNS) and uint8 block rows.
T_EXPOSURE, T_READY, T_RECEIVED, T_MEASURED, T_COMMAND, T_DISTURBANCE = 0, 1, 2, 3, 4, 5
T_VALUE, T_THRESHOLD, T_WAKE, T_COMPUTE, T_NOISE = 6, 7, 8, 9, 10
B_FLAGS, B_CAUSE, B_CRITERION = 0, 1, 2
# Flags, causes and criteria (ttlqg.realtime.telemetry), and the camera's note (ttlqg.optics.protocol).
DROPPED, CLIPPED, NONFINITE = 1, 2, 4
DROP_STARTUP, DROP_BENCH, DROP_LOOP, DROP_HOST = 1, 2, 3, 4
(C_SKIPPED, C_IMAGE_LATE, C_WOKE_LATE, C_PICKED_UP_LATE, C_COMPUTED_LONG, C_COMMAND_LATE, C_MISSED,
 C_BEFORE_FIRST) = range(1, 9)  # fmt: skip
NOTE_HOST_STALL = 2

_jit = numba.njit(cache=True, nogil=True)


# ---------------------------------------------------------------------------- controllers


@_jit
def _product(matrix, vector, out, rows):  # pragma: no cover - compiled
    """``out[:rows] = matrix[:rows] @ vector`` (the columns matrix has)."""
    columns = matrix.shape[1]
    for i in range(rows):
        total = 0.0
        for j in range(columns):
            total += matrix[i, j] * vector[j]
        out[i] = total


@_jit
def controller_step(kind, ints, floats, gain, matrices, predictors, first, second, y, dt, mode,
                    out):  # fmt: skip  # pragma: no cover - compiled
    """One measured frame: the command for ``y`` into ``out``; :data:`STEP_OFF_TABLE` leaves the state untouched.

    ``dt`` is the timed kind's interval (s), ``mode`` the fused kind's matrix (the
    mode-dependent LQG's delay mode; 0 for an LQG).
    """
    if kind == KIND_OPEN:
        for i in range(out.size):
            out[i] = 0.0
        return STEP_DONE
    if kind == KIND_INTEGRATOR:  # u = leak u - gain y, in Integrator.step's order
        leak = floats[F_LEAK]
        for i in range(out.size):
            first[i] = first[i] * leak - gain[i] * y[i]
            out[i] = first[i]
        return STEP_DONE
    n, p = ints[I_N], ints[I_P]
    phase = ints[I_PHASE]
    source = first if phase == 0 else second
    target = second if phase == 0 else first
    if kind == KIND_FUSED:  # [x_hat, u] = fused [x_hat, y]
        for i in range(p):
            source[n + i] = y[i]
        _product(matrices[mode], source, target, target.size)
        return _flip_and_read(ints, phase, target, n, out)
    # KIND_TIMED: the table's two neighbours of dt, interpolated (TimingAwareLQG._advance)
    index, weight = _table_position(ints, floats, dt)
    if index < 0:
        return STEP_OFF_TABLE
    rows = ints[I_ROWS]
    for i in range(p):
        source[rows + i] = y[i]
    _timed_rows(matrices[index], source, target, rows, weight)
    return _flip_and_read(ints, phase, target, n, out)


@_jit
def _table_position(ints, floats, dt):  # pragma: no cover - compiled
    """The timed table's entry below ``dt`` and the weight of the one above (TimingAwareLQG._advance); -1 off it."""
    position = dt * floats[F_INVERSE_STEP] - 1.0
    index = int(position)
    if not (0 <= index < ints[I_LAST]):
        return -1, 0.0
    return index, position - index


@_jit
def _flip_and_read(ints, phase, target, n, out):  # pragma: no cover - compiled
    """After a step into ``target``: the buffers change roles, and the command is ``target[n : n + out.size]``."""
    ints[I_PHASE] = phase ^ 1
    for i in range(out.size):
        out[i] = target[n + i]
    return STEP_DONE


@_jit
def _timed_rows(pair, source, target, rows, weight):  # pragma: no cover - compiled
    """``target[:rows] = pair[:rows] @ source + weight * (pair[rows:] @ source)`` (the interpolated step)."""
    columns = pair.shape[1]
    for i in range(rows):
        low = 0.0
        high = 0.0
        for j in range(columns):
            low += pair[i, j] * source[j]
            high += pair[rows + i, j] * source[j]
        target[i] = 1.0 * low + weight * high


@_jit
def controller_predict(kind, ints, floats, gain, matrices, predictors, first, second, dt,
                       out):  # fmt: skip  # pragma: no cover - compiled
    """A frame without measurement: the command into ``out``; :data:`STEP_OFF_TABLE` leaves the state untouched."""
    if kind == KIND_OPEN:
        for i in range(out.size):
            out[i] = 0.0
        return STEP_DONE
    if kind == KIND_INTEGRATOR:  # the last command again
        for i in range(out.size):
            out[i] = first[i]
        return STEP_DONE
    n, m = ints[I_N], ints[I_M]
    phase = ints[I_PHASE]
    source = first if phase == 0 else second
    target = second if phase == 0 else first
    if kind == KIND_FUSED:  # [x_hat, u] = predictor x_hat (its n columns), in the current mode
        _product(predictors[ints[I_MODE]], source, target, n + m)
        return _flip_and_read(ints, phase, target, n, out)
    index, weight = _table_position(ints, floats, dt)
    if index < 0:
        return STEP_OFF_TABLE
    _timed_rows(predictors[index], source, target, ints[I_ROWS], weight)
    return _flip_and_read(ints, phase, target, n, out)


@_jit
def run_steps(kind, ints, floats, gain, matrices, predictors, first, second, ys, dts, modes,
              commands):  # fmt: skip  # pragma: no cover - compiled
    """A sequence of frames through the compiled steps (tests, benchmarks): row ``k`` with a NaN is a drop.

    Returns the first row the compiled form could not take (an interval off the timed
    table), or ``ys.shape[0]`` when all went through.
    """
    out = np.empty(commands.shape[1])
    for k in range(ys.shape[0]):
        if np.isnan(ys[k, 0]):
            status = controller_predict(kind, ints, floats, gain, matrices, predictors, first, second, dts[k], out)
        else:
            status = controller_step(kind, ints, floats, gain, matrices, predictors, first, second, ys[k], dts[k],
                                     modes[k], out)  # fmt: skip
        if status != STEP_DONE:
            return k
        commands[k] = out
    return ys.shape[0]


# ---------------------------------------------------------------------------- the frame loop


@numba.njit(cache=True, nogil=True, fastmath=True)
def _measure(matrix, constant, image, out):  # pragma: no cover - compiled
    """``out = matrix @ image + constant`` in float32 (LinearMeasurement; summed in any order, as BLAS does)."""
    for i in range(matrix.shape[0]):
        total = np.float32(0.0)
        for j in range(matrix.shape[1]):
            total += matrix[i, j] * image[j]
        out[i] = total + constant[i]


@_jit
def _wait_until(deadline, spin, margin):  # pragma: no cover - compiled
    """:func:`ttlqg._deadline.sleep_then_spin` (sleep to ``margin`` before, then spin); the lateness (ns)."""
    if not spin and deadline - monotonic_ns() > margin:
        sleep_until_ns(deadline - margin)
    while True:
        now = monotonic_ns()
        if now >= deadline:
            return now - deadline


@_jit
def _pick_up(params, state, header, frame, image):  # pragma: no cover - compiled
    """:meth:`SharedMemoryOptics.get_frame`: a frame newer than the last, copied under its seqlock; False on timeout."""
    now = monotonic_ns()
    deadline = now + params[P_TIMEOUT]
    spin_until = now + params[P_SPIN_WINDOW]
    while True:
        compiler_barrier()
        if header[W_COUNTER] > state[S_LAST_COUNTER]:
            before = header[W_SEQUENCE]
            if before % 2 == 0:
                compiler_barrier()
                for i in range(image.size):
                    image[i] = frame[i]
                counter, start, ready = header[W_COUNTER], header[W_START], header[W_READY]
                skipped, note = header[W_SKIPPED], header[W_NOTE]
                compute, noise = header[W_COMPUTE], header[W_NOISE]
                compiler_barrier()
                if header[W_SEQUENCE] == before:
                    state[S_LAST_COUNTER] = counter
                    state[S_COUNTER], state[S_START], state[S_READY] = counter, start, ready
                    state[S_SKIPPED], state[S_NOTE] = skipped, note
                    state[S_COMPUTE], state[S_NOISE] = compute, noise
                    return True
        now = monotonic_ns()
        if now > deadline:
            return False
        if params[P_POLL_SPIN] == 0 and now > spin_until:
            sleep_until_ns(now + params[P_POLL])


@_jit
def _write_channel(sequence, channels, index, values):  # pragma: no cover - compiled
    """:meth:`SharedMemoryOptics.set_dm`: one channel under its sequence number (odd while writing)."""
    start = sequence[index] | 1
    sequence[index] = start
    compiler_barrier()
    for i in range(values.size):
        channels[index, i] = values[i]
    compiler_barrier()
    sequence[index] = start + 1


@_jit
def _attribute(times, marks, row, cause, criterion, value, threshold):  # pragma: no cover - compiled
    marks[B_CAUSE, row] = cause
    marks[B_CRITERION, row] = criterion
    times[T_VALUE, row] = value
    times[T_THRESHOLD, row] = threshold


@_jit
def _missed(params, state, times, marks, frames, k, loop, woke_late):  # pragma: no cover - compiled
    """:func:`ttlqg.realtime.loop._missed`: rows ``n_done .. k - 1`` dropped, each with its cause."""
    stalled = params[P_STALLED]
    first = state[S_N_DONE]
    skipped = state[S_SKIPPED]
    skipped_from = max(first, k - skipped)
    camera = DROP_HOST if state[S_NOTE] & NOTE_HOST_STALL else DROP_BENCH
    for missed in range(first, min(k, params[P_N_FRAMES])):
        marks[B_FLAGS, missed] |= DROPPED
        frames[missed] = missed
        if marks[B_CAUSE, missed]:
            continue  # a late command's drop, already attributed
        if missed >= skipped_from:
            _attribute(times, marks, missed, camera, C_SKIPPED, skipped, 0)
        elif first == 0 and loop == DROP_LOOP:
            _attribute(times, marks, missed, DROP_STARTUP, C_BEFORE_FIRST, woke_late, stalled)
        elif loop == DROP_HOST:
            _attribute(times, marks, missed, DROP_HOST, C_WOKE_LATE, woke_late, stalled)
        else:
            _attribute(times, marks, missed, DROP_LOOP, C_MISSED, woke_late, stalled)


@_jit
def _record(params, state, times, marks, frames, measurements, commands, disturbances, disturbance, arrival, k,
            coefficients, correction, received, measured, commanded):  # fmt: skip  # pragma: no cover - compiled
    """:func:`ttlqg.realtime.loop._record` in real time: frame ``k``'s row, and ``n_done = k + 1``."""
    frames[k] = k
    times[T_EXPOSURE, k] = state[S_START]
    times[T_READY, k] = state[S_READY]
    times[T_RECEIVED, k] = received
    times[T_MEASURED, k] = measured
    times[T_COMMAND, k] = commanded
    times[T_DISTURBANCE, k] = arrival[k] if params[P_HAS_TIMES] else state[S_START]
    times[T_COMPUTE, k] = state[S_COMPUTE]
    times[T_NOISE, k] = state[S_NOISE]
    for i in range(coefficients.size):
        measurements[k, i] = coefficients[i]
    commands[k, 0], commands[k, 1] = correction[0], correction[1]
    disturbances[k, 0], disturbances[k, 1] = disturbance[k, 0], disturbance[k, 1]
    state[S_N_DONE] = k + 1


@_jit
def _advance(params, state, kind, ints, floats, gain, matrices, predictors, first, second, commands, row, limit,
             nominal, out, correction):  # fmt: skip  # pragma: no cover - compiled
    """The loop's ``advance``: frame ``row`` gets no measurement; the controller predicts over it.

    Returns 0, or :data:`RETURN_PREDICTION` (a non-finite command) or
    :data:`RETURN_OFF_TABLE` (the nominal interval off a timed table), ``S_ROW`` = ``row``.
    """
    status = controller_predict(kind, ints, floats, gain, matrices, predictors, first, second, nominal, out)
    if status != STEP_DONE:
        state[S_ROW] = row
        return RETURN_OFF_TABLE
    if kind == KIND_TIMED and state[S_HAS_STANDS]:
        state[S_STANDS_AT] += params[P_PERIOD]
    if not (np.isfinite(out[0]) and np.isfinite(out[1])):
        state[S_ROW] = row
        return RETURN_PREDICTION
    correction[0] = min(max(out[0], -limit), limit)
    correction[1] = min(max(out[1], -limit), limit)
    if row < params[P_N_FRAMES]:
        commands[row, 0], commands[row, 1] = correction[0], correction[1]
    return 0


@_jit
def _transport(written, k, exposure_start, oldest):  # pragma: no cover - compiled
    """:func:`ttlqg.realtime.loop._transport`: how many frames old the newest command before exposure ``k`` is."""
    stop = max(k - 1 - oldest, -1)
    for j in range(k - 1, stop, -1):
        if 0 < written[j] <= exposure_start:
            return k - j
    return 0


@_jit
def run_frames(params, state, header, sequence, channels, frame, matrix, constant,
               kind, ints, floats, gain, matrices, predictors, first, second, mode_table,
               times, marks, frames, measurements, commands, disturbances, disturbance, arrival, written,
               image, coefficients, correction, y, out, held, limit,
               nominal):  # fmt: skip  # pragma: no cover - compiled
    """The real-time loop on a shared-memory bench, frame after frame, until done or a reason to return.

    The Python reference is :func:`ttlqg.realtime.loop.control_loop` (its real-time
    branch); :func:`ttlqg.realtime.compiled.compiled_loop` calls this until it returns
    :data:`RETURN_COMPLETED` or a reason to stop, and checks signals and its partner
    processes in between (:data:`RETURN_CHUNK`, every ``P_CHUNK`` ns, right after a
    command: in the frame's slack). :data:`RETURN_OFF_TABLE` holds a measured frame for the
    Python controller (``S_RESUME``, its measurement in ``y`` and its interval in
    ``held[0]``): the call after resumes it with ``out`` filled in.
    """
    n_frames, period = params[P_N_FRAMES], params[P_PERIOD]
    channel, base = params[P_CHANNEL], params[P_BASE]
    stalled = params[P_STALLED]
    entered = monotonic_ns()
    while state[S_N_DONE] < n_frames:
        if state[S_RESUME]:  # a frame whose command Python computed: on to the mirror
            state[S_RESUME] = 0
            k = state[S_ROW]
            woke_late, wall, measured = state[S_WOKE_LATE], state[S_WALL], state[S_MEASURED]
        else:
            if monotonic_ns() - entered > params[P_CHUNK]:
                return RETURN_CHUNK
            n_done = state[S_N_DONE]
            due = params[P_START] + n_done * period + params[P_READY_AFTER]
            woke_late = _wait_until(due - params[P_LEAD], params[P_WAIT_SPIN] == 1, params[P_MARGIN])
            # Warm the cache with the last image while waiting (control_loop's comment).
            _measure(matrix, constant, image, coefficients)
            if not _pick_up(params, state, header, frame, image):
                return RETURN_TIMEOUT
            wall = monotonic_ns()
            counter = state[S_COUNTER]
            if counter < base:  # a free-running camera's frame from before this run
                continue
            k = counter - base
            if k > n_done:  # published frames the loop missed: a host stall if it woke late
                _missed(params, state, times, marks, frames, k, DROP_HOST if woke_late > stalled else DROP_LOOP,
                        woke_late)  # fmt: skip
            if k >= n_frames:
                state[S_N_DONE] = n_frames
                break
            if k < state[S_NEXT]:  # dropped to get back on the grid after a late command
                marks[B_FLAGS, k] |= DROPPED
                frames[k] = k
                state[S_N_DONE] = k + 1
                continue
            while state[S_NEXT] < k:  # frames that went by unseen: the controller steps over them
                status = _advance(params, state, kind, ints, floats, gain, matrices, predictors, first, second,
                                  commands, state[S_NEXT], limit, nominal, out, correction)  # fmt: skip
                if status:
                    return status
                state[S_NEXT] += 1
            times[T_WAKE, k] = woke_late
            _measure(matrix, constant, image, coefficients)
            measured = monotonic_ns()
            finite = True
            for i in range(coefficients.size):
                finite = finite and np.isfinite(coefficients[i])
            if not finite:
                marks[B_FLAGS, k] |= NONFINITE
                _record(params, state, times, marks, frames, measurements, commands, disturbances, disturbance,
                        arrival, k, coefficients, correction, wall, measured, measured)  # fmt: skip
                state[S_ROW] = k
                return RETURN_MEASUREMENT
            y[0], y[1] = np.float64(coefficients[0]), np.float64(coefficients[1])
            dt, mode = nominal, 0
            if kind == KIND_TIMED:  # the interval since the exposure its estimate stands at
                start = state[S_START]
                elapsed = nominal if state[S_HAS_STANDS] == 0 else (start - state[S_STANDS_AT]) * 1e-9
                state[S_STANDS_AT], state[S_HAS_STANDS] = start, 1
                dt = max(elapsed, 1e-9)
            elif mode_table.size > 0:  # the mode-dependent LQG: the frame's delay mode
                transport = _transport(written, k, state[S_START], 8)
                mode = mode_table[min(max(transport, 0), mode_table.size - 1)]
            status = controller_step(kind, ints, floats, gain, matrices, predictors, first, second, y, dt, mode, out)
            if status != STEP_DONE:  # held for Python's controller, which has the interval's matrices
                held[0] = dt
                state[S_ROW], state[S_RESUME] = k, 1
                state[S_WOKE_LATE], state[S_WALL], state[S_MEASURED] = woke_late, wall, measured
                return RETURN_OFF_TABLE
        tip, tilt = out[0], out[1]
        if not (np.isfinite(tip) and np.isfinite(tilt)):
            marks[B_FLAGS, k] |= NONFINITE
            _record(params, state, times, marks, frames, measurements, commands, disturbances, disturbance, arrival,
                    k, coefficients, correction, wall, measured, measured)  # fmt: skip
            state[S_ROW] = k
            return RETURN_COMMAND
        clipped_tip, clipped_tilt = min(max(tip, -limit), limit), min(max(tilt, -limit), limit)
        if clipped_tip != tip or clipped_tilt != tilt:
            marks[B_FLAGS, k] |= CLIPPED
        correction[0], correction[1] = clipped_tip, clipped_tilt
        _write_channel(sequence, channels, channel, correction)
        commanded = monotonic_ns()
        _record(params, state, times, marks, frames, measurements, commands, disturbances, disturbance, arrival, k,
                coefficients, correction, wall, measured, commanded)  # fmt: skip
        written[k] = commanded
        state[S_NEXT] = k + 1
        start = state[S_START]
        if commanded > start + period:
            # The command missed frame k + 1: drop that frame, and give the mirror the
            # controller's prediction for it now (control_loop's comment).
            if k + 1 < n_frames:
                readout = state[S_READY] - start
                if readout > params[P_IMAGE_LATE]:
                    cause = DROP_HOST if state[S_NOTE] & NOTE_HOST_STALL else DROP_BENCH
                    criterion, value, threshold = C_IMAGE_LATE, readout, params[P_IMAGE_LATE]
                else:
                    # The test that fired by the widest margin, the first of equals.
                    cause, criterion, value, threshold = DROP_LOOP, C_COMMAND_LATE, commanded - start, period
                    widest = 0
                    fired = False
                    for test in range(3):
                        if test == 0:
                            v, limit_ns = woke_late, stalled
                        elif test == 1:
                            v, limit_ns = wall - state[S_READY], stalled
                        else:
                            v, limit_ns = commanded - wall, params[P_COMPUTED_STALL]
                        if v > limit_ns and (not fired or v - limit_ns > widest):
                            fired, widest = True, v - limit_ns
                            cause, criterion, value, threshold = DROP_HOST, C_WOKE_LATE + test, v, limit_ns
                _attribute(times, marks, k + 1, cause, criterion, value, threshold)
            status = _advance(params, state, kind, ints, floats, gain, matrices, predictors, first, second, commands,
                              k + 1, limit, nominal, out, correction)  # fmt: skip
            if status:
                return status
            _write_channel(sequence, channels, channel, correction)
            written[k + 1] = monotonic_ns()
            state[S_NEXT] = k + 2
    return RETURN_COMPLETED
