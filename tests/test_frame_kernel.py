"""The quadratic bench's compiled frame against its numpy path: the same frames, bit for bit.

Every test drives two benches built alike, one computing its frames in the compiled
kernel (:mod:`ttlqg.optics.frame_kernel`) and one in numpy, through the same commands,
and asserts equal images, counters, times, mirror positions and clip flags; each
exercises one of the kernel's branches (held amplitudes that change and settle, pools
topped up, bright pixels and second arrivals, saturation, read noise off, a channel read
from a shared block mid-write, the bench's own disturbance channel, a channel that is
not finite).
"""

from __future__ import annotations

import copy
import logging
import pickle
import resource
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from ttlqg import _deadline
from ttlqg.errors import NonFiniteError, ParameterError
from ttlqg.optics import BenchConfig, SimulatedBench, frame_kernel, photons
from ttlqg.optics.protocol import DM_CHANNELS

pytest.importorskip("numba")

CONFIG = BenchConfig(pupil_pixels=16, detector_pixels=32, fidelity="quadratic", frame_rate=8000.0,
                     exposure=1e-4, readout_time=6.25e-6, dm_time_constant=1.25e-5, source_flux=1e10)  # fmt: skip
"""The loop ladder's 8 kHz bench (benchmarks/loop_rates.py): bright pixels and second arrivals every frame."""


def pair(config: BenchConfig) -> tuple[SimulatedBench, SimulatedBench]:
    compiled, numpy_path = SimulatedBench(config, compiled_frame=True), SimulatedBench(config, compiled_frame=False)
    assert compiled.frame_kernel is not None and numpy_path.frame_kernel is None
    return compiled, numpy_path


def assert_same(compiled: SimulatedBench, numpy_path: SimulatedBench) -> None:
    first, second = compiled.get_frame(), numpy_path.get_frame()
    assert np.array_equal(first.image, second.image)
    assert first[1:] == second[1:]
    assert np.array_equal(compiled._position, numpy_path._position)
    assert compiled.clipped == numpy_path.clipped


def drive(benches, rng: np.random.Generator, frames: int, *, amplitude: float = 0.02, every: int = 300) -> None:
    """Random tip/tilt corrections each frame; a new flat in every mode each ``every`` frames."""
    for k in range(frames):
        correction = np.zeros(5)
        correction[:2] = amplitude * rng.standard_normal(2)
        if k % every == 0:
            flat = 0.01 * rng.standard_normal(5)
        for bench in benches:
            bench.set_dm("correction", correction)
            bench.set_dm("flat", flat)
        assert_same(*benches)


@pytest.mark.parametrize(
    "config",
    [
        CONFIG,
        replace(CONFIG, full_well=900.0),  # saturation
        replace(CONFIG, read_noise=0.0, source_flux=1e8),  # no read noise, few bright pixels
        replace(CONFIG, max_command=0.015),  # commands clipped often
    ],
    ids=["bright", "full-well", "dim", "clipped"],
)
def test_the_compiled_frames_are_the_numpy_frames(config):
    benches = pair(config)
    drive(benches, np.random.default_rng(3), 1500)
    # The held amplitudes settled between flats: the expansion in tip and tilt was built and used.
    assert benches[0]._quadratic._reduced_for == benches[1]._quadratic._reduced_for is not None


def test_frames_that_light_more_pixels_than_the_pools_hold_top_them_up(monkeypatch):
    """A dim flat image sizes small pools; large tip steps light more pixels, and the kernel hands back."""
    config = replace(CONFIG, source_flux=2e7)
    benches = pair(config)
    calls = []
    original = photons.ShotNoise._pools

    def counted(self, needed):
        calls.append(needed)
        return original(self, needed)

    monkeypatch.setattr(photons.ShotNoise, "_pools", counted)
    drive(benches, np.random.default_rng(5), 400, amplitude=0.4)
    assert len(calls) >= 2  # topped up on both paths


