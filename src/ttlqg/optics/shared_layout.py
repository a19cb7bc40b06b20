"""The shared-memory protocol of a bench, named: header words, driver states and the block's layout.

One module says what every word of the block means, beside the layout's version (as
ImageStreamIO's ``ImageStruct.h`` does for a CACAO stream). The bench process
(:mod:`ttlqg.optics.shared_bench`), the client (:class:`~ttlqg.optics.SharedMemoryOptics`),
the real-time experiment and a lab's own driver (``examples/shared_memory_driver.py``)
read and write the block only through these names. Any change to the words' meaning is
a new :data:`LAYOUT_VERSION`; a word given a meaning out of the reserved ones, where 0
says "not said" (as :attr:`Word.PRIORITY` to :attr:`Word.NOISE`), is not.

Layout, version 2 (little-endian, offsets in bytes)::

    0            int64[HEADER_WORDS] header, the words of :class:`Word`
    256          int64[n_channels] channel sequences (a seqlock per channel)
    256+8c       float64[n_channels, n_modes] mirror channels, in DM_CHANNELS order
    aligned 64   float32[ny, nx] the latest frame

A driver fills :attr:`Word.MAGIC` to :attr:`Word.N_CHANNELS` (magic last, so that a
client attaching sees a complete description), sets :attr:`Word.FRAME_COUNTER` to -1,
then :attr:`Word.STATE` to :attr:`DriverState.READY` once it can deliver frames on time
(after its warm-up); it publishes each frame under the sequence
(:attr:`Word.FRAME_SEQUENCE` odd, the image, the counter, times and notes, the sequence
even). Writers never share a channel: the flat, disturbance and correction writers each
own theirs, and the driver sums them, so no read-modify-write can race. Readers copy
under the sequence number and retry when it changed (a seqlock). Timestamps are
``time.monotonic_ns()``, one clock for every process on the machine.
"""

from __future__ import annotations

from enum import IntEnum

__all__ = ["Word", "DriverState", "MAGIC", "LAYOUT_VERSION", "HEADER_WORDS", "CHANNEL_SEQUENCE_OFFSET", "layout"]

MAGIC = 0x7474_6C71_6766_6173
"""The first header word of a ttlqg bench block ("ttlqgfas" in ASCII)."""

LAYOUT_VERSION = 2
"""The version of the layout this module describes (header word :attr:`Word.VERSION`)."""

HEADER_WORDS = 32
"""int64 words in the header (those :class:`Word` does not name are reserved, 0)."""

CHANNEL_SEQUENCE_OFFSET = 8 * HEADER_WORDS
"""Byte offset of the channel sequences, right after the header."""


class Word(IntEnum):
    """Index of each int64 header word."""

    MAGIC = 0
    """:data:`MAGIC`."""
    VERSION = 1
    """:data:`LAYOUT_VERSION`."""
    NY = 2
    """Frame rows."""
    NX = 3
    """Frame columns."""
    N_MODES = 4
    """Mirror modes per channel."""
    N_CHANNELS = 5
    """Mirror channels (``DM_CHANNELS``)."""
    FRAME_SEQUENCE = 6
    """The frame's seqlock: odd while a frame is being written."""
    FRAME_COUNTER = 7
    """The latest frame's number (-1 before the first)."""
    EXPOSURE_START = 8
    """The latest frame's exposure start (ns)."""
    FRAME_READY = 9
    """When the latest frame was published (ns)."""
    STOP = 10
    """Stop request: non-zero, the driver exits."""
    HEARTBEAT = 11
    """The driver's last sign of life (ns)."""
    COMPUTE = 12
    """The latest frame's computation time (ns), under the frame's sequence."""
    STATE = 13
    """The driver's :class:`DriverState`."""
    START_REQUEST = 14
    """Exposure start (ns) of frame 0 a client asks for; 0 until one does."""
    WAITS_FOR_START = 15
    """1: the driver waits for a start request before frame 0; 0: its camera runs freely
    (clients then start on a frame they choose)."""
    COST_P50 = 16
    """Frame cost measured warm by the driver (ns), median (0 where unknown)."""
    COST_P99 = 17
    """... 99th percentile."""
    COST_MAX = 18
    """... the longest."""
    NOISE_P99 = 19
    """The noise draw's 99th percentile (ns)."""
    SKIPPED = 20
    """Frames skipped just before the latest one."""
    NOTE = 21
    """Their note and the latest frame's (``Frame.note``: 1 bench slow, 2 host stall; 0 on time)."""
    COST_FRAMES = 22
    """Frames timed for the cost words."""
    PRIORITY = 23
    """The driver's ``SCHED_FIFO`` priority while it runs frames; 0: normal scheduling, or
    not said (a word that was reserved, so a driver that does not write it reads as 0)."""
    MEMORY_LOCKED = 24
    """1 when the driver's memory is locked (``mlockall``); 0 otherwise or not said."""
    NOISE = 25
    """The driver's latest noise draw's time when the latest frame was published (ns; 0 not
    said), beside :attr:`COMPUTE`, under the frame's sequence: the bench's own costs, per frame."""
    COST_STEADY = 26
    """The frame cost's steady 99th percentile (ns; 0 not said): the median of the 99th
    percentiles of consecutive blocks of the timed frames, which a transient stall in one
    block does not lift (:class:`ttlqg.optics.budget.FrameCost`)."""
    NOISE_STEADY = 27
    """... the noise draw's (ns; 0 not said)."""


class DriverState(IntEnum):
    """Values of :attr:`Word.STATE`."""

    STARTING = 0
    READY = 1
    RUNNING = 2
    FAILED = 3


COST_WORDS = slice(Word.COST_P50, Word.NOISE_P99 + 1)
"""The four frame-cost words, p50, p99, max and noise p99, as one slice."""
STEADY_WORDS = slice(Word.COST_STEADY, Word.NOISE_STEADY + 1)
"""The two steady-cost words, frame and noise, as one slice."""

DESCRIPTION_WORDS = slice(Word.MAGIC, Word.N_CHANNELS + 1)
"""Magic, version, ny, nx, n_modes, n_channels: what a client needs to attach."""


def layout(ny: int, nx: int, n_modes: int, n_channels: int) -> tuple[int, int, int]:
    """Byte offsets of the channel values and of the frame, and the block's total size.

    Parameters
    ----------
    ny, nx : int
        Frame rows and columns.
    n_modes : int
        Mirror modes per channel.
    n_channels : int
        Mirror channels.
    """
    channels = CHANNEL_SEQUENCE_OFFSET + 8 * n_channels
    frame = channels + 8 * n_channels * n_modes
    frame = (frame + 63) // 64 * 64
    return channels, frame, frame + 4 * ny * nx
