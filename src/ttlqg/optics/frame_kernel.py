r"""The quadratic bench's frame in one compiled call: channels, mirror, image, shot and read noise.

:meth:`SimulatedBench.get_frame <ttlqg.optics.SimulatedBench.get_frame>` in numpy is some
forty small array operations and calls (the channels' sum and clip, the mirror's lag, the
monomials, the image product, the shot noise's sums, the read noise, the saturation), most
of their time Python's overhead per call: at 32 x 32 (the loop ladder's 8 kHz bench,
``benchmarks/loop_rates.py``) 36 us of a 125 us period. :class:`FrameKernel` does the same
arithmetic in one numba call, 17 us there, most of it the shot noise's inversion and the
Poisson draws of the bright pixels (``benchmarks/bench_fast.py``); it reads the mirror
channels itself, from the bench's own rows or under a shared block's seqlock
(:mod:`ttlqg.optics.shared_layout`) in a bench process, so that a frame is one call from
its exposure start to its image.

Same numbers, not close ones: the kernel performs the numpy path's float64 and float32
operations in its order: the channels summed row by row, the lag's exponentials, the
monomials in float64 rounded once to float32, the image product of
:func:`ttlqg.optics._compiled.product_kernel` (which the numpy path uses too where numba
is), the shot noise's compiled inversion (:mod:`ttlqg.optics.photons`) with numpy's
generator for the bright pixels and the second arrivals (numba's ``Generator.poisson``
is numpy's algorithm on the same bit generator: the same draws), then the read noise and
the full well. ``tests/test_frame_kernel.py`` checks the frames bit for bit against the
numpy path's over thousands of frames.

What the kernel leaves to Python, each a status it returns before it has changed any
state (:class:`FrameKernel` handles them and calls it again): building the expansion in
tip and tilt for new held amplitudes (:meth:`QuadraticImage._reduce`, float64 matrix
products, rare), topping up the shot noise's pools when a frame lights more pixels than
they hold, and a channel that is not finite (refused by :meth:`SimulatedBench.set_dm
<ttlqg.optics.SimulatedBench.set_dm>`, whose error it raises).
"""

from __future__ import annotations

import logging
import math
from functools import cache
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from ..errors import ParameterError
from ._compiled import jit, product_kernel
from .photons import COARSE_LIMIT, TABLE_LIMIT, _compiled_kernel, compiled_available
from .protocol import DM_CHANNELS, Frame

if TYPE_CHECKING:
    from .simulated import SimulatedBench

__all__ = ["FrameKernel", "frame_kernel_reason"]

logger = logging.getLogger(__name__)

# Statuses of the kernel (its first return value).
DONE = 0
"""The frame is in the image buffer and the bench's state has moved on."""
NEED_REDUCE = 1
"""The held amplitudes stood still two frames: build their expansion (Python), then call again."""
NEED_POOLS = 2
"""The frame lights more pixels than the pools hold: top them up (Python), then call again."""
NOT_FINITE = 3
"""A mirror channel holds a value that is not finite."""

_HANDBACKS = 3
"""Calls of the kernel a frame may take: the first, then one after each hand-back (reduce, pools)."""

_SEQLOCK_PATIENCE_NS = 10_000_000
"""How long a channel may stay mid-write before it is read as it stands (ns): about what the
Python bench's 10 000 tries take. Counted in time, not tries: 10 000 compiled tries pass in
tens of microseconds, less than a writer preempted mid-write (the Python loop, at a
garbage collection) holds its channel, and a channel read so would be torn."""

# Compiled helpers the kernel calls, resolved when it compiles (globals, as numba needs).
_compiled_invert: Any = None
_compiled_product: Any = None
_compiled_barrier: Any = None
_compiled_generator_at: Any = None
_compiled_monotonic_ns: Any = None


