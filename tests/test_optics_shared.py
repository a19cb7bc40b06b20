"""The bench in its own process behind shared memory."""

from __future__ import annotations

import numpy as np
import pytest

import ttlqg as tt
from ttlqg import optics as op
from ttlqg.optics.shared import BenchProcessError, SharedMemoryOptics
from ttlqg.optics.shared_bench import SharedBench


def test_shared_bench_publishes_frames_and_sums_channels():
    with SharedBench(op.BenchConfig(seed=3)) as shared:
        cost = shared.wait_ready()
        assert 0 < cost.frame_p50 <= cost.frame_p99 <= cost.frame_max  # measured warm in the bench process
        # ... as it runs its frames: one a period for a second (100 at 100 Hz), with a steady p99.
        assert cost.n_frames == 100 and "paced at the frame rate" in cost.where
        assert 0 < cost.frame_steady <= cost.frame_max and 0 < cost.noise_steady
        start = shared.start()
        optics = shared.optics()
        assert isinstance(optics, op.Optics)
        frames = [optics.get_frame() for _ in range(6)]
        counters = [f.counter for f in frames]
        assert counters == sorted(set(counters))  # strictly increasing (gaps are dropped frames)
        starts = np.array([f.exposure_start_ns for f in frames])
        # Frame k exposed at the requested start plus k periods of the common clock.
        np.testing.assert_array_equal(starts - start, 10_000_000 * np.array(counters))
        assert all(f.ready_ns - f.exposure_start_ns >= 8_000_000 for f in frames)  # exposure + read-out
        # Two writers, two channels: the mirror is their sum, no read-modify-write.
        other = shared.optics()
        optics.set_dm("disturbance", [0.2, 0.0, 0.0, 0.0, 0.0])
        other.set_dm("correction", [-0.05, 0.1, 0.0, 0.0, 0.0])
        np.testing.assert_allclose(optics.dm_shape(), [0.15, 0.1, 0.0, 0.0, 0.0])
        before = optics.get_frame().image
        optics.set_dm("flat", [0.6, 0.0, 0.0, 0.0, 0.0])
        optics.get_frame()  # the frame exposed while the command arrived
        after = optics.get_frame().image
        assert np.abs(after - before).sum() > 0.3 * before.sum()  # the bench saw the mirror move
        name = shared.name
    assert not shared.alive()
    with pytest.raises(FileNotFoundError):
        SharedMemoryOptics(name, op.BenchConfig().modes, 1.0)  # the block is gone


def test_client_without_bench_times_out():
    with SharedBench(op.BenchConfig()) as shared:  # never started: no frame comes
        shared.wait_ready()
        optics = shared.optics(timeout=0.2)
        with pytest.raises(BenchProcessError, match="no new frame"):
            optics.get_frame()
        with pytest.raises(tt.ShapeError, match=r"command must have shape \(5,\)"):
            optics.set_dm("flat", [0.0, 0.0])
        # The control loop's fast path (a float64 vector of the right length) refuses
        # what the full check refuses, and leaves the channel as it was.
        optics.set_dm("correction", np.array([0.1, 0.0, 0.0, 0.0, 0.0]))
        for bad in (np.nan, np.inf, -np.inf):
            with pytest.raises(tt.NonFiniteError, match="command must be finite"):
                optics.set_dm("correction", np.array([0.0, 0.0, bad, 0.0, 0.0]))
        with pytest.raises(tt.ShapeError, match=r"command must have shape \(5,\)"):
            optics.set_dm("correction", np.zeros(6))
        with pytest.raises(tt.ParameterError, match="must be real"):
            optics.set_dm("correction", np.zeros(5, dtype=complex) + 1j)
        np.testing.assert_array_equal(optics.dm_channel("correction"), [0.1, 0.0, 0.0, 0.0, 0.0])


def test_bench_folds_the_disturbance_into_its_frames():
    """Frame k sees the disturbance of row k exactly: the bench process writes it at each exposure start."""
    config = op.BenchConfig(seed=5, pupil_pixels=24, detector_pixels=128)
    values = np.zeros((400, 2))
    values[3:, 0] = 0.3  # a step from frame 3 on
    with SharedBench(config, disturbance=values) as shared:
        shared.wait_ready()
        shared.start()
        optics = shared.optics()
        frames = {}
        while len(frames) < 6:
            frame = optics.get_frame()
            frames[frame.counter] = frame.image
    reference = op.SimulatedBench(config)
    flat = reference.intensity(np.zeros(5)).sum()
    stepped = reference.intensity(np.array([0.3, 0, 0, 0, 0])).sum()
    for counter, image in frames.items():
        total = image.sum() / (config.source_flux * config.exposure)
        expected = stepped if counter >= 3 else flat
        other = flat if counter >= 3 else stepped
        assert abs(total - expected) < abs(total - other), counter


