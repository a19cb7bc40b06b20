"""The shared-memory layout a bench publishes frames through, and the client that reads it.

:class:`~ttlqg.optics.shared_bench.SharedBench` runs the simulated bench behind it in its
own process.

One :class:`multiprocessing.shared_memory.SharedMemory` block holds everything; any
process that knows its name attaches with :class:`SharedMemoryOptics` (an
:class:`~ttlqg.optics.Optics`). A lab feeds the same layout from its own camera
driver and reads the mirror channels from it (``examples/shared_memory_driver.py`` is
such a driver, in its own process, reaching ttlqg through nothing but this layout).

The layout, its header words and the driver's states are named in
:mod:`ttlqg.optics.shared_layout`, with its version.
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
from .shared_layout import CHANNEL_SEQUENCE_OFFSET, HEADER_WORDS, LAYOUT_VERSION, MAGIC, Word, layout

__all__ = ["SharedMemoryOptics", "BenchProcessError", "MAGIC", "LAYOUT_VERSION"]

logger = logging.getLogger(__name__)


class BenchProcessError(TtlqgError, RuntimeError):
    """The bench process died, or no frame arrived in time."""


class _Views:
    """numpy views on a shared block (header, channel sequences, channels, frame)."""

    def __init__(self, block: shared_memory.SharedMemory, ny: int, nx: int, n_modes: int, n_channels: int):
        channels, frame, size = layout(ny, nx, n_modes, n_channels)
        if block.size < size:
            raise ShapeError(f"shared block {block.name!r} holds {block.size} bytes, the layout needs {size}")
        buffer = block.buf
        self.header = np.ndarray((HEADER_WORDS,), dtype="<i8", buffer=buffer, offset=0)
        self.channel_seq = np.ndarray((n_channels,), dtype="<i8", buffer=buffer, offset=CHANNEL_SEQUENCE_OFFSET)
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
    monotonic_clock : bool
        True: the frames' times are ``time.monotonic_ns()`` (the layout says so), so a
        client can tell a frame exposed before its last mirror command from one after
        (:func:`~ttlqg.optics.average_frames` does).
    """

    monotonic_clock = True

    def __init__(
        self, name: str, modes: tuple[str, ...], max_command: float, *, timeout: float = 2.0, spin: bool = False
    ):
        self._block = shared_memory.SharedMemory(name=name)
        header = np.ndarray((HEADER_WORDS,), dtype="<i8", buffer=self._block.buf)
        if int(header[Word.MAGIC]) != MAGIC or int(header[Word.VERSION]) != LAYOUT_VERSION:
            raise ShapeError(f"shared block {name!r} is not a ttlqg bench (magic/version mismatch)")
        ny, nx, n_modes, n_channels = (int(header[w]) for w in (Word.NY, Word.NX, Word.N_MODES, Word.N_CHANNELS))
        if n_modes != len(modes):
            raise ShapeError(f"modes must have {n_modes} entries to match the block, got {len(modes)}")
        self._views = _Views(self._block, ny, nx, n_modes, n_channels)
        self._modes = tuple(modes)
        self._shape = (len(self._modes),)  # a command's
        self._max_command = float(max_command)
        self._timeout = check.positive(timeout, "timeout")
        self._last_counter = int(self._views.header[Word.FRAME_COUNTER])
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
        values = command
        # The control loop's case, checked cheaply (it writes every frame): a float64
        # vector of the right length whose sum is finite. Anything else (an overflowing
        # sum included) takes the full check.
        if not (
            type(values) is np.ndarray
            and values.dtype == np.float64
            and values.shape == self._shape
            and check.sum_is_finite(values)
        ):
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
        # The words as plain ints, looked up once: this loop polls at the frame rate.
        counter_word, sequence_word = int(Word.FRAME_COUNTER), int(Word.FRAME_SEQUENCE)
        start_word, ready_word = int(Word.EXPOSURE_START), int(Word.FRAME_READY)
        skipped_word, note_word = int(Word.SKIPPED), int(Word.NOTE)
        compute_word, noise_word = int(Word.COMPUTE), int(Word.NOISE)
        while True:
            if int(header[counter_word]) > self._last_counter:
                before = int(header[sequence_word])
                if before % 2 == 0:
                    image = self._views.frame.copy()
                    counter, start, ready = int(header[counter_word]), int(header[start_word]), int(header[ready_word])
                    skipped, note = int(header[skipped_word]), int(header[note_word])
                    compute, noise = int(header[compute_word]), int(header[noise_word])
                    if int(header[sequence_word]) == before:
                        self._last_counter = counter
                        return Frame(image, counter, start, ready, skipped, note, compute, noise)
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
    def timeout(self) -> float:
        """Seconds :meth:`get_frame` waits for a new frame before raising."""
        return self._timeout

    @property
    def spins(self) -> bool:
        """True: frames are waited for by pure spinning (``spin=True``)."""
        return self._spin

    @property
    def last_counter(self) -> int:
        """The counter of the last frame returned (a newer one is the next :meth:`get_frame`'s)."""
        return self._last_counter

    @last_counter.setter
    def last_counter(self, counter: int) -> None:
        self._last_counter = int(counter)

    def layout_arrays(self) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """The block's live arrays, for a compiled reader (:mod:`ttlqg.realtime.compiled`).

        Returns
        -------
        tuple of ndarray
            The header words (int64), the channel sequences (int64), the mirror channels
            (float64, ``(n_channels, n_modes)``) and the frame (float32, flattened).
        """
        views = self._views
        return views.header, views.channel_seq, views.channels, views.frame.reshape(-1)

    @property
    def header(self) -> NDArray:
        """The block's int64 header words (:class:`~ttlqg.optics.shared_layout.Word`), a live view."""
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