def _read_channels(source, sequence, read, rows, own, disturbance, k):  # pragma: no cover - compiled
    """Read the channels into ``read`` (under their seqlock), the disturbance row for frame ``k`` into ``own``.

    Copied on into ``rows`` (the bench's) only when every value is finite, as
    :meth:`SimulatedBench.set_dm` refuses the others. Returns (finite, torn): torn when a
    channel stayed mid-write through every try (then read as it stands, as the Python
    bench does).
    """
    n_channels, n_modes = rows.shape
    torn = False
    for c in range(n_channels):
        if c == own:
            for m in range(n_modes):
                read[c, m] = 0.0
            if k < disturbance.shape[0]:
                read[c, 0] = disturbance[k, 0]
                read[c, 1] = disturbance[k, 1]
            continue
        consistent = False
        give_up = 0
        while True:
            _compiled_barrier()
            before = sequence[c]
            if before % 2 == 0:
                _compiled_barrier()
                for m in range(n_modes):
                    read[c, m] = source[c, m]
                _compiled_barrier()
                if sequence[c] == before:
                    consistent = True
                    break
            now = _compiled_monotonic_ns()
            if give_up == 0:
                give_up = now + _SEQLOCK_PATIENCE_NS
            elif now > give_up:
                break
        if not consistent:
            torn = True
            for m in range(n_modes):
                read[c, m] = source[c, m]
    for c in range(n_channels):
        for m in range(n_modes):
            if not math.isfinite(read[c, m]):
                return False, torn
    for c in range(n_channels):
        for m in range(n_modes):
            rows[c, m] = read[c, m]
    return True, torn


def _same(a, b, start):  # pragma: no cover - compiled
    """``a[start:] == b`` element by element (b holds the held amplitudes)."""
    for i in range(b.size):
        if a[start + i] != b[i]:
            return False
    return True


