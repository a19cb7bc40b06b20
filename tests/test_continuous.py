"""The continuous-time form of a disturbance model: embedding, exact discretisation, another rate.

Invariants checked against independent implementations: Van Loan's integrals against
quadrature and the semigroup law, the embedded process's samples against the discrete
model's own autocovariance (three ways: the AR model's state space, the closed-form
sampled autocovariance, the discretised state space), the realisation's variance against
its autocovariance, and the model at another rate against the continuous process it came
from.
"""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

import ttlqg as tt
from ttlqg.continuous import continuous_form

FS = 1000.0


def _autocovariance(plant: tt.StateSpace, n_lags: int) -> np.ndarray:
    """Autocovariance of each output of an undelayed disturbance model (noise in lag 0)."""
    P = plant.stationary_covariance()
    out = np.zeros((n_lags, plant.n_outputs))
    moved = P.copy()
    for k in range(n_lags):
        out[k] = np.diag(plant.C @ moved @ plant.C.T)
        moved = plant.A @ moved
    out[0] += np.diag(plant.V)
    return out


def _model(sampling: str = "exposure") -> tt.DisturbanceModel:
    """Two axes whose components all embed exactly: positive atmosphere roots, lines below fs/4."""
    tip = tt.AxisModel(
        tt.Atmosphere((1.75, -0.7525), 0.004),
        (tt.Vibration(18.0, 0.02, 0.002), tt.Vibration(63.0, 0.008, 0.0015), tt.Vibration(145.0, 0.01, 0.001)),
        0.01,
        name="tip",
    )
    tilt = tt.AxisModel(tt.Atmosphere((1.7, -0.72), 0.004), (tt.Vibration(27.0, 0.015, 0.002),), 0.01, name="tilt")
    return tt.DisturbanceModel((tip, tilt), fs=FS, sampling=sampling)


def test_van_loan_matches_quadrature_and_the_semigroup_law():
    rng = np.random.default_rng(0)
    F = rng.standard_normal((4, 4)) - 3.0 * np.eye(4)
    G = rng.standard_normal((4, 2))
    Qc = G @ G.T
    dt = 0.37
    Phi, Q = tt.van_loan(F, Qc, dt)
    np.testing.assert_allclose(Phi, scipy.linalg.expm(F * dt), rtol=1e-12)
    integral, _ = scipy.integrate.quad_vec(lambda t: scipy.linalg.expm(F * t) @ Qc @ scipy.linalg.expm(F.T * t), 0, dt)
    np.testing.assert_allclose(Q, integral, rtol=1e-9, atol=1e-12)
    # Two intervals in a row are one interval of their sum.
    Phi_a, Q_a = tt.van_loan(F, Qc, 0.1)
    Phi_b, Q_b = tt.van_loan(F, Qc, 0.27)
    np.testing.assert_allclose(Phi_b @ Phi_a, Phi, rtol=1e-11)
    np.testing.assert_allclose(Phi_b @ Q_a @ Phi_b.T + Q_b, Q, rtol=1e-10)


@pytest.mark.parametrize("sampling", ["exposure", "point"])
def test_the_continuous_form_reproduces_the_discrete_model_at_its_rate(sampling):
    model = _model(sampling)
    continuous = model.continuous()
    assert continuous.exact and continuous.mismatch < 1e-8
    discrete = _autocovariance(model.to_statespace(), 60)
    formula = continuous.sampled_autocovariance(1.0 / FS, 60)
    discretised = _autocovariance(continuous.discretise(1.0 / FS), 60)
    scale = discrete[0]
    np.testing.assert_allclose(formula / scale, discrete / scale, atol=1e-9)
    np.testing.assert_allclose(discretised / scale, discrete / scale, atol=1e-9)
    # And it is the model itself again at its own rate.
    assert model.at_rate(FS) is model


@pytest.mark.parametrize("sampling", ["exposure", "point"])
def test_every_interval_is_exact_against_the_closed_form(sampling):
    continuous = _model(sampling).continuous()
    for dt in (0.37e-3, 2e-3, 4e-3, 1e-2):
        closed_form = continuous.sampled_autocovariance(dt, 40)
        state_space = _autocovariance(continuous.discretise(dt), 40)
        np.testing.assert_allclose(state_space / closed_form[0], closed_form / closed_form[0], atol=1e-9)


def test_a_vibration_sampled_at_points_near_nyquist_has_no_exact_form_and_says_how_close():
    # An AR(2) line above about fs/4 is not the point sampling of any damped oscillator
    # (its spectrum would go negative): the closest mix of the pair's modes, and its miss.
    axis = tt.AxisModel(None, (tt.Vibration(420.0, 0.005, 0.002),), 0.01)
    model = tt.DisturbanceModel((axis,), fs=FS, sampling="point")
    component = model.continuous().axes[0].components[0]
    assert not component.exact
    assert 1e-4 < component.mismatch < 0.1
    # It is still a process: the discretised noise covariance is positive semi-definite and
    # the realisation's variance is its autocovariance at lag zero.
    F, G, h = component.realisation(1.0 / FS)
    P = scipy.linalg.solve_continuous_lyapunov(F, -G @ G.T)
    assert h @ P @ h == pytest.approx(component.autocovariance(np.zeros(1))[0], rel=1e-9)
    plant = model.continuous().discretise(1.0 / FS)
    assert np.min(np.linalg.eigvalsh(plant.W)) > -1e-12 * np.max(np.abs(plant.W))


