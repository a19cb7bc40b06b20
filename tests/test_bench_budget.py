"""The bench's fast image model and its frame budget: fidelity to second order, measured cost, the ladder."""

from __future__ import annotations

import numpy as np
import pytest

from ttlqg.optics import BenchConfig, SimulatedBench
from ttlqg.optics.budget import (
    BenchTooSlowError,
    FrameCost,
    bench_ladder,
    budget_shortfall,
    fit_bench,
    measure_frame_cost,
    resized,
    steady_p99,
)
from ttlqg.optics.quadratic import QuadraticImage, expansion_error

SMALL = BenchConfig(pupil_pixels=24, detector_pixels=128, seed=2)


@pytest.fixture(scope="module")
def quadratic():
    return SimulatedBench(BenchConfig(pupil_pixels=24, detector_pixels=128, seed=2, fidelity="quadratic"))


def test_quadratic_image_is_the_fourier_image_to_second_order(quadratic):
    """Error against the double-precision Fourier image shrinks as the cube of the amplitude."""
    direction = np.random.default_rng(4).standard_normal(5)
    direction /= np.linalg.norm(direction)
    amplitudes = np.array([0.01, 0.02, 0.04, 0.08])
    errors = np.array([expansion_error(quadratic, quadratic._quadratic, a * direction) for a in amplitudes])
    slopes = np.diff(np.log(errors)) / np.diff(np.log(amplitudes))
    np.testing.assert_allclose(slopes, 3.0, atol=0.35)
    assert errors[0] < 1e-5  # relative to the peak intensity
    # At the expansion point the model is the exact image (up to float32 rounding).
    assert expansion_error(quadratic, quadratic._quadratic, np.zeros(5)) < 1e-6


def test_the_expansion_in_tip_and_tilt_for_held_modes_is_the_full_expansion():
    """With the other modes held, six images replace 21: the same intensity, to float32 rounding."""
    fourier = SimulatedBench(BenchConfig(pupil_pixels=16, detector_pixels=64, seed=2))
    model = QuadraticImage(fourier, -fourier._offset)
    basis = model._basis.astype(np.float64)
    pairs = [(i, j) for i in range(5) for j in range(i, 5)]

    def full(command, scale):  # the expansion as its docstring writes it, in double precision
        a = command - model.center
        monomials = np.concatenate([[1.0], a, [a[i] * a[j] for i, j in pairs]])
        return np.maximum(scale * monomials @ basis, 0.0).reshape(model.frame_shape)

    rng = np.random.default_rng(8)
    held = [rng.normal(0.0, 0.03, 3), rng.normal(0.0, 0.03, 3)]
    # Held twice running, then reduced; another held value takes the full sum (until it is held twice),
    # and the first again finds its six images still built.
    sequence = [held[0]] * 4 + [held[1]] + [held[0]] * 3
    reduced = []
    for scale, amplitudes in zip([1.0, 3e4] * 4, sequence, strict=True):
        command = model.center + np.concatenate([rng.normal(0.0, 0.05, 2), amplitudes])
        expected = full(command, scale)
        np.testing.assert_allclose(model.intensity(command, scale=scale), expected, rtol=0,
                                   atol=2e-6 * expected.max())  # fmt: skip
        used = model._reduced_for  # the held amplitudes the six images are for, if any
        reduced.append(used is not None and np.allclose(used, amplitudes, rtol=0, atol=1e-12))
    assert reduced == [False, True, True, True, False, True, True, True]


def test_quadratic_bench_frames_follow_the_fourier_bench(quadratic):
    """Near the flat the two benches' images agree, and their frames' photon totals to the shot noise."""
    fourier = SimulatedBench(SMALL)
    command = -quadratic._offset + np.array([0.02, -0.01, 0.005, 0.0, 0.0])
    exact, expanded = fourier.intensity(command), quadratic.intensity(command)
    assert np.max(np.abs(expanded - exact)) < 1e-3 * np.max(exact)
    for bench in (fourier, quadratic):
        bench.set_dm("flat", command)
    totals = [bench.get_frame().image.sum() for bench in (fourier, quadratic)]
    photons = exact.sum() * SMALL.source_flux * SMALL.exposure
    read = SMALL.read_noise * SMALL.detector_pixels  # sqrt(pixels) x read noise
    assert abs(totals[0] - totals[1]) < 5 * np.sqrt(2 * (photons + read**2))
    assert repr(quadratic).endswith("quadratic)")