def _expose(source, sequence, read, rows, own, disturbance, k, scalars, position, target, mean_position,
            center, variables, basis, pairs, terms, reduced_basis, reduced_pairs, reduced_terms,
            reduced_for, last_held, flags, pixels, noise, tables, buffers, generator, read_noise,
            image):  # fmt: skip  # pragma: no cover - compiled
    """One frame (module docstring). Returns (status, counter, time, clipped, torn, held_changed).

    ``scalars``: counter, time, frame rate, mirror time constant, exposure, read-out time,
    largest command, photons per frame, read noise (0: none), full well (inf: none).
    ``flags``: [a reduced expansion exists, held amplitudes were seen last frame].
    ``generator``: the bench generator's addresses (:func:`ttlqg._native.generator_addresses`).
    """
    counter_before, time_s, rate, tau, exposure, readout, limit, photons, read_sigma, full_well = scalars
    finite, torn = _read_channels(source, sequence, read, rows, own, disturbance, k)
    if not finite:
        return NOT_FINITE, counter_before, time_s, False, torn, False
    n_channels, n_modes = rows.shape
    # dm_shape: the channels summed row by row, clipped.
    largest = 0.0
    for m in range(n_modes):
        total = rows[0, m]
        for c in range(1, n_channels):
            total += rows[c, m]
        target[m] = total
        largest = max(largest, abs(total))
    clipped = largest > limit
    for m in range(n_modes):
        target[m] = min(max(target[m], -limit), limit)
    # The mirror's lag over the frame (SimulatedBench.get_frame), not yet committed.
    counter = counter_before + 1
    start = counter / rate
    catch_up = math.exp(-(start - time_s) / tau) if start > time_s else 1.0
    decay = math.exp(-exposure / tau)
    average = tau / exposure * (1.0 - decay)
    for m in range(n_modes):
        lag = position[m] - target[m]
        if start > time_s:
            lag *= catch_up
        mean_position[m] = target[m] + lag * average
    # The expansion's offset a = mean position - centre; the held amplitudes are a[variables:].
    for m in range(n_modes):
        mean_position[m] -= center[m]
    a = mean_position
    has_reduced, has_last = flags[0] != 0, flags[1] != 0
    reduced = has_reduced and _same(a, reduced_for, variables)
    if not reduced and has_last and _same(a, last_held, variables):
        return NEED_REDUCE, counter_before, time_s, clipped, torn, False
    scale = photons
    if reduced:
        use_terms, use_basis, use_pairs, n = reduced_terms, reduced_basis, reduced_pairs, variables
    else:
        use_terms, use_basis, use_pairs, n = terms, basis, pairs, n_modes
    use_terms[0] = scale
    for i in range(n):
        use_terms[1 + i] = scale * a[i]
    for p in range(use_pairs.shape[1]):
        use_terms[n + 1 + p] = scale * (a[use_pairs[0, p]] * a[use_pairs[1, p]])
    _compiled_product(use_terms, use_basis, pixels)
    # Shot noise: the inversion with the pools drawn ahead (photons._invert).
    first, uniform, second, coarse_uniform = noise
    fine, coarse, limits = tables
    counts = image
    bright, bright_mean, extra, extra_mean, lit = buffers
    n_bright, n_extra, stopped = _compiled_invert(pixels, first, uniform, second, coarse_uniform, fine, coarse, limits,
                                                  counts, bright, bright_mean, extra, extra_mean, lit)  # fmt: skip
    if stopped < pixels.size:
        return NEED_POOLS, counter_before, time_s, clipped, torn, False
    # Committed from here: numpy's generator in the numpy path's order (bright pixels, then extras).
    rng = _compiled_generator_at(generator[0], generator[1], generator[2], generator[3], generator[4])
    for b in range(n_bright):
        counts[bright[b]] = np.float32(1.0) + np.float32(rng.poisson(bright_mean[b]))
    for e in range(n_extra):
        i = extra[e]
        counts[i] = np.float32(np.float64(counts[i]) + np.float64(1 + rng.poisson(extra_mean[e])))
    if read_sigma > 0:
        for i in range(counts.size):
            counts[i] += read_noise[i]
    if full_well < math.inf:
        well = np.float32(full_well)
        for i in range(counts.size):
            counts[i] = min(counts[i], well)
    held_changed = not (has_last and _same(a, last_held, variables))
    for m in range(n_modes):
        lag = position[m] - target[m]
        if start > time_s:
            lag *= catch_up
        position[m] = target[m] + lag * decay
        if m >= variables:
            last_held[m - variables] = a[m]
    flags[1] = 1
    return DONE, counter, start + exposure + readout, clipped, torn, held_changed


@cache
def _compiled_expose() -> Any:
    """The kernel compiled (cached on disk), or None without numba."""
    global _compiled_invert, _compiled_product, _compiled_barrier, _compiled_generator_at, _compiled_monotonic_ns
    compile_function = jit()
    if compile_function is None or not compiled_available():
        return None
    from .. import _native

    _compiled_barrier = _native.compiler_barrier
    _compiled_generator_at = _native.generator_at
    _compiled_monotonic_ns = _native.monotonic_ns
    _compiled_invert = _compiled_kernel()[1]
    _compiled_product = product_kernel()
    for name in ("_read_channels", "_same"):
        globals()[name] = compile_function(globals()[name])
    return compile_function(_expose)


def frame_kernel_reason(bench: SimulatedBench) -> str | None:
    """Why ``bench`` cannot have its frame compiled, or None when it can.

    Parameters
    ----------
    bench : SimulatedBench
        The bench.

    Returns
    -------
    str or None
        The reason: a Fourier image, numpy's shot noise, or no numba.
    """
    if bench.config.fidelity != "quadratic":
        return f"the {bench.config.fidelity} image is not compiled (only the quadratic one is)"
    if bench.shot_noise_sampler != "compiled":
        return "the shot noise is drawn by numpy (the compiled frame needs numba: pip install 'ttlqg[fast]')"
    if _compiled_expose() is None:
        return "numba is not installed (pip install 'ttlqg[fast]')"
    return None