def test_an_atmosphere_with_a_negative_root_embeds_through_a_nyquist_pair():
    # AR(2) atmospheres fitted to the SEAL runs have a root near -0.3: no real continuous pole
    # samples to it, a pair at the identification rate's Nyquist frequency does, exactly.
    axis = tt.AxisModel(tt.Atmosphere((0.6916, 0.2977), 0.01), (), 0.005)  # roots 0.9923, -0.3000
    model = tt.DisturbanceModel((axis,), fs=100.0, sampling="point")
    continuous = model.continuous()
    poles = continuous.axes[0].components[0].poles
    assert any(abs(abs(p.imag) - np.pi * 100.0) < 1e-6 for p in poles)
    discrete = _autocovariance(model.to_statespace(), 30)
    formula = continuous.sampled_autocovariance(0.01, 30)
    component = continuous.axes[0].components[0]
    assert np.max(np.abs(formula - discrete)) / discrete[0, 0] <= max(component.mismatch, 1e-9) + 1e-12


def test_the_realisation_variance_is_the_autocovariance_at_zero_lag():
    for component in _model().continuous().axes[0].components:
        F, G, h = component.realisation(1.0 / FS)
        P = scipy.linalg.solve_continuous_lyapunov(F, -G @ G.T)
        assert h @ P @ h == pytest.approx(component.autocovariance(np.zeros(1))[0], rel=1e-9)


def test_at_another_rate_lines_keep_frequency_and_damping_and_alias_above_nyquist():
    model = _model("point")
    half = model.at_rate(500.0)
    assert half.fs == 500.0 and half.sampling == "point"
    frequencies = [v.frequency for v in half.axes[0].vibrations]
    np.testing.assert_allclose(frequencies, [18.0, 63.0, 145.0], rtol=1e-9)
    np.testing.assert_allclose([v.damping for v in half.axes[0].vibrations], [0.02, 0.008, 0.01], rtol=1e-9)
    assert half.config["resampled_from"] == {"fs": FS, "sampling": "point", "noise": "constant"}
    # Nyquist 125 Hz: the 145 Hz line's damped frequency shows at 250 Hz minus it, its decay rate kept.
    quarter = model.at_rate(250.0)
    aliased = quarter.axes[0].vibrations[2]
    assert aliased.frequency * np.sqrt(1 - aliased.damping**2) == pytest.approx(250.0 - 145.0 * np.sqrt(1 - 0.01**2))
    assert aliased.frequency * aliased.damping == pytest.approx(145.0 * 0.01)
    quarter.check_physics()


@pytest.mark.parametrize("fs", [500.0, 1500.0, 250.0])
def test_the_resampled_model_predicts_the_continuous_process_it_came_from(fs):
    # The LQG designed from the model at another rate, on the exact plant at that rate,
    # against the LQG designed on that plant itself: the projection loses almost nothing.
    model = _model("exposure")
    plant = model.continuous().discretise(1.0 / fs).with_delay(1)
    optimal = tt.predicted_variance(plant, tt.LQG(plant)).sum()
    resampled = tt.predicted_variance(plant, tt.LQG.from_model(model.at_rate(fs), 1)).sum()
    assert optimal <= resampled * (1 + 1e-9)
    assert resampled / optimal < 1.01


def test_noise_scales_with_the_rate_for_a_photon_limited_sensor():
    axis = tt.AxisModel(None, (), 0.01)
    model = tt.DisturbanceModel((axis,), fs=FS)
    assert model.at_rate(2000.0).axes[0].noise_sigma == pytest.approx(0.01)
    assert model.at_rate(2000.0, noise="photon").axes[0].noise_sigma == pytest.approx(0.01 * np.sqrt(2.0))
    with pytest.raises(tt.ParameterError, match=r"noise must be one of \['constant', 'photon'\], got 'shot'"):
        model.at_rate(2000.0, noise="shot")