def test_shared_bench_rejects_a_bad_disturbance_shape():
    with pytest.raises(tt.ShapeError, match=r"disturbance must have shape \(n, 2\)"):
        SharedBench(op.BenchConfig(), disturbance=np.zeros((10, 3)))


def test_the_layout_names_every_header_word_once_and_the_block_is_what_a_client_reads():
    from ttlqg.optics import shared_layout as layout

    words = [int(word) for word in layout.Word]
    assert words == list(range(len(words))) and len(words) <= layout.HEADER_WORDS  # one name per word, no gap
    assert layout.CHANNEL_SEQUENCE_OFFSET == 8 * layout.HEADER_WORDS
    channels, frame, size = layout.layout(160, 160, 5, 4)
    assert channels == layout.CHANNEL_SEQUENCE_OFFSET + 8 * 4 and frame % 64 == 0 and frame >= channels + 8 * 4 * 5
    assert size == frame + 4 * 160 * 160
    # A block described through the names alone is one the client attaches to.
    from multiprocessing import shared_memory

    block = shared_memory.SharedMemory(create=True, size=layout.layout(8, 8, 5, 4)[2])
    try:
        header = np.ndarray((layout.HEADER_WORDS,), dtype="<i8", buffer=block.buf)
        header[:] = 0
        header[layout.DESCRIPTION_WORDS] = [layout.MAGIC, layout.LAYOUT_VERSION, 8, 8, 5, 4]
        client = SharedMemoryOptics(block.name, ("tip", "tilt", "focus", "a1", "a2"), 1.0)
        assert client.frame_shape == (8, 8) and int(client.header[layout.Word.STATE]) == layout.DriverState.STARTING
        header[layout.Word.VERSION] = layout.LAYOUT_VERSION + 1
        with pytest.raises(tt.ShapeError, match="magic/version"):
            SharedMemoryOptics(block.name, ("tip", "tilt", "focus", "a1", "a2"), 1.0)
        client.close()
        del header
    finally:
        block.close()
        block.unlink()


def test_the_real_time_finiteness_check_refuses_every_non_finite_entry():
    """``sum_is_finite`` (the loop's and the shared mirror's check) is False for any NaN or infinity."""
    from ttlqg._validation import sum_is_finite

    for dtype in (np.float32, np.float64):
        assert sum_is_finite(np.zeros(5, dtype=dtype))
        assert sum_is_finite(np.full(20, np.finfo(np.float32).max, dtype=dtype))  # float32 cannot overflow it
        for bad in ([np.nan], [np.inf], [-np.inf], [np.inf, -np.inf]):
            values = np.zeros(5, dtype=dtype)
            values[1 : 1 + len(bad)] = bad
            assert not sum_is_finite(values)
    assert not sum_is_finite(np.array([1e308, 1e308]))  # an overflow: the callers then take the full check


def test_a_cost_probe_times_benches_as_the_bench_process_runs_them():
    """The probe's costs are paced measurements in its own process, for as many benches as asked."""
    from ttlqg.optics import CostProbe
    from ttlqg.optics.budget import fit_bench

    config = op.BenchConfig(pupil_pixels=16, detector_pixels=64, frame_rate=200.0, exposure=0.002, readout_time=0.001)
    with CostProbe(priority=None) as probe:
        cost = probe.measure(config)
        assert cost.n_frames == 200 and "own process" in cost.where and "normal scheduling" in cost.where
        assert 0 < cost.frame_steady <= cost.frame_max
        choice = fit_bench(config, measure=probe.measure)
        assert choice.config == config and "own process" in choice.describe()
    with pytest.raises(BenchProcessError, match="not running"):
        probe.measure(config)


def test_a_ctrl_c_that_reaches_the_bench_process_leaves_it_to_its_client():
    """SIGINT goes to the whole process group: the bench ignores it and delivers until its client stops it."""
    import os
    import signal

    with SharedBench(op.BenchConfig(pupil_pixels=16, detector_pixels=64, seed=3)) as shared:
        shared.wait_ready()
        shared.start()
        optics = shared.optics()
        first = optics.get_frame().counter
        os.kill(shared._process.pid, signal.SIGINT)
        later = [optics.get_frame().counter for _ in range(5)]
        assert shared.alive() and later[-1] > first
    assert shared.exitcode == 0  # stopped by its stop word, not by the signal
