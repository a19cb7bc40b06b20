"""The bench in its own process, publishing frames through shared memory.

One :class:`multiprocessing.shared_memory.SharedMemory` block holds everything; any
process that knows its name attaches with :class:`SharedMemoryOptics` (an
:class:`~ttlqg.optics.Optics`). A lab can feed the same layout from its own camera
driver and read the mirror channels from it.

Memory layout (little-endian, offsets in bytes; ``H = 16`` int64 header words)::

    0            int64[16] header:
                   0 magic (0x7474_6C71_6766_6173)   1 layout version (1)
                   2 ny   3 nx   4 n_modes   5 n_channels
                   6 frame sequence (seqlock: odd while a frame is being written)
                   7 frame counter   8 exposure start (ns)   9 frame ready (ns)
                  10 stop request (non-zero: the bench process exits)
                  11 bench process heartbeat (ns)   12 last frame's computation (ns)
                  13-15 reserved
    128          int64[n_channels] channel sequences (seqlock per channel)
    128+8c       float64[n_channels, n_modes] mirror channels, in DM_CHANNELS order
    aligned 64   float32[ny, nx] the latest frame

Writers never share a channel: the flat, disturbance and correction processes each
own theirs, and the bench sums them, so no read-modify-write can race. Readers copy
under the sequence number and retry when it changed (a seqlock). Timestamps are
``time.monotonic_ns()``, one clock for every process on the machine.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import time
from multiprocessing import shared_memory

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import _validation as check
from .._deadline import sleep_then_spin
from ..errors import ParameterError, ShapeError, TtlqgError
from .config import BenchConfig
from .protocol import DM_CHANNELS, Frame

__all__ = ["SharedBench", "SharedMemoryOptics", "BenchProcessError", "MAGIC", "LAYOUT_VERSION"]

logger = logging.getLogger(__name__)

MAGIC = 0x7474_6C71_6766_6173
LAYOUT_VERSION = 1
_HEADER_WORDS = 16
_CHANNEL_SEQ_OFFSET = 8 * _HEADER_WORDS


class BenchProcessError(TtlqgError, RuntimeError):
    """The bench process died, or no frame arrived in time."""


def _layout(ny: int, nx: int, n_modes: int, n_channels: int) -> tuple[int, int, int]:
    """Offsets of the channel values and of the frame, and the total size."""
    channels = _CHANNEL_SEQ_OFFSET + 8 * n_channels
    frame = channels + 8 * n_channels * n_modes
    frame = (frame + 63) // 64 * 64
    return channels, frame, frame + 4 * ny * nx


class _Views:
    """numpy views on a shared block (header, channel sequences, channels, frame)."""

    def __init__(self, block: shared_memory.SharedMemory, ny: int, nx: int, n_modes: int, n_channels: int):
        channels, frame, size = _layout(ny, nx, n_modes, n_channels)
        if block.size < size:
            raise ShapeError(f"shared block {block.name!r} holds {block.size} bytes, the layout needs {size}")
        buffer = block.buf
        self.header = np.ndarray((_HEADER_WORDS,), dtype="<i8", buffer=buffer, offset=0)
        self.channel_seq = np.ndarray((n_channels,), dtype="<i8", buffer=buffer, offset=_CHANNEL_SEQ_OFFSET)
        self.channels = np.ndarray((n_channels, n_modes), dtype="<f8", buffer=buffer, offset=channels)
        self.frame = np.ndarray((ny, nx), dtype="<f4", buffer=buffer, offset=frame)


class SharedMemoryOptics:
    """:class:`~ttlqg.optics.Optics` on a shared block written by a bench process.

    Parameters
    ----------
    name : str
        Name of the shared-memory block.
    modes : tuple of str
        Mirror modes (their count must match the block).
    max_command : float
        Actuator range per mode.
    timeout : float, optional
        Seconds :meth:`get_frame` waits for a new frame before raising.
    spin : bool, optional
        Wait for frames by pure spinning (lowest latency, one core busy) instead of
        0.2 ms sleeps.

    Attributes
    ----------
    spin_window : float
        Seconds at the start of each :meth:`get_frame` spent polling without sleeping
        (default 0): a caller that wakes just before a frame is due sets it to catch the
        frame within microseconds instead of a sleep's overshoot, then sleeps if the
        frame is late.
    """

    def __init__(
        self, name: str, modes: tuple[str, ...], max_command: float, *, timeout: float = 2.0, spin: bool = False
    ):
        self._block = shared_memory.SharedMemory(name=name)
        header = np.ndarray((_HEADER_WORDS,), dtype="<i8", buffer=self._block.buf)
        if int(header[0]) != MAGIC or int(header[1]) != LAYOUT_VERSION:
            raise ShapeError(f"shared block {name!r} is not a ttlqg bench (magic/version mismatch)")
        ny, nx, n_modes, n_channels = (int(v) for v in header[2:6])
        if n_modes != len(modes):
            raise ShapeError(f"modes must have {n_modes} entries to match the block, got {len(modes)}")
        self._views = _Views(self._block, ny, nx, n_modes, n_channels)
        self._modes = tuple(modes)
        self._max_command = float(max_command)
        self._timeout = check.positive(timeout, "timeout")
        self._last_counter = int(self._views.header[7])
        self._exposure = float("nan")
        self._spin = bool(spin)
        self._poll = 0.0002  # seconds between polls when not spinning
        self.spin_window = 0.0

    @property
    def modes(self) -> tuple[str, ...]:
        """Mirror modes."""
        return self._modes

    @property
    def frame_shape(self) -> tuple[int, int]:
        """Image shape."""
        return self._views.frame.shape

    @property
    def max_command(self) -> float:
        """Actuator range per mode."""
        return self._max_command

    @property
    def exposure(self) -> float:
        """Exposure time in seconds (set on the bench side)."""
        return self._exposure

    @exposure.setter
    def exposure(self, seconds: float) -> None:
        raise ParameterError("the exposure of a shared bench is set in its configuration, not by a client")

    def set_dm(self, channel: str, command: ArrayLike) -> None:
        """Write one channel under its sequence number."""
        index = self._channel_index(channel)
        values = check.as_finite(command, "command").reshape(-1)
        if values.size != len(self._modes):
            raise ShapeError(f"command must have shape ({len(self._modes)},), got {np.shape(command)}")
        sequence = self._views.channel_seq
        # Odd while writing. Taking over from a writer that died mid-write (its number
        # left odd) stays odd here and ends even, so readers recover.
        start = int(sequence[index]) | 1
        sequence[index] = start
        self._views.channels[index] = values
        sequence[index] = start + 1

    def dm_channel(self, channel: str) -> NDArray:
        """A consistent copy of one channel."""
        index = self._channel_index(channel)
        return _read_channel(self._views, index)

    def dm_shape(self) -> NDArray:
        """The clipped sum of every channel."""
        total = sum(_read_channel(self._views, i) for i in range(len(DM_CHANNELS)))
        return np.clip(total, -self._max_command, self._max_command)

    def get_frame(self) -> Frame:
        """Wait for a frame newer than the last one returned and copy it out."""
        now = time.monotonic()
        deadline = now + self._timeout
        spin_until = now + self.spin_window
        header = self._views.header
        while True:
            if int(header[7]) > self._last_counter:
                before = int(header[6])
                if before % 2 == 0:
                    image = self._views.frame.copy()
                    counter, start, ready = int(header[7]), int(header[8]), int(header[9])
                    if int(header[6]) == before:
                        self._last_counter = counter
                        return Frame(image, counter, start, ready)
            now = time.monotonic()
            if now > deadline:
                raise BenchProcessError(f"no new frame within {self._timeout:g} s: is the bench process running?")
            if not self._spin and now > spin_until:
                time.sleep(self._poll)

    def close(self) -> None:
        """Detach from the block (does not remove it)."""
        self._views = None  # release the views before closing the mapping
        self._block.close()

    def _channel_index(self, channel: str) -> int:
        if channel not in DM_CHANNELS:
            raise ParameterError(f"channel must be one of {DM_CHANNELS}, got {channel!r}")
        return DM_CHANNELS.index(channel)


def _read_channel(views: _Views, index: int) -> NDArray:
    for _ in range(10_000):
        before = int(views.channel_seq[index])
        if before % 2 == 0:
            values = views.channels[index].copy()
            if int(views.channel_seq[index]) == before:
                return values
    # A writer that died mid-write leaves its sequence odd: use the values as they stand
    # rather than stopping the bench (the writer is gone; nothing will change them).
    logger.warning("channel %r stayed mid-write; reading it as it stands", DM_CHANNELS[index])
    return views.channels[index].copy()


def _bench_main(name: str, config_dict: dict, start_ns: int, cpu: int | None = None) -> None:
    """Body of the bench process: one frame per period on the common clock."""
    from .simulated import SimulatedBench

    _pin(cpu)
    config = BenchConfig.from_dict(config_dict)
    bench = SimulatedBench(config)
    block = shared_memory.SharedMemory(name=name)
    ny, nx = bench.frame_shape
    views = _Views(block, ny, nx, len(config.modes), len(DM_CHANNELS))
    period = round(1e9 / config.frame_rate)
    exposure = round(1e9 * config.exposure)
    readout = round(1e9 * (config.exposure + config.readout_time))
    ready_by = readout + (period - readout) // 2  # latest useful image, from its exposure start
    # The simulated bench is the heavy process: it spins between frames to keep its core.
    # (On this kind of VM a frame computed right after a sleep takes 20-80% longer than
    # one computed on a busy core; the light control and disturbance loops sleep instead.)
    margin = period
    # Before the common start: one propagation so the FFT plans and buffers exist (the
    # first frame computed cold came 2-5 ms late and was dropped), and frame 0's noise.
    bench.intensity(np.zeros(len(config.modes)))
    bench.prepare_noise()

    def draw_noise() -> int:
        """Draw the next frame's noise; return how long it took (ns)."""
        started = time.monotonic_ns()
        bench.prepare_noise()
        return time.monotonic_ns() - started

    noise_ns = 0  # measured at each draw
    try:
        k = 0
        while not views.header[10]:
            exposure_start = start_ns + k * period
            sleep_then_spin(exposure_start, margin)
            for index, channel in enumerate(DM_CHANNELS):
                bench.set_dm(channel, _read_channel(views, index))
            computing = time.monotonic_ns()
            frame = bench.get_frame()  # its own clock runs in step: frame k at k / frame_rate
            done = time.monotonic_ns()
            compute_ns = done - computing
            views.header[12] = compute_ns
            # The next frame's image-independent noise, while this one waits for its
            # read-out time, if it fits twice over; after publishing otherwise (there it
            # eats into the gap before the next exposure, which it can overrun).
            drawn = done + 2 * noise_ns < exposure_start + readout
            if drawn:
                noise_ns = draw_noise()
            sleep_then_spin(exposure_start + readout, margin)
            header = views.header
            header[6] += 1
            views.frame[:] = frame.image
            header[7], header[8], header[9] = k, exposure_start, time.monotonic_ns()
            header[6] += 1
            header[11] = time.monotonic_ns()
            if not drawn:
                noise_ns = draw_noise()
            k += 1
            # Late for the next exposure start: still read the mirror and deliver that frame
            # if, computed as long as the last one, it is ready within half the loop's slack
            # (the mirror channels do not change before its exposure ends, but for a late
            # command, whose frame the loop drops anyway); otherwise skip to the next frame
            # boundary, or a bench whose frames take most of the read-out time never catches up.
            now = time.monotonic_ns()
            late = now - (start_ns + k * period)
            if late > 0 and (late + compute_ns > ready_by or late > exposure):
                k = (now - start_ns) // period + 1
    finally:
        del views
        block.close()


