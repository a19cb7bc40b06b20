"""Shared fixtures: seeded generators and small random disturbance models."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings
from tests.adversarial import FAMILY

import ttlqg as tt
from ttlqg.optics import BenchConfig

# Reproducible property tests: the same examples on every machine and every run.
settings.register_profile("ttlqg", derandomize=True, deadline=None, max_examples=25)
settings.load_profile("ttlqg")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261213)


def random_disturbance(
    rng: np.random.Generator, *, n_axes: int = 2, n_vibrations: int = 2, fs: float = 1000.0
) -> tt.StateSpace:
    """A stable random atmosphere + vibrations model, each axis different."""
    axes = []
    for _ in range(n_axes):
        pole_a, pole_b = rng.uniform(0.6, 0.98, size=2)
        components = [tt.ar_component([pole_a + pole_b, -pole_a * pole_b], rng.uniform(0.01, 0.1))]
        for _ in range(n_vibrations):
            components.append(
                tt.vibration_component(
                    rng.uniform(fs / 100, fs / 3), 10 ** rng.uniform(-2.5, -1), rng.uniform(0.005, 0.05), fs
                )
            )
        axes.append(components)
    return tt.disturbance_model(axes, rng.uniform(0.02, 0.1, size=n_axes), fs=fs)


@pytest.fixture
def disturbance(rng: np.random.Generator) -> tt.StateSpace:
    return random_disturbance(rng)


@pytest.fixture(scope="module")
def small_bench_json(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("bench") / "bench.json"
    # A long exposure, as SLOW: the real-time run fits its budget even with the bench
    # pinned to a CPU another process keeps busy.
    config = BenchConfig(
        pupil_pixels=30, detector_pixels=160, frame_rate=50.0, exposure=0.01, readout_time=0.005, seed=4
    )
    config.save(path)
    return str(path)


@pytest.fixture(scope="module")
def broad_humps():
    data, fs = FAMILY["broad_humps"](seed=4, seconds=20.0)
    return data, fs


@pytest.fixture
def telemetry(tmp_path: Path) -> Path:
    path = tmp_path / "x.npy"
    np.save(path, np.random.default_rng(0).standard_normal((3000, 2)))
    return path