def test_what_has_no_continuous_form_is_refused_by_name():
    residual = tt.AxisModel(None, (), 0.01, name="tip", residual=tt.Residual((0.5,), 0.01))
    with pytest.raises(tt.ParameterError, match=r"axis tip has a residual .* no continuous-time form"):
        tt.DisturbanceModel((residual,), fs=FS).at_rate(500.0)
    walk = tt.AxisModel(tt.Atmosphere((1.0,), 0.01), (), 0.01, name="tilt")
    with pytest.raises(tt.ParameterError, match=r"axis tilt: the atmosphere is not stationary"):
        tt.DisturbanceModel((walk,), fs=FS).continuous()
    with pytest.raises(tt.ParameterError, match=r"sampling must be 'exposure' or 'point', got 'instant'"):
        tt.DisturbanceModel((walk,), fs=FS, sampling="instant")
    with pytest.raises(tt.ParameterError, match=r"fs must be > 0"):
        _model().at_rate(-5.0)
    with pytest.raises(tt.ParameterError, match=r"sampling must be one of"):
        continuous_form(_model(), "instant")


def test_model_files_carry_the_sampling_and_version_1_files_still_load(tmp_path):
    model = _model("point")
    path = model.save(tmp_path / "model.json")
    data = json.loads(path.read_text())
    assert data["version"] == 2 and data["sampling"] == "point"
    assert tt.DisturbanceModel.load(path).sampling == "point"
    old = {key: value for key, value in data.items() if key != "sampling"}
    old["version"] = 1
    assert tt.DisturbanceModel.from_dict(old).sampling == "exposure"
    with pytest.raises(tt.ParameterError, match=r"unknown field\(s\) \['sampling'\]"):
        tt.DisturbanceModel.from_dict({**old, "sampling": "point"})
    with pytest.raises(tt.ParameterError, match=r"model field 'sampling' must be 'exposure' or 'point'"):
        tt.DisturbanceModel.from_dict({**data, "sampling": 3})


def test_identified_at_one_rate_designed_at_another_is_as_good_as_identified_there(caplog):
    # Issue 27, item 2: one continuous process seen by exposure-averaging sensors at 1 kHz and
    # 500 Hz; the LQG at 500 Hz from the 1 kHz model resampled is within 2% (variance on the
    # true plant) of the one from the 500 Hz identification. Seeded; 20 s of data each.
    caplog.set_level(logging.ERROR)
    truth = _model("exposure").continuous()
    models = {}
    for fs, seed in ((FS, 11), (500.0, 12)):
        plant = truth.discretise(1.0 / fs).with_delay(1)
        data = tt.simulate(plant, {"ol": tt.OpenLoop()}, int(20 * fs), seed=seed)["ol"].residuals
        models[fs] = tt.identify(data, fs).model
    plant = truth.discretise(1.0 / 500.0).with_delay(1)
    own = tt.predicted_variance(plant, tt.LQG.from_model(models[500.0], 1)).sum()
    resampled = tt.predicted_variance(plant, tt.LQG.from_model(models[FS].at_rate(500.0), 1)).sum()
    assert resampled / own < 1.02


def test_cli_resample_writes_the_model_at_the_new_rate_and_refuses_what_it_cannot(tmp_path):
    from click.testing import CliRunner

    from ttlqg.cli import cli

    source = _model("exposure").save(tmp_path / "model.json")
    output = tmp_path / "half.json"
    result = CliRunner().invoke(cli, ["resample", str(source), "--fs", "500", "-o", str(output)])
    assert result.exit_code == 0, result.output
    resampled = tt.DisturbanceModel.load(output)
    assert resampled.fs == 500.0 and resampled.config["resampled_from"]["fs"] == FS
    assert "model at 1000 Hz -> 500 Hz" in result.output and "exact" in result.output
    same = CliRunner().invoke(cli, ["resample", str(source), "--fs", "500", "-o", str(source)])
    assert same.exit_code == 2 and same.output.startswith("error: --output") and "never writes over" in same.output
    residual = tt.AxisModel(None, (), 0.01, name="tip", residual=tt.Residual((0.5,), 0.01))
    crowded = tt.DisturbanceModel((residual,), fs=FS).save(tmp_path / "crowded.json")
    refused = CliRunner().invoke(cli, ["resample", str(crowded), "--fs", "500", "-o", str(tmp_path / "x.json")])
    assert refused.exit_code == 2 and refused.output.count("\n") == 1
    assert refused.output.startswith("error: axis tip has a residual")


def test_cli_run_takes_a_model_made_at_another_rate_to_the_frame_rate(tmp_path, small_bench_json):
    from click.testing import CliRunner

    from ttlqg.cli import cli

    axis = tt.AxisModel(tt.Atmosphere((0.95,), 0.002), (tt.Vibration(9.0, 0.02, 0.001),), 0.002)
    made = tt.DisturbanceModel((axis, axis), fs=100.0).save(tmp_path / "model.json")  # the bench runs at 50 Hz
    arguments = ["run", "--controller", "lqg", "--model", str(made), "--duration", "1", "--config", small_bench_json]
    result = CliRunner().invoke(cli, [*arguments, "--offline", "-o", str(tmp_path / "run.h5")])
    assert result.exit_code == 0, result.output
    said = " ".join(result.output.split())  # the terminal's line breaks taken out
    assert "made at 100 Hz, resampled to the frame rate 50 Hz through its continuous-time form" in said
