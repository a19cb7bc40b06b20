"""The residual component (issue 26, item 2): an AR model of what the physical components leave.

The defining properties: the innovations form is the components' own Kalman predictor
(an identity residual changes nothing), the closed-form Riccati candidates are the
solvers' solutions, the model's PSD and its state space agree, the LQG's closed-loop
residual is the model's d-step prediction error, files keep it, and on crowded spectra
the identified model with its residual brings the LQG to the floor.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
from tests.adversarial import crowded_spectrum

import ttlqg as tt
from ttlqg.errors import ParameterError
from ttlqg.riccati import solve_dare

FS = 1000.0


def _physical(noise: float = 0.02) -> tt.AxisModel:
    return tt.AxisModel(
        tt.Atmosphere((1.6, -0.64), 0.1), (tt.Vibration(30.0, 0.01, 0.05), tt.Vibration(87.0, 0.003, 0.02)), noise
    )


def _open_loop(model: tt.DisturbanceModel, n: int, *, seed: int) -> np.ndarray:
    """An open-loop series of the model (its measurement noise included)."""
    return tt.simulate(model.to_statespace(1), {"ol": tt.OpenLoop(model.n_axes)}, n, seed)["ol"].residuals


def _with_residual(axis: tt.AxisModel, coefficients=(0.55, -0.3, 0.1), sigma=0.04) -> tt.AxisModel:
    from dataclasses import replace

    return replace(axis, residual=tt.Residual(tuple(coefficients), sigma))


def test_an_identity_residual_leaves_the_model_and_its_lqg_unchanged():
    """Residual b = 0 with sigma^2 = s is the components' own innovations form: same PSD, same LQG, same variance."""
    axis = _physical()
    s = axis.innovations(FS).variance
    physical = tt.DisturbanceModel(axes=(axis, _physical(0.01)), fs=FS)
    identity = tt.DisturbanceModel(axes=(_with_residual(axis, (0.0,), np.sqrt(s)), _physical(0.01)), fs=FS)
    freqs = np.linspace(0.5, 499.0, 300)
    for delay in (1, 2, 3):
        a, b = physical.to_statespace(delay), identity.to_statespace(delay)
        assert b.n_states == a.n_states + 1 + 2  # the residual's lag, and an innovation state per axis
        np.testing.assert_allclose(tt.statespace_psd(b, freqs, FS), tt.statespace_psd(a, freqs, FS), rtol=1e-8)
        lqg_a, lqg_b = tt.LQG(a), tt.LQG(b)
        assert lqg_b.observer.method == "candidate" and lqg_b.regulator.method == "candidate"
        np.testing.assert_allclose(tt.predicted_variance(b, lqg_b), tt.predicted_variance(a, lqg_a), rtol=1e-7)


@pytest.mark.parametrize("delay", [1, 2, 3])
def test_the_closed_form_candidates_are_the_solvers_solutions(delay):
    """Observer P = W (innovations form) and the deadbeat regulator equal slycot's and scipy's verified solutions."""
    model = tt.DisturbanceModel(axes=(_with_residual(_physical()), _physical(0.01)), fs=FS)
    plant = model.to_statespace(delay)
    lqg = tt.LQG(plant)
    A, B, C, D, W, V = plant.A, plant.B, plant.C, plant.D, plant.W, plant.V
    for method in ("slycot", "scipy"):
        regulator = solve_dare(A, B, C.T @ C, D.T @ D, C.T @ D, methods=(method,))
        scale = np.abs(regulator.P).max()
        np.testing.assert_allclose(lqg.regulator.P, regulator.P, atol=1e-7 * scale)
        np.testing.assert_allclose(lqg.regulator.gain, regulator.gain, atol=1e-6 * np.abs(regulator.gain).max())
    observer = solve_dare(A.T, C.T, W, V, methods=("slycot",))
    np.testing.assert_allclose(lqg.observer.P, observer.P, atol=1e-7 * np.abs(observer.P).max())
    # The physical model (measurement noise): no observer candidate; the regulator's still holds.
    physical = tt.LQG.from_model(tt.DisturbanceModel(axes=(_physical(), _physical(0.01)), fs=FS), delay)
    assert physical.observer.method == "slycot" and physical.regulator.method == "candidate"


def test_a_candidate_that_is_not_the_solution_falls_back_to_the_solvers():
    """A fractional delay above one half: the cancelling law is unstable, so the deadbeat candidate is refused."""
    model = tt.DisturbanceModel(axes=(_physical(),), fs=FS)
    lqg = tt.LQG.from_model(model, 1.7)
    assert lqg.regulator.attempts[0][0] == "candidate" and "stabilising" in lqg.regulator.attempts[0][1]
    assert lqg.regulator.method == "slycot"
    plant = model.to_statespace(1)
    wrong = solve_dare(plant.A.T, plant.C.T, plant.W, plant.V, candidate=plant.W)  # W is not P with noise
    assert wrong.method != "candidate" and wrong.attempts[0][0] == "candidate"