def test_frame_cost_is_measured_and_the_clock_restarted():
    bench = SimulatedBench(SMALL)
    cost = measure_frame_cost(bench, n_frames=10)
    assert 0 < cost.frame_p50 <= cost.frame_p99 <= cost.frame_max and cost.noise_p99 > 0 and cost.n_frames == 10
    assert bench.get_frame().counter == 0  # the frames that count start at 0


def test_steady_p99_ignores_a_transient_and_sees_a_steady_cost():
    """One stall lifts one block's p99; a cost paid in every block lifts the median of them."""
    rng = np.random.default_rng(3)
    frames = rng.uniform(0.9e-3, 1.1e-3, 500)
    with_stall = frames.copy()
    with_stall[120:126] = 9e-3  # six frames of one moment: beyond the plain p99's 1%
    assert np.percentile(with_stall, 99) > 8e-3
    assert steady_p99(with_stall) <= 1.1e-3
    slower = frames.copy()
    slower[::50] = 9e-3  # 2% of the frames, spread over every block: a cost the bench pays
    assert steady_p99(slower) > 8e-3
    assert steady_p99(frames[:20]) == pytest.approx(np.percentile(frames[:20], 99))  # too few for blocks


def test_the_budget_is_judged_on_the_steady_cost_when_there_is_one():
    config = BenchConfig()  # 5 ms exposure + 3 ms read-out, 10 ms period
    transient = FrameCost(0.004, 0.009, 0.020, 0.001, 100, "", frame_steady=0.005, noise_steady=0.001)
    assert budget_shortfall(config, transient) is None
    steady = FrameCost(0.004, 0.009, 0.020, 0.001, 100, "", frame_steady=0.0065, noise_steady=0.001)
    assert budget_shortfall(config, steady).startswith("a frame takes 6.50 ms (steady p99, median 4.00 ms)")
    assert FrameCost.from_dict(steady.to_dict()) == steady


def test_a_paced_measurement_runs_on_the_frame_grid():
    """Paced, the frames are one a period: the measurement lasts at least its frames' periods."""
    import time

    config = BenchConfig(pupil_pixels=16, detector_pixels=64, frame_rate=500.0, exposure=1e-3, readout_time=5e-4)
    bench = SimulatedBench(config)
    started = time.perf_counter()
    cost = measure_frame_cost(bench, n_frames=60, paced=True, where="here")
    assert time.perf_counter() - started >= 59 / config.frame_rate
    assert cost.n_frames == 60 and cost.where == "here" and 0 < cost.frame_steady <= cost.frame_max
    assert bench.get_frame().counter == 0


def test_fit_bench_takes_each_candidate_where_it_is_measured():
    """A measurement that refuses the large benches steps down, and the choice lists every step."""
    requested = BenchConfig(pupil_pixels=30, detector_pixels=160)
    measured = []

    def measure(candidate):
        measured.append((candidate.detector_pixels, candidate.fidelity))
        slow = candidate.fidelity == "fourier" and candidate.detector_pixels > 64
        return FrameCost(0.001, 0.009 if slow else 0.001, 0.01, 1e-4, 100, "", 0.009 if slow else 0.001, 1e-4, "probe")

    choice = fit_bench(requested, measure=measure)
    assert measured == [(160, "fourier"), (128, "fourier"), (64, "fourier")]
    assert (choice.config.detector_pixels, choice.config.fidelity) == (64, "fourier") and choice.changed
    assert [t["shortfall"] is None for t in choice.tried] == [False, False, True]
    assert "probe" in choice.describe() and "160 x 160 fourier bench does not keep up" in choice.describe()
    with pytest.raises(BenchTooSlowError, match="lower the frame rate"):
        fit_bench(requested, measure=lambda c: FrameCost(0.02, 0.02, 0.02, 0.0, 10))


def test_resized_keeps_the_sampling_in_lambda_over_d():
    assert (resized(BenchConfig(), 160).pupil_pixels, resized(BenchConfig(), 160).detector_pixels) == (30, 160)
    odd = resized(BenchConfig(), 96)
    assert odd.pupil_pixels == 18 and odd.n_fft >= 96
    from ttlqg.errors import ParameterError

    with pytest.raises(ParameterError, match="detector_pixels must be an integer >= 32"):
        resized(BenchConfig(), 8)


