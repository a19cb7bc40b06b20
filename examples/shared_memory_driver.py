"""A camera driver through shared memory
=====================================

An example camera-and-mirror driver that speaks ttlqg's shared-memory layout, in its own process.

A lab's driver does what this one does: create the shared block, describe itself in
the header, then publish each camera frame and read the mirror's channels. ttlqg's
real-time loop attaches to the block by name (``ttlqg.optics.SharedMemoryOptics``) and
never sees this process's objects. Here the "camera" renders images with ttlqg's
Fourier optics (standing in for light on a detector); the communication goes through
nothing but the layout named in ``ttlqg/optics/shared_layout.py`` (its words, states and
version, which this driver imports), written below with numpy alone.

The camera runs freely at ``--fs`` (``Word.WAITS_FOR_START`` is 0): frame ``k`` is exposed from
``t0 + k / fs`` for the configured exposure and published after the read-out; the mirror
shape it sees is the clipped sum of the four channels read at the exposure start.

Run: python examples/shared_memory_driver.py --name ttlqg_lab --config bench.json
(prints ``ready <name>`` once frames flow; stops when ``Word.STOP`` is set, or on SIGTERM).
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from multiprocessing import shared_memory

import numpy as np

from ttlqg.optics import BenchConfig, SimulatedBench  # the image source only: no ttlqg I/O
from ttlqg.optics.shared_layout import (  # the protocol's names: words, states, version, offsets
    CHANNEL_SEQUENCE_OFFSET,
    HEADER_WORDS,
    LAYOUT_VERSION,
    MAGIC,
    DriverState,
    Word,
    layout,
)

CHANNELS = 4  # flat, calibration, disturbance, correction


def read_channel(sequence: np.ndarray, values: np.ndarray, index: int) -> np.ndarray:
    """One channel under its seqlock (retry while a writer is in the middle of it)."""
    for _ in range(10_000):
        before = int(sequence[index])
        if before % 2 == 0:
            copy = values[index].copy()
            if int(sequence[index]) == before:
                return copy
    return values[index].copy()


def main(name: str, config: BenchConfig) -> None:
    bench = SimulatedBench(config)
    ny, nx = bench.frame_shape
    n_modes = len(config.modes)
    channels_at, frame_at, size = layout(ny, nx, n_modes, CHANNELS)
    block = shared_memory.SharedMemory(name=name, create=True, size=size)
    header = np.ndarray((HEADER_WORDS,), dtype="<i8", buffer=block.buf)
    sequence = np.ndarray((CHANNELS,), dtype="<i8", buffer=block.buf, offset=CHANNEL_SEQUENCE_OFFSET)
    channels = np.ndarray((CHANNELS, n_modes), dtype="<f8", buffer=block.buf, offset=channels_at)
    image = np.ndarray((ny, nx), dtype="<f4", buffer=block.buf, offset=frame_at)
    header[:] = 0
    sequence[:] = 0
    channels[:] = 0.0
    header[Word.NY], header[Word.NX], header[Word.N_MODES], header[Word.N_CHANNELS] = ny, nx, n_modes, CHANNELS
    header[Word.FRAME_COUNTER] = -1
    header[Word.WAITS_FOR_START] = 0  # free-running camera: no start request
    header[Word.VERSION] = LAYOUT_VERSION
    header[Word.MAGIC] = MAGIC  # last: a client attaching now sees a complete description
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(True))
    period = round(1e9 / config.frame_rate)
    readout = round(1e9 * (config.exposure + config.readout_time))
    for _ in range(5):  # warm the optics before declaring readiness
        bench.get_frame()
    bench.restart()
    t0 = time.monotonic_ns() + period
    header[Word.STATE] = DriverState.READY  # frames flow from t0 on
    print(f"ready {name}", flush=True)
    k = 0
    try:
        while not header[Word.STOP] and not stopping:
            start = t0 + k * period
            while time.monotonic_ns() < start:
                time.sleep(0.0002)
            shape = sum(read_channel(sequence, channels, i) for i in range(CHANNELS))
            bench.set_dm("flat", np.clip(shape, -config.max_command, config.max_command))
            frame = bench.get_frame()
            while time.monotonic_ns() < start + readout:
                time.sleep(0.0002)
            header[Word.FRAME_SEQUENCE] += 1  # odd: frame being written
            image[:] = frame.image
            header[Word.FRAME_COUNTER], header[Word.EXPOSURE_START] = k, start
            header[Word.FRAME_READY] = time.monotonic_ns()
            header[Word.SKIPPED], header[Word.NOTE] = 0, 0
            header[Word.FRAME_SEQUENCE] += 1
            header[Word.HEARTBEAT] = time.monotonic_ns()
            header[Word.STATE] = DriverState.RUNNING
            late = time.monotonic_ns() - (t0 + (k + 1) * period)
            k = k + 1 if late <= 0 else (time.monotonic_ns() - t0) // period + 1  # a late camera skips
    finally:
        del header, sequence, channels, image
        block.close()
        block.unlink()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--name", required=True, help="name of the shared block to create")
    parser.add_argument("--config", default=None, help="BenchConfig JSON of the simulated optics")
    arguments = parser.parse_args()
    try:
        main(arguments.name, BenchConfig() if arguments.config is None else BenchConfig.load(arguments.config))
    except FileExistsError:
        print(f"error: a shared block named {arguments.name!r} exists already", file=sys.stderr)
        sys.exit(2)
