"""The shared-memory layout a bench publishes frames through, and the client that reads it.

:class:`~ttlqg.optics.shared_bench.SharedBench` runs the simulated bench behind it in its
own process.

One :class:`multiprocessing.shared_memory.SharedMemory` block holds everything; any
process that knows its name attaches with :class:`SharedMemoryOptics` (an
:class:`~ttlqg.optics.Optics`). A lab feeds the same layout from its own camera
driver and reads the mirror channels from it (``examples/shared_memory_driver.py`` is
such a driver, in its own process, reaching ttlqg through nothing but this layout).

Memory layout, version 2 (little-endian, offsets in bytes; ``H = 32`` int64 header words)::

    0            int64[32] header:
                   0 magic (0x7474_6C71_6766_6173)   1 layout version (2)
                   2 ny   3 nx   4 n_modes   5 n_channels
                   6 frame sequence (seqlock: odd while a frame is being written)
                   7 frame counter   8 exposure start (ns)   9 frame ready (ns)
                  10 stop request (non-zero: the driver exits)
                  11 driver heartbeat (ns)   12 last frame's computation (ns)
                  13 driver state: 0 starting, 1 ready, 2 running, 3 failed
                  14 start request: exposure start (ns) of frame 0, 0 until a client sets it
                  15 1 if the driver waits for a start request before frame 0,
                     0 if its camera runs freely (clients then start on a frame they choose)
                  16-19 frame cost measured warm by the driver (ns): p50, p99, max, noise p99
                     (0 where unknown)
                  20 frames skipped just before the latest one   21 their note and the
                     latest frame's (Frame.note: 1 bench slow, 2 host stall; 0 on time)
                  22 frames timed for words 16-19   23-31 reserved (0)
    256          int64[n_channels] channel sequences (seqlock per channel)
    256+8c       float64[n_channels, n_modes] mirror channels, in DM_CHANNELS order
    aligned 64   float32[ny, nx] the latest frame

A driver fills words 0-5, sets 7 to -1, then 13 to 1 once it can deliver frames on
time (after its warm-up); it publishes each frame under the sequence (6 odd, image,
7-9 and 20-21, 6 even). Writers never share a channel: the flat, disturbance and
correction writers each own theirs, and the driver sums them, so no read-modify-write
can race. Readers copy under the sequence number and retry when it changed (a seqlock).
Timestamps are ``time.monotonic_ns()``, one clock for every process on the machine.
"""

from __future__ import annotations

import logging
import time
from multiprocessing import shared_memory

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .. import _validation as check
from ..errors import ParameterError, ShapeError, TtlqgError
from .protocol import DM_CHANNELS, Frame

__all__ = ["SharedMemoryOptics", "BenchProcessError", "MAGIC", "LAYOUT_VERSION"]

logger = logging.getLogger(__name__)

MAGIC = 0x7474_6C71_6766_6173
LAYOUT_VERSION = 2
_HEADER_WORDS = 32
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
    poll_interval : float
        Seconds slept between polls after the spin window, when not spinning (default
        0.2 ms; a real-time run sets it from the frame rate).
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
        self.poll_interval = 0.0002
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
                    skipped, note = int(header[20]), int(header[21])
                    if int(header[6]) == before:
                        self._last_counter = counter
                        return Frame(image, counter, start, ready, skipped, note)
            now = time.monotonic()
            if now > deadline:
                raise BenchProcessError(f"no new frame within {self._timeout:g} s: is the bench process running?")
            if not self._spin and now > spin_until:
                time.sleep(self.poll_interval)

    @property
    def name(self) -> str:
        """Name of the shared block."""
        return self._block.name

    @property
    def header(self) -> NDArray:
        """The block's int64 header words (module docstring), a live view."""
        return self._views.header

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