def test_budget_shortfall_names_the_cost_and_the_budget():
    config = BenchConfig()  # 5 ms exposure + 3 ms read-out, 10 ms period
    fits = FrameCost(0.004, 0.005, 0.006, 0.001, 40)
    assert budget_shortfall(config, fits) is None
    slow = FrameCost(0.006, 0.007, 0.008, 0.001, 40)
    assert budget_shortfall(config, slow) == (
        "a frame takes 7.00 ms (p99, median 6.00 ms) against 6.00 ms (0.75 x exposure + read-out)"
    )
    noisy = FrameCost(0.004, 0.005, 0.006, 0.003, 40)
    assert "frame and its noise take 8.00 ms" in budget_shortfall(config, noisy)


def test_ladder_goes_from_the_requested_bench_down_then_to_quadratic():
    ladder = bench_ladder(BenchConfig(pupil_pixels=45, detector_pixels=240))
    sizes = [(c.detector_pixels, c.fidelity) for c in ladder]
    assert sizes == [
        (240, "fourier"), (160, "fourier"), (128, "fourier"), (64, "fourier"),
        (240, "quadratic"), (160, "quadratic"), (128, "quadratic"), (64, "quadratic"),
    ]  # fmt: skip
    for config in ladder:  # every rung is a valid bench with the requested timing
        assert config.frame_rate == 100.0 and config.n_fft >= config.detector_pixels


def test_fit_bench_picks_the_first_bench_that_fits():
    """Whatever this machine's speed: the choice fits, and every larger bench tried did not."""
    requested = BenchConfig(pupil_pixels=24, detector_pixels=128, frame_rate=1000.0, exposure=4e-4, readout_time=2e-4)
    try:
        choice = fit_bench(requested, n_frames=15)
    except BenchTooSlowError as error:  # a machine slower than any rung: the error lists every measurement
        assert "128 px fourier" in str(error) and "64 px quadratic" in str(error)
        return
    assert budget_shortfall(choice.config, choice.cost, choice.headroom) is None
    assert all(t["shortfall"] for t in choice.tried[:-1]) and choice.tried[-1]["shortfall"] is None
    assert choice.changed == (choice.config != requested)
    assert choice.to_dict()["config"]["detector_pixels"] == choice.config.detector_pixels
    assert str(choice.config.detector_pixels) in choice.describe()


def test_fidelity_is_validated():
    from ttlqg.errors import ParameterError

    with pytest.raises(ParameterError, match="fidelity must be one of"):
        BenchConfig(fidelity="raytrace")


def test_a_quadratic_bench_aligns_on_its_fourier_twin_and_closes_the_loop():
    """Alignment searches where the expansion is wrong: it runs on the twin; the loop runs quadratic."""
    import ttlqg as tt
    from ttlqg import realtime as rt

    config = BenchConfig(pupil_pixels=16, detector_pixels=64, seed=3, fidelity="quadratic")
    experiment = rt.Experiment(rt.Step((0.03, -0.02), start=10), 0.6, config=config)
    calibration = experiment.prepare()
    np.testing.assert_allclose(calibration.best_flat[:2], -np.array(config.misalignment), atol=0.03)
    result = experiment.run(tt.Integrator(0.5))
    assert result.completed and abs(result.residuals[40:].mean(axis=0)).max() < 0.005
    assert result.metadata["config"]["fidelity"] == "quadratic"


def test_a_bench_whose_mirror_lags_a_frame_or_more_calibrates_after_it_settles():
    """At 1 kHz the default 1.5 ms mirror needs 8 frames (5 time constants): dropped, a poke is measured settled.

    With one frame dropped the still-moving mirror read as frame noise four times the
    real one, and the quadratic bench's calibration refused its tilt mode.
    """
    from ttlqg.optics import bring_up

    assert SimulatedBench(BenchConfig()).settle_frames == 1  # 100 Hz: as before
    config = BenchConfig(pupil_pixels=16, detector_pixels=64, frame_rate=1000.0, exposure=5e-4, readout_time=3e-4,
                         fidelity="quadratic")  # fmt: skip
    bench = SimulatedBench(config)
    assert bench.settle_frames == 8
    calibration = bring_up(bench, config, through="calibrate").calibration
    assert calibration.n_kept >= 2 and np.all(calibration.validation_error[:2] < 0.1)
