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
from ttlqg.identification import welch_spectrum
from ttlqg.tuning.evaluation import replay_experiment

REAL_SERIES = [
    ("keck_n0088_pseudo_open_loop.npy", 1000.0),
    ("seal_lab_openloop_tt_13_07_2021_12.npy", 100.0),
    ("seal_lab_openloop_tt_13_07_2021_14.npy", 100.0),
    ("seal_lab_openloop_tt_14_07_2021_16.npy", 100.0),
]

# A coupled SEAL run (13-07 14h: a per-axis model reached 1.05 of the coupled floor on tip)
# now passes through the rotation identify chooses; a coloured (MA(1)) noise floor
# (midband_minimum) through the escalation to a BIC-chosen atmosphere order. No case
# here has its own limit or options.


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
    replayed = replay_experiment(tt.read_telemetry(path), fs, delay)
    result = replayed.scores
    model = replayed.model
    _check(result, name)
    assert all(axis.fit.refined and axis.fit.adequacy for axis in model.axes)


# Two realisations of each: seeds 0-4 all pass (measured); seed 1 is the one whose coloured
# floor the escalation once missed (1.097), so it stays.
SEEDS = (1, 3)


def _synthetic_cases():
    for name in FAMILY:
        for delay in (1, 2):
            for seed in SEEDS:
                yield pytest.param(name, delay, seed, id=f"{name}-d{delay}-seed{seed}")


@pytest.mark.parametrize(("name", "delay", "seed"), list(_synthetic_cases()))
def test_adversarial_family_lqg_beats_integrator_and_reaches_the_floor(name, delay, seed):
    data, fs = FAMILY[name](seed=seed)
    result = replay_experiment(data, fs, delay).scores
    _check(result, name)


def test_midband_minimum_does_not_collapse_the_atmosphere_and_says_what_it_misses():
    """The mechanism behind the collapse on another Keck night: noise level above fs/3 over most of the band."""
    data, fs = FAMILY["midband_minimum"](seed=1)
    train = data[: data.shape[0] // 2]
    model = tt.identify(train, fs, escalate=False).model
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
    """A model with no atmosphere and no vibrations predicts nothing: its LQG commands nothing, and says so.

    Without escalation: with it, the verdict would give each axis a residual, a model
    of the data's own (``test_residual.py``), and the LQG would no longer be worse.
    """
    data, fs = FAMILY["broad_humps"](seed=2, seconds=20.0)
    options = tt.IdentifyOptions(escalate=False)
    result = replay_experiment(data, fs, 1, options=options, n_vibrations=0, ar_order=0, refine=False).scores
    assert result["lqg_worse_than_integrator"] == ["tip", "tilt"]
    training = result["training"]
    replayed = training["replayed"]
    assert all(lqg > integ for lqg, integ in zip(replayed["lqg"], replayed["integrator"], strict=True))
    assert any("worse than the tuned integrator" in warning for warning in result["warnings"])


def test_escalation_keeps_a_higher_order_atmosphere_only_where_the_held_back_tail_prefers_it():
    """AR(2) cannot follow a coloured noise floor: the verdict sends the axes to BIC, the tail decides."""
    data, fs = FAMILY["midband_minimum"](seed=1)
    train = data[: data.shape[0] // 2]
    fixed = tt.identify(train, fs, escalate=False).model
    escalated = tt.identify(train, fs).model
    assert escalated.config["escalated_axes"] == ["tip", "tilt"]
    for before, after in zip(fixed.axes, escalated.axes, strict=True):
        assert max(after.fit.adequacy.values()) <= max(before.fit.adequacy.values())
        if max(after.fit.adequacy.values()) > tt.ADEQUACY_LIMIT:  # still short: the advice says what was tried
            assert any("was tried" in flag for flag in after.fit.flags)
    assert any(len(a.atmosphere.coefficients) > 2 for a in escalated.axes)
    # A model the verdict finds good is left alone.
    good, fs_good = FAMILY["broad_humps"](seed=1, seconds=20.0)
    assert tt.identify(good, fs_good).model.config["escalated_axes"] == []


def test_coupled_axes_are_modelled_in_the_rotated_pair_and_the_mixing_is_consistent():
    data, fs = FAMILY["coupled_axes"](seed=1, seconds=30.0)
    model = tt.identify(data, fs).model
    assert model.mixing is not None
    assert abs(model.config["decoupling_angle_degrees"] - 35.0) <= 2.0
    assert model.measured_axis_names == ("tip", "tilt")
    M = model.mixing_matrix
    own = tt.DisturbanceModel(model.axes, fs, config=model.config)  # the same axes, unmixed
    mixed, plain = model.to_statespace(), own.to_statespace()
    np.testing.assert_allclose(mixed.C, M @ plain.C, atol=1e-15)
    np.testing.assert_allclose(mixed.V, M @ plain.V @ M.T, atol=1e-18)
    # The corrector acts on the measured axes: the delay's command states are not mixed.
    n = plain.A.shape[0]
    np.testing.assert_array_equal(model.to_statespace(delay=2).C[:, n:], own.to_statespace(delay=2).C[:, n:])
    # The measured output covariance is the model axes' rotated: its diagonal is what psd() integrates to.
    freqs = np.linspace(0.0, fs / 2, 20001)
    variance = np.trapezoid(model.psd(freqs), freqs, axis=0)
    expected = np.diag(M @ np.diag(plain.output_variance() + np.diag(plain.V)) @ M.T)
    np.testing.assert_allclose(variance, expected, rtol=2e-3)
    # Predictions of the measured axes are M times those of the model's axes.
    errors = tt.prediction_errors(model, data, 2)
    np.testing.assert_allclose(errors, tt.prediction_errors(own, model.to_model_axes(data), 2) @ M.T, atol=1e-12)
    again = tt.DisturbanceModel.from_json(model.to_json())
    assert again.mixing == model.mixing and again.measured_axis_names == ("tip", "tilt")
    # Independent axes stay in the sensor's own frame.
    independent, fs_independent = FAMILY["broad_humps"](seed=1, seconds=20.0)
    assert tt.identify(independent, fs_independent).model.mixing is None


@pytest.mark.parametrize(
    "mixing", [[[1.0, 0.1], [0.0, 1.0]], [[1.0, 0.0]], [[np.nan, 0.0], [0.0, 1.0]], [["a", 0], [0, 1]]]
)
def test_a_mixing_that_is_not_an_orthogonal_square_matrix_is_refused(mixing):
    axes = tt.identify(FAMILY["broad_humps"](seed=1, seconds=20.0)[0], 1000.0, refine=False).model.axes
    with pytest.raises(tt.ParameterError, match="mixing"):
        tt.DisturbanceModel(axes, 1000.0, mixing=mixing)
