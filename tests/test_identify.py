"""Identification: synthetic round trips against known models, and the real telemetry."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import scipy.special
from tests.data_paths import KECK_POL, SEAL_OPEN_LOOP, requires_shared_data

import ttlqg as tt
from ttlqg.identification import expected_welch_vibration, welch_spectrum
from ttlqg.identification.spectrum import _expected_welch_vibration_fft
from ttlqg.models import _ar_to_reflection, _reflection_to_ar

FS = 1000.0
N_SAMPLES = 100_000  # 100 s at 1 kHz


def random_case(seed: int) -> tuple[tt.StateSpace, list[list[tuple[float, float, float]]], np.ndarray]:
    """Atmosphere + 1 to 5 vibrations per axis, f in [fs/60, fs/4], damping in [1e-3, 5e-2].

    Vibrations are drawn until each is *identifiable*: its peak stands at least 10x
    above the rest of the model at its frequency and it lies at least three combined
    half-power widths (and 2 Hz) from every other one. Overlapping or buried peaks
    cannot be told apart by any PSD method and are not what this test measures.
    """
    rng = np.random.default_rng(seed)
    axes, truth = [], []
    noise = rng.uniform(0.02, 0.08, 2)
    for axis in range(2):
        p1, p2 = rng.uniform(0.7, 0.97, 2)
        atmosphere = tt.ar_component([p1 + p2, -p1 * p2], rng.uniform(0.005, 0.02))
        wanted = int(rng.integers(1, 6))
        vibrations: list[tuple[float, float, float]] = []
        for _ in range(200):
            if len(vibrations) == wanted:
                break
            f = rng.uniform(FS / 60, FS / 4)
            k = 10 ** rng.uniform(-3, np.log10(5e-2))
            s = rng.uniform(0.005, 0.03)
            candidate = [*vibrations, (f, k, s)]
            if _identifiable(atmosphere, candidate, noise[axis]):
                vibrations = candidate
        axes.append([atmosphere] + [tt.vibration_component(f, k, s, FS) for f, k, s in vibrations])
        truth.append(vibrations)
    return tt.disturbance_model(axes, noise, fs=FS), truth, noise


def _identifiable(atmosphere, vibrations, noise_sigma) -> bool:
    for i, (f, k, s) in enumerate(vibrations):
        rest = tt.statespace_psd(atmosphere, [f], FS)[0, 0] + 2 * noise_sigma**2 / FS
        for j, (g, q, r) in enumerate(vibrations):
            if j != i:
                rest += tt.vibration_psd(g, q, r, [f], FS)[0]
                if abs(f - g) < max(2.0, 3 * (2 * k * f + 2 * q * g)):
                    return False
        if tt.vibration_psd(f, k, s, [f], FS)[0] < 10 * rest:
            return False
    return True


# Seed 6 (a heavily damped vibration, k = 0.046, on the atmosphere's corner) traded power
# with the AR in the PSD fit (its variance 25% low); the time-domain refinement settles it.
@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5, 6, 7])
def test_synthetic_round_trip(seed):
    disturbance, truth, noise = random_case(seed)
    plant = disturbance.with_delay(1)
    series = tt.simulate(plant, {"ol": tt.OpenLoop()}, N_SAMPLES, seed=seed)["ol"].residuals
    model = tt.identify(series, FS, n_vibrations="auto").model
    bin_width = FS / tt.welch_window_length(N_SAMPLES)
    for axis, (fitted, vibrations) in enumerate(zip(model.axes, truth, strict=True)):
        assert abs(fitted.noise_sigma / noise[axis] - 1) <= 0.10
        assert len(fitted.vibrations) >= len(vibrations)
        for f, k, s in vibrations:
            match = min(fitted.vibrations, key=lambda v: abs(v.frequency - f))
            # One bin (the paper's resolution) or, for a broad peak, four standard errors.
            assert abs(match.frequency - f) <= max(bin_width, 4 * (match.frequency_stderr or 0.0)), (f, match)
            if match.damping_determined:
                assert abs(match.sigma / s - 1) <= 0.15, (f, k, s, match)
            else:
                true_variance = tt.vibration_component(f, k, s, FS).output_variance()[0]
                assert abs(match.variance(FS) / true_variance - 1) <= 0.15, (f, k, s, match)
    # The controller that matters: LQG from the identified model against LQG from the truth.
    runs = tt.simulate(
        plant, {"true": tt.LQG(plant), "identified": tt.LQG(model.to_statespace(delay=1))}, 50_000, seed=100 + seed
    )
    assert np.all(runs["identified"].variance <= 1.05 * runs["true"].variance)


def test_narrow_peak_is_flagged_and_its_variance_kept():
    """FWHM = 2 k f = 0.01 Hz, a sixth of a bin: damping is not determined, variance is."""
    atmosphere = tt.ar_component([1.6, -0.65], 0.01)
    vibration = tt.vibration_component(50.0, 1e-4, 0.003, FS)
    model = tt.disturbance_model([[atmosphere, vibration]], [0.03], fs=FS)
    series = tt.simulate(model.with_delay(1), {"ol": tt.OpenLoop(1)}, N_SAMPLES, seed=3)["ol"].residuals
    fitted = tt.identify(series, FS, n_vibrations=1).model.axes[0].vibrations[0]
    assert not fitted.damping_determined
    assert abs(fitted.frequency - 50.0) <= FS / 16384
    np.testing.assert_allclose(fitted.variance(FS), vibration.output_variance()[0], rtol=0.3)


def test_auto_chooses_the_true_count():
    fs = FS
    axis = [tt.ar_component([1.7, -0.72], 0.02)] + [
        tt.vibration_component(f, k, s, fs) for f, k, s in ((50, 0.01, 0.02), (120, 0.003, 0.01), (210, 0.02, 0.03))
    ]
    clean = tt.disturbance_model([axis, [tt.ar_component([1.7, -0.72], 0.02)]], [0.05, 0.05], fs=fs)
    series = tt.simulate(clean.with_delay(1), {"ol": tt.OpenLoop()}, N_SAMPLES, seed=0)["ol"].residuals
    model = tt.identify(series, fs, n_vibrations="auto").model
    assert len(model.axes[0].vibrations) == 3
    assert len(model.axes[1].vibrations) == 0
    for vibration, frequency in zip(
        sorted(model.axes[0].vibrations, key=lambda v: v.frequency), (50, 120, 210), strict=True
    ):
        assert abs(vibration.frequency - frequency) <= max(FS / 16384, 4 * vibration.frequency_stderr)
    # A perfect model leaves only the Welch scatter: sqrt(trigamma(K)) nepers.
    spectrum = welch_spectrum(series, fs)
    for axis_model in model.axes:
        assert axis_model.fit.log_psd_rms <= 1.05 * np.sqrt(scipy.special.polygamma(1, spectrum.averages))


def test_expected_welch_of_a_vibration_matches_the_average_estimate():
    fs, n = 1000.0, 20_000
    component = tt.vibration_component(100.0, 0.002, 0.01, fs)
    model = tt.disturbance_model([[component]], [0.0], fs=fs)
    estimates = []
    for seed in range(40):
        series = tt.simulate(model.with_delay(1), {"ol": tt.OpenLoop(1)}, n, seed=seed)["ol"].residuals
        estimates.append(welch_spectrum(series, fs).psd[:, 0])
    spectrum = welch_spectrum(series, fs)
    expected = expected_welch_vibration(100.0, 0.002, 0.01, spectrum)
    near = np.abs(spectrum.freqs - 100.0) < 2.0
    ratio = np.mean(estimates, axis=0)[near].sum() / expected[near].sum()
    assert abs(ratio - 1) < 0.1
    plain = tt.vibration_psd(100.0, 0.002, 0.01, spectrum.freqs, fs)
    peak = np.argmax(expected)
    assert plain[peak] > 1.05 * expected[peak]  # the window lowers and widens the peak


@pytest.mark.parametrize(
    ("frequency", "damping"), [(50.0, 1e-5), (50.0, 1e-3), (120.0, 0.02), (16.7, 0.05), (333.0, 1e-4), (250.0, 0.3)]
)
def test_expected_welch_closed_form_equals_the_fft_lag_sum(frequency, damping):
    spectrum = welch_spectrum(np.zeros((100_000, 1)) + np.arange(100_000)[:, None] % 7, FS)
    reference = _expected_welch_vibration_fft(frequency, damping, 0.01, spectrum)
    bins = np.flatnonzero(np.abs(spectrum.freqs - frequency) < 2.0)
    closed = expected_welch_vibration(frequency, damping, 0.01, spectrum, bins)
    assert np.abs(closed - reference[bins]).max() <= 1e-10 * reference.max()


def test_reflection_parametrisation_is_stationary_and_invertible(rng):
    for _ in range(50):
        reflection = rng.uniform(-0.999, 0.999, size=rng.integers(1, 5))
        a = _reflection_to_ar(reflection)
        companion = tt.ar_component(a, 1.0).A
        assert np.abs(np.linalg.eigvals(companion)).max() < 1.0
        np.testing.assert_allclose(_ar_to_reflection(a), reflection, atol=1e-9)
    # a1 ranges over (-2, 2): a slow atmosphere with a1 = 1.9 is reachable.
    assert _reflection_to_ar(np.array([0.99, -0.92]))[0] > 1.9


def test_json_round_trip_and_statespace(tmp_path, rng):
    disturbance, _, _ = random_case(1)
    series = tt.simulate(disturbance.with_delay(1), {"ol": tt.OpenLoop()}, 20_000, seed=1)["ol"].residuals
    model = tt.identify(series, FS, n_vibrations=3, units="arcsec").model
    path = tmp_path / "model.json"
    model.save(path)
    again = tt.DisturbanceModel.load(path)
    assert again == model
    assert tt.DisturbanceModel.from_json(model.to_json()) == model
    for delay in (0, 2):
        for name in "ABCDWV":
            np.testing.assert_array_equal(
                getattr(again.to_statespace(delay), name), getattr(model.to_statespace(delay), name)
            )
    freqs = np.linspace(1.0, 499.0, 300)
    np.testing.assert_allclose(model.psd(freqs), tt.statespace_psd(model.to_statespace(), freqs), rtol=1e-7)
    data = model.to_dict()
    data["version"] = 99
    with pytest.raises(tt.ParameterError, match=r"version must be one of \[1, 2\]"):
        tt.DisturbanceModel.from_dict(data)


def test_bad_identification_input(rng):
    series = rng.standard_normal((5000, 2))
    with pytest.raises(tt.ParameterError, match="n_vibrations must be"):
        tt.identify(series, FS, n_vibrations="many")
    with pytest.raises(tt.ShapeError, match="at least 256 samples"):
        tt.identify(series[:100], FS)
    bad = series.copy()
    bad[10, 0] = np.nan
    with pytest.raises(tt.NonFiniteError, match="data must be finite"):
        tt.identify(bad, FS)
    with pytest.raises(tt.ParameterError, match="band must satisfy"):
        tt.identify(series, FS, band=(100.0, 50.0))
    with pytest.raises(tt.ParameterError, match="fs must be > 0"):
        tt.identify(series, -5.0)


# --------------------------------------------------------------------------- real telemetry


def _warnings_from_ttlqg(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.name.startswith("ttlqg") and r.levelno >= logging.WARNING]


@requires_shared_data
@pytest.mark.parametrize(("path", "fs"), [(KECK_POL, 1000.0), (SEAL_OPEN_LOOP, 100.0)])
def test_real_data_model_follows_the_psd(path, fs, caplog):
    data = tt.read_telemetry(path)
    with caplog.at_level(logging.INFO):
        model = tt.identify(data, fs).model
    # Whatever the fit could not settle is logged and recorded in the model, never only one of the two;
    # the atmosphere never collapses on these series.
    flagged = {f"axis {axis.name}: {flag}" for axis in model.axes for flag in axis.fit.flags}
    assert set(_warnings_from_ttlqg(caplog)) == flagged
    assert not any("atmosphere explains nothing" in flag for flag in flagged)
    scatter = np.sqrt(scipy.special.polygamma(1, welch_spectrum(data, fs).averages))
    for axis in model.axes:
        # Within 30% of the Welch scatter of a perfect model (measured: 0.98-1.02 of it).
        assert axis.fit.log_psd_rms <= 1.3 * scatter, (axis.name, axis.fit.log_psd_rms, scatter)
        assert axis.noise_sigma > 0 and axis.atmosphere is not None


@requires_shared_data
@pytest.mark.parametrize("delay", [1, 2])
@pytest.mark.parametrize(("path", "fs"), [(KECK_POL, 1000.0), (SEAL_OPEN_LOOP, 100.0)])
def test_real_data_replay_lqg_reaches_the_floor(path, fs, delay):
    from ttlqg.tuning.evaluation import replay_experiment

    result = replay_experiment(tt.read_telemetry(path), fs, delay).scores
    lqg, integrator = np.array(result["rms"]["lqg"]), np.array(result["rms"]["integrator"])
    floor = np.array(result["floor"])
    # No worse than the integrator tuned per axis on the training part (0.5% allows for
    # library versions moving a fit; measured: better on every axis).
    assert np.all(lqg <= 1.005 * integrator), (lqg, integrator)
    assert np.all(lqg <= 1.10 * floor), (lqg, floor)
    assert set(result) >= {"rms", "floor", "model", "config"}
    assert set(result["rms"]) == {"openloop", "integrator", "lqg", "predictive"}


def test_a_peak_on_a_rising_excess_gets_a_width_without_a_warning():
    """Where the smoothed excess still rises past the peak's neighbourhood, scipy finds no strict
    maximum (prominence 0, a RuntimeWarning subclass); the width is floored at one bin, silently.

    Closed-loop telemetry gave such a spectrum to the self-tuning's identification, which the
    warning then stopped.
    """
    import types

    from ttlqg.identification.psd_fit import _largest_peak

    n = 120
    known = np.ones(n)
    psd = known + 0.01 * np.arange(n)  # an excess rising through the band
    psd[50] += 0.02  # a bin that stands out of it, but less than the rise over the 5-bin smoothing
    spectrum = types.SimpleNamespace(log_bias=0.0)
    peak = _largest_peak(spectrum, psd, known, np.ones(n, dtype=bool), 0.0, [])
    assert peak is not None and peak.index == 50 and peak.width_bins == 1.0


def test_an_estimate_whose_standard_error_exceeds_it_is_flagged_in_the_report():
    """``a = [0.999 ± 49, ...]`` went unflagged: a standard error larger than the value is marked, and said why."""
    from dataclasses import replace

    from ttlqg.identification.report import UNDETERMINED, identification_report, plus_minus, undetermined

    assert undetermined(0.999, 49.0) and undetermined(-0.0057, 0.01) and not undetermined(0.9, 0.04)
    assert not undetermined(0.5, None) and not undetermined(0.5, float("nan"))
    assert plus_minus(0.999, 49.0).endswith(UNDETERMINED) and UNDETERMINED not in plus_minus(0.9, 0.04)
    from pathlib import Path

    data = np.load(Path(__file__).parents[1] / "examples" / "data" / "synthetic_openloop_100hz.npy")
    result = tt.identify(data, 100.0, n_vibrations=1, refine=False)
    report = identification_report(result)
    axis = result.model.axes[0]
    atmosphere = replace(axis.atmosphere, coefficients_stderr=(49.0,) * len(axis.atmosphere.coefficients))
    loose = replace(result, model=replace(result.model, axes=(replace(axis, atmosphere=atmosphere),
                                                              *result.model.axes[1:])))  # fmt: skip
    flagged = identification_report(loose)
    assert flagged.count("± 49" + UNDETERMINED) == len(axis.atmosphere.coefficients)
    assert "the data do not determine this estimate" in flagged
    assert ("the data do not determine" in report) == (UNDETERMINED in report)