def test_the_two_paths_alternate_on_one_bench():
    """numpy frames and intensity calls between compiled frames: the expansion's held state follows."""
    compiled, reference = pair(CONFIG)
    kernel = compiled.frame_kernel
    rng = np.random.default_rng(8)
    for k in range(900):
        compiled._frame_kernel = kernel if (k // 7) % 2 else None  # runs of seven frames on each path
        if k % 50 == 0:
            command = 0.01 * rng.standard_normal(5)
            images = [bench.intensity(command).copy() for bench in (compiled, reference)]  # outside the frames
            assert np.array_equal(*images)
            for bench in (compiled, reference):
                bench.set_dm("flat", command)
        if k == 400:
            for bench in (compiled, reference):
                bench.exposure = 0.5e-4
                bench.restart()
        correction = np.zeros(5)
        correction[:2] = 0.02 * rng.standard_normal(2)
        for bench in (compiled, reference):
            bench.set_dm("correction", correction)
        assert_same(compiled, reference)


def shared_channels(bench: SimulatedBench) -> tuple[np.ndarray, np.ndarray]:
    """A shared block's channel values and sequence words, holding the bench's channels."""
    return bench._channel_rows.copy(), np.zeros(len(DM_CHANNELS), dtype=np.int64)


def test_channels_read_from_a_shared_block_with_the_bench_s_own_disturbance():
    compiled, reference = pair(CONFIG)
    rng = np.random.default_rng(11)
    disturbance = 0.01 * rng.standard_normal((60, 2))
    own = DM_CHANNELS.index("disturbance")
    for k in range(80):  # frames past the disturbance's end see none
        correction = np.zeros(5)
        correction[:2] = 0.02 * rng.standard_normal(2)
        reference.set_dm("correction", correction)
        injected = np.zeros(5)
        injected[:2] = disturbance[k] if k < len(disturbance) else 0.0
        reference.set_dm("disturbance", injected)
        channels, sequence = shared_channels(reference)
        channels[own] = 123.0  # the shared disturbance channel is not the one read
        first = compiled.frame_kernel.expose(channels, sequence, own, disturbance, k)
        second = reference.get_frame()
        assert np.array_equal(first.image, second.image) and first[1:] == second[1:]
        assert np.array_equal(compiled.dm_channel("disturbance"), injected)


def test_a_channel_left_mid_write_is_read_as_it_stands(caplog):
    compiled, reference = pair(CONFIG)
    reference.set_dm("correction", [0.01, -0.02, 0.0, 0.0, 0.0])
    channels, sequence = shared_channels(reference)
    sequence[DM_CHANNELS.index("correction")] = 7  # odd: a writer that died mid-write
    started = time.monotonic_ns()
    with caplog.at_level(logging.WARNING, logger="ttlqg.optics.frame_kernel"):
        first = compiled.frame_kernel.expose(channels, sequence)
    assert time.monotonic_ns() - started >= frame_kernel._SEQLOCK_PATIENCE_NS  # it waited for the writer first
    assert "mid-write" in caplog.text
    assert np.array_equal(first.image, reference.get_frame().image)


def test_a_writer_that_finishes_while_the_bench_waits_is_read_whole(caplog):
    """The kernel releases the GIL: a writer thread completes its write (odd, values, even) while it waits."""
    compiled, reference = pair(CONFIG)
    channels, sequence = shared_channels(reference)
    index = DM_CHANNELS.index("correction")
    sequence[index] = 1  # mid-write
    channels[index] = np.nan  # half written: not finite, and never read

    def finish():
        time.sleep(0.002)
        channels[index] = [0.01, -0.02, 0.0, 0.0, 0.0]
        sequence[index] = 2

    writer = threading.Thread(target=finish)
    writer.start()
    with caplog.at_level(logging.WARNING, logger="ttlqg.optics.frame_kernel"):
        first = compiled.frame_kernel.expose(channels, sequence)
    writer.join()
    assert "mid-write" not in caplog.text
    reference.set_dm("correction", [0.01, -0.02, 0.0, 0.0, 0.0])
    assert np.array_equal(first.image, reference.get_frame().image)


def test_a_channel_that_is_not_finite_is_refused_as_set_dm_refuses_it():
    compiled, reference = pair(CONFIG)
    channels, sequence = shared_channels(reference)
    channels[DM_CHANNELS.index("correction"), 1] = np.nan
    with pytest.raises(NonFiniteError, match="command"):
        compiled.frame_kernel.expose(channels, sequence)
    with pytest.raises(NonFiniteError, match="command"):
        reference.set_dm("correction", channels[DM_CHANNELS.index("correction")])
    channels[DM_CHANNELS.index("correction"), 1] = 0.0  # nothing moved on: the next frame is frame 0
    assert compiled.frame_kernel.expose(channels, sequence).counter == 0


def test_benches_without_a_compiled_frame_say_why(monkeypatch):
    fourier = replace(CONFIG, fidelity="fourier")
    assert SimulatedBench(fourier).frame_kernel is None
    assert "fourier" in frame_kernel.frame_kernel_reason(SimulatedBench(fourier))
    assert "numpy" in frame_kernel.frame_kernel_reason(SimulatedBench(CONFIG, compiled_noise=False))
    with pytest.raises(ParameterError, match="fourier image is not compiled"):
        SimulatedBench(fourier, compiled_frame=True)
    monkeypatch.setattr(frame_kernel, "_compiled_expose", lambda: None)
    assert SimulatedBench(CONFIG).frame_kernel is None  # without numba: the numpy path
    with pytest.raises(ParameterError, match="numba is not installed"):
        SimulatedBench(CONFIG, compiled_frame=True)


def test_the_generator_by_its_addresses_draws_numpys_numbers():
    import numba

    from ttlqg._native import generator_addresses, generator_at

    @numba.njit
    def poisson(addresses, means, out):
        rng = generator_at(addresses[0], addresses[1], addresses[2], addresses[3], addresses[4])
        for i in range(means.size):
            out[i] = rng.poisson(means[i])

    seeds = np.random.default_rng(1)
    means = np.concatenate([seeds.uniform(0, 0.07, 500), seeds.uniform(0, 3e3, 500)])
    ours, theirs = np.random.default_rng(9), np.random.default_rng(9)
    out = np.empty(means.size, dtype=np.int64)
    poisson(np.array(generator_addresses(ours), dtype=np.uint64), means, out)
    assert np.array_equal(out, theirs.poisson(means))
    assert ours.random() == theirs.random()  # the Python generator moved on by the same draws


def test_a_nap_blocks():
    """A real-time wait's nap must block (a shorter sleep expires before the switch): most of fifty do."""
    before = resource.getrusage(resource.RUSAGE_SELF).ru_nvcsw
    for _ in range(50):
        _deadline.nap()
    assert resource.getrusage(resource.RUSAGE_SELF).ru_nvcsw - before >= 25


@pytest.mark.parametrize("duplicate", [copy.deepcopy, lambda bench: pickle.loads(pickle.dumps(bench))],
                         ids=["deepcopy", "pickle"])  # fmt: skip
def test_a_copied_bench_draws_from_its_own_generator(duplicate):
    """The kernel holds the generator's addresses: a copy's must be its own generator's, not the original's."""
    original = SimulatedBench(CONFIG)
    for _ in range(10):
        original.get_frame()
    twin = duplicate(original)
    assert twin.frame_kernel._bench is twin
    theirs = [twin.get_frame().image for _ in range(5)]
    ours = [original.get_frame().image for _ in range(5)]  # the original goes on as if no copy had drawn
    assert all(np.array_equal(a, b) for a, b in zip(ours, theirs, strict=True))