def test_the_psd_of_a_model_with_a_residual_is_its_state_space_psd():
    """DisturbanceModel.psd (components times the residual's colouring) against the state space's transfer."""
    model = tt.DisturbanceModel(axes=(_with_residual(_physical()), _physical(0.01)), fs=FS)
    freqs = np.linspace(0.5, 499.0, 400)
    np.testing.assert_allclose(model.psd(freqs), tt.statespace_psd(model.to_statespace(0), freqs, FS), rtol=1e-8)
    # Its variance (the PSD's integral) is the state space's (Parseval on a fine grid).
    fine = np.linspace(0.0, FS / 2, 200_001)
    variance = np.trapezoid(model.psd(fine)[:, 0], fine)
    assert variance == pytest.approx(model.to_statespace(0).output_variance()[0], rel=1e-4)


@pytest.mark.parametrize("delay", [1, 2])
def test_the_lqg_residual_is_the_models_prediction_error(delay):
    """Replayed on a series, the LQG on a residual model leaves the model's d-step error (innovation filter + FIR)."""
    model = tt.DisturbanceModel(
        axes=(_with_residual(_physical()), _with_residual(_physical(0.01), (0.3,), 0.02)), fs=FS
    )
    series = _open_loop(model, 40_000, seed=4)
    series -= series.mean(axis=0)
    lqg = tt.LQG.from_model(model, delay)
    residual = tt.replay(series, {"lqg": lqg}, delay)["lqg"].residuals
    errors = tt.prediction_errors(model, series, delay)
    scale = series.std(axis=0)
    np.testing.assert_allclose(residual[1000:] / scale, errors[1000:] / scale, atol=1e-7)
    # Its variance is the analysis's prediction (40 000 samples of a process of short memory: 5%).
    predicted = tt.predicted_variance(model.to_statespace(delay), lqg)
    np.testing.assert_allclose(np.var(residual[1000:], axis=0), predicted, rtol=0.05)


def test_files_keep_a_residual_and_refuse_a_bad_one(tmp_path):
    model = tt.DisturbanceModel(axes=(_with_residual(_physical()), _physical(0.01)), fs=FS)
    path = tmp_path / "model.json"
    model.save(path)
    back = tt.DisturbanceModel.load(path)
    assert back.axes[0].residual == model.axes[0].residual and back.axes[1].residual is None
    assert "residual" not in model.to_dict()["axes"][1]  # what earlier versions wrote and read
    data = model.to_dict()
    data["axes"][0]["residual"]["coefficients"] = [1.5, 0.2]
    with pytest.raises(ParameterError, match=r"axes\[0\]\.residual\.coefficients .* not stationary"):
        tt.DisturbanceModel.from_dict(data)
    data["axes"][0]["residual"] = {"coefficients": [], "sigma": 0.1}
    with pytest.raises(ParameterError, match=r"residual\.coefficients' must hold at least one"):
        tt.DisturbanceModel.from_dict(data)
    data["axes"][0]["residual"] = {"coefficients": [0.1], "sigma": -1.0}
    with pytest.raises(ParameterError, match=r"axes\[0\]\.residual\.sigma"):
        tt.DisturbanceModel.from_dict(data)


def test_identify_keeps_a_residual_only_where_the_held_back_tail_wants_one():
    """A model the components describe gets none; the verdict's axes above the limit are the only candidates."""
    truth = tt.DisturbanceModel(axes=(_physical(), _physical(0.01)), fs=FS)
    series = _open_loop(truth, 30_000, seed=1)
    model = tt.identify(series, FS).model
    assert model.config["residual_orders"] == [0, 0]
    assert all(axis.residual is None for axis in model.axes)


@pytest.mark.parametrize("seed", [0, 1])
def test_on_crowded_spectra_the_lqg_reaches_the_honest_floor(seed, caplog):
    """Issue 26's target on the crowded family: LQG / floor <= 1.05 at d = 1, 2 (replay: first half trains)."""
    data, fs = crowded_spectrum(seed)
    for delay in (1, 2):
        with caplog.at_level(logging.ERROR):
            result = tt.replay_experiment(data, fs, delay)
        lqg = np.asarray(result.ratio_to_floor["lqg"])
        assert np.all(lqg <= 1.05), (seed, delay, lqg)
        assert np.all(lqg <= np.asarray(result.ratio_to_floor["integrator"])), (seed, delay)
        assert any(order > 0 for order in result.model.config["residual_orders"])
        controller = result.controllers["lqg"]
        assert controller.observer.method == "candidate" and controller.regulator.method == "candidate"


def test_where_the_components_leave_nothing_to_fit_the_residual_alone_is_kept():
    """Crowded seed 4: the components' innovations look white to the validation, yet the model is far from the floor.

    The residual on them finds nothing; escalation goes on to the residual alone (no
    components), which the tail prefers, and the final model keeps it even when the
    final fit is a PSD fit (which would otherwise bring the components back).
    """
    data, fs = crowded_spectrum(4)
    model = tt.identify(data[: data.shape[0] // 2], fs, refine=False).model
    alone = [a for a in model.axes if a.residual is not None and not a.vibrations and a.atmosphere is None]
    assert alone and all(max(a.fit.adequacy.values()) <= tt.ADEQUACY_LIMIT for a in alone)
    assert all(a.noise_sigma > 0 for a in alone)