class FrameKernel:
    """A quadratic bench's frames by the compiled kernel (module docstring), on the bench's own state.

    The bench's mirror position, clock, channel rows, noise pools and generator, and its
    expansion's held amplitudes are the ones the kernel reads and moves on, so numpy frames
    and compiled frames can alternate on one bench and give what either alone would.

    Parameters
    ----------
    bench : SimulatedBench
        A quadratic bench with the compiled shot noise (:func:`frame_kernel_reason` is None).

    Raises
    ------
    ParameterError
        When the bench cannot have a compiled frame (the reason).
    """

    def __init__(self, bench: SimulatedBench):
        reason = frame_kernel_reason(bench)
        if reason is not None:
            raise ParameterError(f"bench cannot compile its frame: {reason}")
        self._bench = bench
        self._kernel = _compiled_expose()
        quadratic = bench._quadratic
        noise = bench._shot_noise
        n_modes = len(bench.modes)
        self._quadratic = quadratic
        self._noise = noise
        self._variables = quadratic._variables
        self._pairs = np.ascontiguousarray(np.array(quadratic._pairs, dtype=np.int64).reshape(2, -1))
        self._reduced_pairs = np.ascontiguousarray(np.array(quadratic._reduced_pairs, dtype=np.int64).reshape(2, -1))
        self._target = np.empty(n_modes)
        self._mean_position = np.empty(n_modes)
        held = n_modes - self._variables
        self._reduced_for = np.zeros(held)
        self._last_held = np.zeros(held)
        self._flags = np.zeros(2, dtype=np.int8)
        self._reduced_tuple: tuple[float, ...] | None = None  # the expansion's state the arrays mirror
        self._last_tuple: tuple[float, ...] | None = None
        self._reduced_basis = quadratic._basis  # a placeholder of the right type while there is none
        self._read = np.empty_like(bench._channel_rows)  # the channels as read, before they are accepted
        self._own_sequence = np.zeros(len(bench._channel_rows), dtype=np.int64)  # the bench's rows: never mid-write
        self._no_disturbance = np.zeros((0, 2))
        self._buffers = (noise._bright, noise._bright_mean, noise._extra, noise._extra_mean, noise._lit)
        from .. import _native  # numba is there: the kernel compiled

        # The generator by its addresses, read once (passing the Generator cost 5.4 us a call).
        self._generator = np.array(_native.generator_addresses(noise.rng), dtype=np.uint64)

    def __getstate__(self) -> dict[str, Any]:
        # A copy or a pickle has a generator of its own: the addresses are this one's.
        state = self.__dict__.copy()
        del state["_generator"], state["_kernel"]
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        from .. import _native

        self.__dict__.update(state)
        self._kernel = _compiled_expose()
        self._generator = np.array(_native.generator_addresses(self._noise.rng), dtype=np.uint64)

    def frame(self) -> Frame:
        """The next frame from the bench's own channels: :meth:`SimulatedBench.get_frame`'s, compiled."""
        bench = self._bench
        return self.expose(bench._channel_rows, self._own_sequence)

    def expose(self, channels: NDArray, sequence: NDArray, own: int = -1, disturbance: NDArray | None = None,
               k: int = 0) -> Frame:  # fmt: skip
        """The next frame, its mirror channels read from ``channels`` under ``sequence``'s seqlock.

        Parameters
        ----------
        channels : ndarray, shape (n_channels, n_modes), float64
            The channels (a shared block's, :mod:`ttlqg.optics.shared_layout`), copied into
            the bench's own rows under their seqlock.
        sequence : ndarray, shape (n_channels,), int64
            Each channel's sequence word (odd while it is written).
        own : int, optional
            A channel the bench writes itself from ``disturbance`` instead (-1: none).
        disturbance : ndarray, shape (n, 2), optional
            Tip and tilt for channel ``own`` at frame ``k`` (zero from ``n`` on).
        k : int, optional
            Row of ``disturbance`` for this frame.

        Returns
        -------
        Frame
            As :meth:`SimulatedBench.get_frame` returns it.
        """
        bench, quadratic, noise = self._bench, self._quadratic, self._noise
        config = bench.config
        bench.prepare_noise()
        self._sync_held()
        disturbance = self._no_disturbance if disturbance is None else disturbance
        image = np.empty(bench.frame_shape, dtype=np.float32)
        counts = image.reshape(-1)
        pools = (noise._first, noise._uniform, noise._second, noise._coarse_uniform)
        for _ in range(_HANDBACKS):
            full_well = math.inf if config.full_well is None else float(config.full_well)
            scalars = (bench._counter, bench._time, float(config.frame_rate), float(config.dm_time_constant),
                       float(bench._exposure), float(config.readout_time), float(config.max_command),
                       float(config.source_flux * bench._exposure), float(config.read_noise), full_well)  # fmt: skip
            status, counter, time_s, clipped, torn, held_changed = self._kernel(
                channels, sequence, self._read, bench._channel_rows, own, disturbance, k, scalars, bench._position,
                self._target, self._mean_position, quadratic.center, self._variables, quadratic._basis,
                self._pairs, quadratic._monomials, self._reduced_basis, self._reduced_pairs,
                quadratic._reduced_monomials, self._reduced_for, self._last_held, self._flags, quadratic._pixels,
                pools, noise._tables, self._buffers, self._generator, bench._read_noise.reshape(-1), counts,
            )  # fmt: skip
            if torn:
                logger.warning("a mirror channel stayed mid-write; reading it as it stands")
            if status == DONE:
                break
            if status == NEED_REDUCE:  # the held amplitudes stood still: their expansion, as the numpy path builds it
                quadratic._reduce(tuple(self._mean_position[self._variables :].tolist()))
                self._sync_held()
            elif status == NEED_POOLS:  # more lit pixels than the pools hold: topped up as the numpy path tops them
                lit_count = _compiled_kernel()[0]
                n_lit, n_coarse = lit_count(quadratic._pixels, noise._first, np.float32(TABLE_LIMIT),
                                            np.float32(COARSE_LIMIT))  # fmt: skip
                pools = (noise._first, *noise._pools(n_lit), noise._coarse_pool(n_coarse))
            else:  # NOT_FINITE: refused with set_dm's own error
                for index, channel in enumerate(DM_CHANNELS):
                    bench.set_dm(channel, self._read[index])
                raise AssertionError("a channel that is not finite passed set_dm")  # pragma: no cover
        else:  # each hand-back is done once a frame: a kernel that asks again disagrees with its numpy path
            raise RuntimeError(f"the compiled frame asked for Python {_HANDBACKS} times in one frame (status {status})")
        noise.ready = False
        bench._noise_ready = False
        bench._counter, bench._time, bench.clipped = counter, time_s, bool(clipped)
        if held_changed:
            self._last_tuple = quadratic._last_held = tuple(self._last_held.tolist())
        start = counter / config.frame_rate
        return Frame(image, counter, round(start * 1e9), round(time_s * 1e9))

    def _sync_held(self) -> None:
        """Mirror the expansion's held amplitudes (tuples, as its numpy path keeps them) into the kernel's arrays.

        Only when they changed outside the kernel (a numpy frame, or :meth:`SimulatedBench.intensity`):
        an identity check a frame otherwise.
        """
        quadratic = self._quadratic
        if quadratic._reduced_for is not self._reduced_tuple:
            self._reduced_tuple = quadratic._reduced_for
            if quadratic._reduced_for is None:
                self._flags[0] = 0
                self._reduced_basis = quadratic._basis
            else:
                self._flags[0] = 1
                self._reduced_for[:] = quadratic._reduced_for
                self._reduced_basis = quadratic._reduced_basis
        if quadratic._last_held is not self._last_tuple:
            self._last_tuple = quadratic._last_held
            if quadratic._last_held is None:
                self._flags[1] = 0
            else:
                self._flags[1] = 1
                self._last_held[:] = quadratic._last_held
