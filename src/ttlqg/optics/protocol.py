"""The hardware interface: what the real-time runner needs from a camera and a mirror.

A lab implements :class:`Optics` once for its own camera and deformable mirror; the
simulated bench implements it too, so everything above runs unchanged on either.

Deformable-mirror commands are modal: one value per Zernike mode in ``modes``, in the
bench's command units (radians RMS of wavefront phase for the simulated bench).
Several *channels* (``"flat"``, ``"disturbance"``, ``"correction"``, ...) are summed
into the mirror's shape, so independent writers never read-modify-write each other's
values.

An implementation whose frame times are the host's ``time.monotonic_ns()`` may say so
with a class attribute ``monotonic_clock = True`` (optional, so not part of the
protocol's checked members): averaging then drops every frame exposed before the
mirror command it follows, however late the caller reads
(:func:`~ttlqg.optics.average_frames`).
"""

from __future__ import annotations

from typing import NamedTuple, Protocol, runtime_checkable

from numpy.typing import ArrayLike, NDArray

__all__ = ["Frame", "Optics", "DM_CHANNELS", "NOTE_BENCH_SLOW", "NOTE_HOST_STALL"]

DM_CHANNELS = ("flat", "calibration", "disturbance", "correction")
"""Channels every implementation accepts; their sum is the commanded mirror shape."""


class Frame(NamedTuple):
    """One camera frame.

    Attributes
    ----------
    image : ndarray, shape (ny, nx)
        Detector image in photo-electrons (float32 or float64).
    counter : int
        Frame number, increasing by one per frame (a gap means a frame was missed).
    exposure_start_ns : int
        Start of the exposure, nanoseconds on the bench's clock.
    ready_ns : int
        When the image became available, nanoseconds on the same clock.
    skipped : int, optional
        Frames the camera did not deliver just before this one (0 when unknown).
    note : int, optional
        What the camera says of this frame and of the ones it skipped: a sum of
        :data:`NOTE_BENCH_SLOW` and :data:`NOTE_HOST_STALL` (0: on time, or unknown).
    compute_ns, noise_ns : int, optional
        What the camera spent computing this frame and on its latest noise draw, ns (the
        simulated bench says; 0: not said). The real-time telemetry keeps them, so that a
        drop blamed on the bench can be checked against its own costs.
    """

    image: NDArray
    counter: int
    exposure_start_ns: int
    ready_ns: int
    skipped: int = 0
    note: int = 0
    compute_ns: int = 0
    noise_ns: int = 0


NOTE_BENCH_SLOW = 1
"""Frame note: the camera (simulated bench) was late through its own computation."""
NOTE_HOST_STALL = 2
"""Frame note: the camera's process lost its CPU for longer than its slack (a host stall)."""


@runtime_checkable
class Optics(Protocol):
    """A camera and a modal deformable mirror."""

    @property
    def modes(self) -> tuple[str, ...]:
        """Names of the mirror's modes, in command order."""

    @property
    def frame_shape(self) -> tuple[int, int]:
        """Shape of every image."""

    @property
    def max_command(self) -> float:
        """Largest absolute command per mode (commands beyond it are clipped)."""

    @property
    def exposure(self) -> float:
        """Exposure time in seconds."""

    @exposure.setter
    def exposure(self, seconds: float) -> None: ...

    def get_frame(self) -> Frame:
        """Wait for and return the next frame."""

    def set_dm(self, channel: str, command: ArrayLike) -> None:
        """Set one channel of the mirror (one value per mode)."""

    def dm_channel(self, channel: str) -> NDArray:
        """The current value of one channel."""

    def dm_shape(self) -> NDArray:
        """The commanded mirror shape: the clipped sum of all channels."""

