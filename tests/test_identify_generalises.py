"""Identification that holds on telemetry it was not built on: the real corpus and adversarial spectra.

Every case is the replay workflow a user runs (``ttlqg replay``): identify and tune on
the first half, replay on the second with the controllers settled, and compare with
the prediction floor of an AR predictor trained on the first half and scored on the
second (never in-sample). Targets, the same on data that are not in the repository:
the LQG no worse than the tuned integrator on any axis (0.5% allows for library
versions moving a fit) and LQG / floor <= 1.05 in RMS.
"""

from __future__ import annotations

import numpy as np
import pytest
from tests.adversarial import FAMILY
from tests.data_paths import SHARED_DATA

import ttlqg as tt
from ttlqg.cli import replay_experiment
from ttlqg.identify import welch_spectrum

REAL_SERIES = [
    ("keck_n0088_pseudo_open_loop.npy", 1000.0),
    ("seal_lab_openloop_tt_13_07_2021_12.npy", 100.0),
    ("seal_lab_openloop_tt_13_07_2021_14.npy", 100.0),
    ("seal_lab_openloop_tt_14_07_2021_16.npy", 100.0),
]

# Known limitation, measured: the tip axis of SEAL 13-07 14h is coupled to tilt (a predictor
# coupled across the axes predicts it 10% better in variance than any per-axis one, at d = 1),
# and the model's axes are independent: its LQG reaches the per-axis floor, 1.05 of the coupled one.
COUPLED_LIMIT = {("seal_lab_openloop_tt_13_07_2021_14.npy", 1): 1.08}
# A coloured (MA(1)) noise floor is partly predictable and the model's noise is white: with
# the default AR(2) atmosphere the verdict flags it (adequacy ~1.2) and suggests
# --ar-order auto, whose higher-order atmosphere reaches the targets (measured 1.01-1.04).
REMEDY = {"midband_minimum": {"ar_order": "auto"}}


def _check(result: dict, label: str, limit: float = 1.05) -> None:
    lqg, integrator = np.array(result["rms"]["lqg"]), np.array(result["rms"]["integrator"])
    floor = np.array(result["floor"])
    assert np.all(lqg <= 1.005 * integrator), (label, lqg / integrator)
    assert np.all(lqg <= limit * floor), (label, lqg / floor)
    assert result["lqg_worse_than_integrator"] == [], result["warnings"]


def _real_cases():
    for name, fs in REAL_SERIES:
        for delay in (1, 2):
            yield pytest.param(name, fs, delay, id=f"{name.split('.')[0]}-d{delay}")


@pytest.mark.parametrize(("name", "fs", "delay"), list(_real_cases()))
def test_real_corpus_lqg_beats_integrator_and_reaches_the_floor(name, fs, delay):
    path = SHARED_DATA / name
    if not path.exists():
        pytest.skip(f"real telemetry {path} not found (the project's shared/ folder beside the checkout)")
    result, _, model = replay_experiment(tt.read_telemetry(path), fs, delay)
    _check(result, name, COUPLED_LIMIT.get((name, delay), 1.05))
    assert all(axis.fit.refined and axis.fit.adequacy for axis in model.axes)


def _synthetic_cases():
    for name in FAMILY:
        for delay in (1, 2):
            yield pytest.param(name, delay, id=f"{name}-d{delay}")


@pytest.mark.parametrize(("name", "delay"), list(_synthetic_cases()))
def test_adversarial_family_lqg_beats_integrator_and_reaches_the_floor(name, delay):
    data, fs = FAMILY[name](seed=3)
    result, _, _ = replay_experiment(data, fs, delay, **REMEDY.get(name, {}))
    _check(result, name)


def test_midband_minimum_does_not_collapse_the_atmosphere_and_says_what_it_misses():
    """The mechanism behind the collapse on another Keck night: noise level above fs/3 over most of the band."""
    data, fs = FAMILY["midband_minimum"](seed=1)
    train = data[: data.shape[0] // 2]
    model = tt.identify(train, fs)
    spectrum = welch_spectrum(train, fs)
    low = spectrum.freqs < 2.0
    for index, axis in enumerate(model.axes):
        # Never at the optimiser's floor (it ended at 1e-15 before); a broad component may share the low bins.
        assert axis.atmosphere.sigma > 1e-8 * np.std(train[:, index])
        ratio = np.median(spectrum.psd[low, index] / model.psd(spectrum.freqs[low])[:, index])
        # Within a factor 2 of the data below 2 Hz (the collapsed fit was 10x under), or said.
        assert 0.5 <= ratio <= 2.0 or any("lowest frequencies" in flag for flag in axis.fit.flags), ratio
        # White noise cannot predict the coloured floor: the verdict says so, in the flags too.
        assert max(axis.fit.adequacy.values()) > tt.ADEQUACY_LIMIT
        assert any("leaves performance on the table" in flag for flag in axis.fit.flags)


def test_replay_flags_an_lqg_worse_than_the_integrator():
    """A model with no atmosphere and no vibrations predicts nothing: its LQG commands nothing, and says so."""
    data, fs = FAMILY["broad_humps"](seed=2, seconds=20.0)
    result, _, _ = replay_experiment(data, fs, 1, n_vibrations=0, ar_order=0, refine=False)
    assert result["lqg_worse_than_integrator"] == ["tip", "tilt"]
    training = result["training"]
    replayed = training["replayed"]
    assert all(lqg > integ for lqg, integ in zip(replayed["lqg"], replayed["integrator"], strict=True))
    assert any("worse than the tuned integrator" in warning for warning in result["warnings"])