def _pin(cpu: int | None) -> None:
    """Pin the calling process to one CPU where the OS allows (Linux); a no-op otherwise."""
    if cpu is not None and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {cpu})
        except OSError as error:
            logger.warning("could not pin to CPU %d: %s", cpu, error)


class SharedBench:
    """Run a simulated bench in its own process behind shared memory (a context manager).

    Parameters
    ----------
    config : BenchConfig, optional
        The bench.
    start_delay : float, optional
        Seconds between start-up and the first exposure (the common start time).
    cpu : int, optional
        Pin the bench process to this CPU (Linux), away from the control loop's.

    Examples
    --------
    >>> with SharedBench() as shared:          # doctest: +SKIP
    ...     optics = shared.optics()
    ...     frame = optics.get_frame()
    """

    def __init__(self, config: BenchConfig | None = None, *, start_delay: float = 1.0, cpu: int | None = None):
        self.config = config or BenchConfig()
        self.start_delay = check.positive(start_delay, "start_delay")
        self.cpu = cpu
        self._block: shared_memory.SharedMemory | None = None
        self._process: multiprocessing.process.BaseProcess | None = None
        self._clients: list[SharedMemoryOptics] = []

    @property
    def name(self) -> str:
        """Name of the shared block."""
        if self._block is None:
            raise BenchProcessError("the shared bench is not running")
        return self._block.name

    def __enter__(self) -> SharedBench:
        c = self.config
        ny = nx = c.detector_pixels
        _, _, size = _layout(ny, nx, len(c.modes), len(DM_CHANNELS))
        self._block = shared_memory.SharedMemory(create=True, size=size)
        views = _Views(self._block, ny, nx, len(c.modes), len(DM_CHANNELS))
        views.header[:] = 0
        views.header[:6] = [MAGIC, LAYOUT_VERSION, ny, nx, len(c.modes), len(DM_CHANNELS)]
        views.header[7] = -1
        views.channel_seq[:] = 0
        views.channels[:] = 0.0
        del views
        start_ns = time.monotonic_ns() + round(self.start_delay * 1e9)
        self.start_ns = start_ns
        context = multiprocessing.get_context("spawn")
        self._process = context.Process(
            target=_bench_main,
            args=(self._block.name, c.to_dict(), start_ns, self.cpu),
            name="ttlqg-bench",
            daemon=True,
        )
        self._process.start()
        return self

    def optics(self, *, timeout: float | None = None, spin: bool = False) -> SharedMemoryOptics:
        """A client attached to the running bench."""
        wait = timeout if timeout is not None else self.start_delay + 5.0
        client = SharedMemoryOptics(self.name, self.config.modes, self.config.max_command, timeout=wait, spin=spin)
        client._exposure = self.config.exposure
        self._clients.append(client)
        return client

    @property
    def exitcode(self) -> int | None:
        """The bench process's exit code: None while it runs, negative for a signal."""
        return None if self._process is None else self._process.exitcode

    def alive(self) -> bool:
        """True while the bench process runs."""
        return self._process is not None and self._process.is_alive()

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the bench process, detach every client and remove the shared block."""
        if self._block is None:
            return
        header = np.ndarray((_HEADER_WORDS,), dtype="<i8", buffer=self._block.buf)
        header[10] = 1
        del header
        if self._process is not None:
            self._process.join(timeout=5.0)
            if self._process.is_alive():
                logger.warning("bench process did not stop in 5 s; terminating it")
                self._process.terminate()
                self._process.join(timeout=2.0)
        for client in self._clients:
            client.close()
        self._clients.clear()
        self._block.close()
        self._block.unlink()
        self._block = None
