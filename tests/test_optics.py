"""The simulated FAST bench: physics, the single-matrix measurement, calibration, alignment, linearity."""

from __future__ import annotations

import time

import numpy as np
import pytest
import scipy.fft
import scipy.stats

import ttlqg as tt
from ttlqg import optics as op
from ttlqg.errors import ParameterError
from ttlqg.optics import photons
from ttlqg.optics.config import BenchConfig
from ttlqg.optics.photons import compiled_available, poisson_tables


@pytest.fixture(scope="module")
def bench() -> op.SimulatedBench:
    return op.SimulatedBench(BenchConfig(seed=1))


@pytest.fixture(scope="module")
def aligned_flat(bench) -> np.ndarray:
    """Best flat of the default bench without noise: the optimum of the alignment metric,
    found once here by a dense noise-free search so the calibration tests do not depend
    on the grid search."""
    geometry = op.sidelobe_geometry(bench.config)
    best, best_value = None, -np.inf
    base = -np.array(bench.config.misalignment)
    for tip in base[0] + np.linspace(-0.06, 0.06, 13):
        for tilt in base[1] + np.linspace(-0.06, 0.06, 13):
            command = np.zeros(5)
            command[:2] = tip, tilt
            value = op.alignment_metric(bench.intensity(command), geometry)
            if value > best_value:
                best, best_value = command, value
    return best


@pytest.fixture(scope="module")
def calibration(bench, aligned_flat) -> op.Calibration:
    return op.calibrate(bench, op.FastSensor(op.sidelobe_geometry(bench.config)), aligned_flat)


def test_bench_implements_the_optics_protocol(bench):
    assert isinstance(bench, op.Optics)
    frame = bench.get_frame()
    assert frame.image.shape == bench.frame_shape == (320, 320)
    second = bench.get_frame()
    assert second.counter == frame.counter + 1
    assert second.exposure_start_ns - frame.exposure_start_ns == 10_000_000  # 100 Hz
    assert frame.ready_ns - frame.exposure_start_ns == 8_000_000  # 5 ms exposure + 3 ms read-out


def test_energy_is_conserved_through_each_propagation(bench):
    """Parseval: the FFTs are unitary and the focal-plane mask is a pure phase."""
    pupil, focal, lyot, final = bench.fields(np.zeros(5))
    energy = lambda field: float(np.sum(np.abs(field.astype(np.complex128)) ** 2))  # noqa: E731
    assert energy(pupil) == pytest.approx(1.0, rel=1e-6)
    assert energy(focal) == pytest.approx(1.0, rel=1e-5)
    unstopped = scipy.fft.ifft2(focal.astype(np.complex128), norm="ortho")
    assert energy(unstopped) == pytest.approx(1.0, rel=1e-5)
    assert energy(final) == pytest.approx(energy(lyot), rel=1e-5)
    assert energy(lyot) < 0.5  # the undersized stop removes light


@pytest.mark.parametrize("config", [BenchConfig(), BenchConfig(pupil_pixels=30, detector_pixels=160)])
def test_matrix_transforms_equal_the_full_propagation(config, rng):
    """The hot path (matrix transforms over each plane's lit part) gives the detector crop of fields()."""
    bench = op.SimulatedBench(config)
    n, d = config.n_fft, config.detector_pixels
    start = n // 2 - d // 2
    for _ in range(3):
        command = rng.normal(0.0, 0.3, len(config.modes))
        full = np.fft.fftshift(bench.fields(command)[-1])[start : start + d, start : start + d]
        fast = bench._detector_field(command)
        assert np.abs(fast - full).max() <= 1e-6 * np.abs(full).max()
    boxes = bench._propagator.boxes
    assert max(boxes["pupil"] + boxes["focal"] + boxes["lyot"]) < n / 2  # the pruning is real


def test_matrix_transforms_without_a_mask_image_the_stopped_pupil():
    """A mask of ones leaves no focal box: the detector sees the pupil through the stop alone."""
    bench = op.SimulatedBench(BenchConfig(pupil_pixels=16, detector_pixels=64))
    bench._set_masks(fpm=np.ones_like(bench._fpm))
    assert bench._propagator.boxes["focal"] == (0, 0)
    command = np.array([0.1, -0.2, 0.05, 0.0, 0.1])
    pupil = bench.fields(command)[0] * bench._lyot
    n, d = bench.config.n_fft, bench.config.detector_pixels
    start = n // 2 - d // 2
    expected = np.fft.fftshift(np.abs(scipy.fft.fft2(pupil, norm="ortho")) ** 2)[start : start + d, start : start + d]
    np.testing.assert_allclose(bench.intensity(command), expected, atol=1e-6 * expected.max())


ODD_LIGHT_BENCH = BenchConfig(pupil_pixels=16, detector_pixels=63, frame_rate=1e3, exposure=4e-4, readout_time=2e-4)


@pytest.mark.parametrize("config", [BenchConfig(), ODD_LIGHT_BENCH])
def test_intensity_is_the_centred_crop_of_the_detector_plane(config, rng):
    """intensity() reads the crop out of the FFT layout in blocks: the same as shifting the plane."""
    bench = op.SimulatedBench(config)
    n, d = config.n_fft, config.detector_pixels
    start = n // 2 - d // 2
    for _ in range(2):
        command = rng.normal(0.0, 0.3, len(config.modes))
        final = bench.fields(command)[-1]
        expected = np.fft.fftshift(np.abs(final.astype(np.complex128)) ** 2)[start : start + d, start : start + d]
        assert np.allclose(bench.intensity(command), expected, rtol=1e-5, atol=1e-6 * expected.max())


SAMPLERS = [False, pytest.param(True, marks=pytest.mark.skipif(not compiled_available(), reason="numba missing"))]


@pytest.mark.skipif(not compiled_available(), reason="numba missing")
def test_the_compiled_squared_modulus_is_numpys(rng):
    """The Fourier image's |field|^2 and photons, one compiled pass or numpy's three: the same floats."""
    config = BenchConfig(pupil_pixels=16, detector_pixels=64, seed=1)
    benches = [op.SimulatedBench(config, compiled_noise=compiled) for compiled in (False, True)]
    command = rng.normal(0.0, 0.1, len(config.modes))
    numpy_image, compiled_image = (bench.intensity(command) for bench in benches)
    assert compiled_image.dtype == np.float32 and np.array_equal(numpy_image, compiled_image)
    numpy_counts, compiled_counts = (bench._expected_counts(command, 3.7e5) for bench in benches)
    assert np.array_equal(numpy_counts, compiled_counts)


@pytest.mark.parametrize("compiled", SAMPLERS, ids=["numpy", "compiled"])
def test_shot_noise_is_poisson_for_every_mean(compiled):
    """The bench's shot noise (ttlqg.optics.photons) is Poisson: mean, variance, P(0), P(1).

    Tolerances are 5 standard errors of each estimate over 200 x 4096 draws. The means
    cover every branch: dark pixels, the table, its edge, the small remainder, numpy's
    sampler beyond. Drawing Poisson(mu) instead of 1 + Poisson(lambda - E_1) for a lit
    pixel, or dropping the remainder below the table's step, moves them far beyond.
    """
    config = BenchConfig(pupil_pixels=16, detector_pixels=64, read_noise=0.0, seed=3)
    bench = op.SimulatedBench(config, compiled_noise=compiled)
    assert bench.shot_noise_sampler == ("compiled" if compiled else "numpy")
    means = np.array([0.0, 1e-3, 0.05, 0.7, 3.0, 7.0 + 1 / 32, 29.97, 40.0, 300.0, 2500.0, 1e5])
    expected = np.repeat(means, 64 * 64 // means.size + 1)[: 64 * 64].reshape(64, 64)
    frames = np.array([bench._detect(expected) for _ in range(200)])
    for value in means:
        counts = frames[:, expected == value].ravel()
        n = counts.size
        assert np.array_equal(counts, np.round(counts))
        if value == 0:
            assert not counts.any()
            continue
        assert abs(counts.mean() - value) <= 5 * np.sqrt(value / n)
        # Var of the sample variance of a Poisson: (lambda + 2 lambda^2) / n.
        assert abs(counts.var() - value) <= 5 * np.sqrt((value + 2 * value**2) / n)
        for k in (0, 1):
            p = np.exp(-value) * value**k  # k! = 1 for k = 0, 1
            assert abs(np.mean(counts == k) - p) <= 5 * np.sqrt(p * (1 - p) / n) + 1e-12


def test_exponentials_by_inversion_are_exp1():
    """photons.standard_exponential: Exp(1) moments, distribution and tail; finite, bounded by 24 ln 2.

    5 standard errors over 2 million draws (the tail probabilities at 10 mean lambda in the
    hundreds of pixels of a frame).
    """
    draws = photons.standard_exponential(np.random.default_rng(11), np.empty(2_000_000, np.float32))
    n = draws.size
    assert draws.dtype == np.float32 and np.all(np.isfinite(draws))
    assert draws.min() >= 0 and draws.max() <= 24 * np.log(2) + 1e-5
    assert abs(draws.mean() - 1.0) <= 5 / np.sqrt(n)
    assert abs(draws.var() - 1.0) <= 5 * np.sqrt(8 / n)  # the fourth central moment of Exp(1) is 9
    for x in (0.01, 1.0, 5.0, 10.0):
        p = np.exp(-x)
        assert abs(np.mean(draws > x) - p) <= 5 * np.sqrt(p * (1 - p) / n)
    assert scipy.stats.kstest(draws[:200_000], "expon").pvalue > 1e-4


@pytest.mark.parametrize("compiled", SAMPLERS, ids=["numpy", "compiled"])
def test_shot_noise_counts_have_the_poisson_distribution(compiled):
    """The whole histogram, where the small remainder's arrivals matter most (chi-square, seeded).

    At 0.06 photons a pixel reads 2 or more only through the small remainder's second
    arrival (1.7e-3 of the draws, about 170 of 100 000): without it the test fails at once.
    """
    means = np.array([0.06, 1.03, 5.06, 29.999])
    image = np.repeat(means, 1024).astype(np.float32)
    noise = photons.ShotNoise.for_image(image, np.random.default_rng(21), compiled=compiled)
    frames = np.array([noise.sample(image, np.empty(image.size, np.float32)) for _ in range(100)])
    for index, value in enumerate(means):
        counts = frames[:, index * 1024 : (index + 1) * 1024].ravel().astype(np.int64)
        edges = np.arange(int(scipy.stats.poisson.ppf(1 - 1e-6, value)) + 1)  # bins 0 .. K-1, then >= K
        observed = np.bincount(np.minimum(counts, edges[-1]), minlength=edges.size)
        expected = scipy.stats.poisson.pmf(edges, value) * counts.size
        expected[-1] = scipy.stats.poisson.sf(edges[-1] - 1, value) * counts.size
        keep = expected >= 5  # pool the sparse tail into the last kept bin
        last = np.flatnonzero(keep)[-1]
        observed = np.append(observed[:last], observed[last:].sum())
        expected = np.append(expected[:last], expected[last:].sum())
        if value < 0.1:
            assert observed[2:].sum() > 100  # the remainder's arrivals are there
        assert scipy.stats.chisquare(observed, expected).pvalue > 1e-4, (value, observed, expected.round(1))


@pytest.mark.parametrize("which", [0, 1], ids=["fine", "coarse"])
def test_table_inversion_is_the_poisson_quantile(rng, which):
    """PoissonTable.invert is scipy's Poisson quantile draw by draw, far tails included (the bisection)."""
    table = poisson_tables()[which]
    row = rng.integers(0, table.means.size, 20000)
    uniform = rng.random(20000)
    uniform[:200] = 1.0 - rng.random(200) * 1e-12  # the far upper tail: past the forward steps
    uniform[200:300] = rng.random(100) * 1e-12  # the far lower tail (the coarse rows' windows start above 0)
    uniform[300:310] = 0.0  # scipy's quantile of 0 is -1 (the support's edge); the draw is the window's start
    expected = scipy.stats.poisson.ppf(uniform, table.means[row])
    expected[300:310] = table.offset[row[300:310]]
    assert np.array_equal(table.invert(row, uniform), expected)


@pytest.mark.skipif(not compiled_available(), reason="numba missing")
def test_the_compiled_sampler_gives_numpys_counts(rng):
    """Same seed, same counts: the compiled loop and numpy's vectorised sums, pools topped up or not."""
    means = np.concatenate([[0.0, 1e-4, 0.3, 2.0, 11.0, 29.99, 30.0, 31.0, 400.0, 527.9, 528.0, 5e4],
                            rng.exponential(5.0, 4000), rng.exponential(200.0, 1000)])
    image = rng.permutation(np.repeat(means, 3)).astype(np.float32)
    # Pools far too small (topped up in the frame), only the coarse one too small, and ample.
    for lit, coarse in ((10.0, 10.0), (1e5, 10.0), (1e5, 1e5)):
        samplers = [
            photons.ShotNoise(image.size, np.random.default_rng(4), lit, coarse, compiled=c) for c in (False, True)
        ]
        for _ in range(5):
            first, second = (s.sample(image, np.empty(image.size, np.float32)) for s in samplers)
            assert np.array_equal(first, second)


def test_the_compiled_sampler_compiles_once_and_later_processes_load_it(tmp_path):
    """numba's disk cache serves a new process: the second one adds no cache file (a closure's never hit)."""
    import os
    import subprocess
    import sys

    pytest.importorskip("numba")
    code = ("import numpy as np; from ttlqg.optics import photons; "
            "s = photons.ShotNoise(4096, np.random.default_rng(0), 3000.0, 100.0, compiled=True); "
            "s.sample(np.linspace(0, 600, 4096, dtype=np.float32), np.empty(4096, np.float32))")  # fmt: skip
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}

    def cache_files():
        return sorted(p.name for p in tmp_path.rglob("*") if p.is_file())

    for _ in range(2):
        subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=120)
        if _ == 0:
            first = cache_files()
    assert first and cache_files() == first


def test_compiled_sampler_without_numba_is_refused(monkeypatch):
    monkeypatch.setattr(photons, "_compiled_kernel", lambda: None)
    with pytest.raises(ParameterError, match="numba"):
        photons.ShotNoise(16, np.random.default_rng(0), 4.0, compiled=True)
    assert photons.ShotNoise(16, np.random.default_rng(0), 4.0).sampler == "numpy"


@pytest.mark.parametrize("pixels", [64, 63])  # an even and an odd pixel count
def test_read_noise_is_gaussian_and_independent(pixels):
    """Box-Muller read noise (SimulatedBench._draw_read_noise): N(0, sigma^2) moments, quantiles, no pairing.

    Over 100 frames (~4e5 draws) the mean, variance and fourth moment are held to 5
    standard errors, the KS distance to its 0.1% critical value, and the correlation of
    the two draws that share a radius and an angle (the first and second halves of a
    frame) to 5 standard errors: reusing one angle for both, or using sqrt(E) for the
    radius, fails them.
    """
    config = BenchConfig(pupil_pixels=16, detector_pixels=pixels, read_noise=2.5, seed=5)
    bench = op.SimulatedBench(config)
    frames = []
    for _ in range(100):
        bench._draw_noise()
        frames.append(bench._read_noise.reshape(-1).astype(np.float64) / config.read_noise)
    draws = np.concatenate(frames)
    n = draws.size
    assert abs(draws.mean()) <= 5 / np.sqrt(n)
    assert abs(draws.var() - 1) <= 5 * np.sqrt(2 / n)
    assert abs(np.mean(draws**4) - 3) <= 5 * np.sqrt(96 / n)
    assert scipy.stats.kstest(draws, "norm").statistic <= 1.95 / np.sqrt(n)
    half = (pixels * pixels) // 2
    pairs = np.array([(f[:half], f[-half:]) for f in frames]).transpose(1, 0, 2).reshape(2, -1)
    assert abs(np.corrcoef(pairs)[0, 1]) <= 5 / np.sqrt(pairs.shape[1])
    assert abs(np.corrcoef(pairs[0] ** 2, pairs[1] ** 2)[0, 1]) <= 5 / np.sqrt(pairs.shape[1])


def test_noise_drawn_ahead_gives_the_same_frames():
    """prepare_noise() (what the real-time bench calls while idle) does not change the frames."""
    ahead, inline = op.SimulatedBench(BenchConfig(seed=7)), op.SimulatedBench(BenchConfig(seed=7))
    for _ in range(3):
        ahead.prepare_noise()
        ahead.prepare_noise()  # a second call draws nothing
        assert np.array_equal(ahead.get_frame().image, inline.get_frame().image)


def test_side_lobe_lies_where_the_geometry_says(bench, aligned_flat):
    geometry = op.sidelobe_geometry(bench.config)
    otf = np.abs(np.fft.fft2(bench.intensity(aligned_flat)))
    otf[geometry.central_mask()] = 0.0
    otf[:, otf.shape[1] // 2 :] = 0.0  # keep the +xi_0 half (FFT layout: positive first)
    ky, kx = np.unravel_index(np.argmax(otf), otf.shape)
    kx = kx - otf.shape[1] if kx > otf.shape[1] // 2 else kx
    assert abs(ky) <= 0 + 0.5 * geometry.radius
    assert abs(kx - geometry.center[1]) <= 0.5 * geometry.radius
    # The side lobe holds its energy inside the disc the geometry predicts.
    full = np.abs(np.fft.fft2(bench.intensity(aligned_flat))) ** 2
    ring = np.zeros_like(full, dtype=bool)
    ky, kx = np.meshgrid(*(np.fft.fftfreq(n) * n for n in full.shape), indexing="ij")
    distance = np.hypot(ky - geometry.center[0], kx - geometry.center[1])
    ring = (distance > geometry.radius) & (distance < 1.5 * geometry.radius)
    assert full[geometry.sidelobe_mask()].sum() > 50 * full[ring].sum()


def test_blocked_pinhole_shows_no_fringes(aligned_flat):
    blocked = op.SimulatedBench(BenchConfig())
    blocked._set_masks(stop=blocked._lyot_main)  # the pinhole covered
    open_bench = op.SimulatedBench(BenchConfig())
    geometry = op.sidelobe_geometry(open_bench.config)
    assert op.alignment_metric(blocked.intensity(aligned_flat), geometry) < 1e-6 * op.alignment_metric(
        open_bench.intensity(aligned_flat), geometry
    )


def test_pure_tip_moves_the_image_as_expected():
    """Without coronagraph and pinhole, tip a moves the PSF by 2a/pi lambda/D along x."""
    plain = op.SimulatedBench(BenchConfig(misalignment=(0.0, 0.0), static_aberration={}))
    n = plain.config.n_fft
    full_pupil = np.fft.ifftshift(np.hypot(*np.meshgrid(np.arange(n) - n // 2, np.arange(n) - n // 2)) <= n / 2)
    plain._set_masks(fpm=np.ones_like(plain._fpm), stop=full_pupil.astype(np.float32))
    y, x = np.mgrid[: plain.frame_shape[0], : plain.frame_shape[1]]
    for tip in (0.0, 0.3, -0.5):
        command = np.zeros(5)
        command[0] = tip
        image = plain.intensity(command)
        centroid_x = (image * x).sum() / image.sum()
        expected = plain.frame_shape[1] // 2 + 2 * tip / np.pi * plain.config.sampling
        assert centroid_x == pytest.approx(expected, abs=0.05 * plain.config.sampling)
        assert (image * y).sum() / image.sum() == pytest.approx(plain.frame_shape[0] // 2, abs=0.05)


def test_single_matrix_equals_the_fft_chain(bench, calibration, rng):
    image = bench.get_frame().image.astype(np.float64)
    chain = calibration.measure(image)
    exact = calibration.linear_measurement(np.float64)
    np.testing.assert_allclose(exact(image), chain, rtol=1e-10, atol=1e-10 * np.abs(chain).max())
    fast = calibration.linear_measurement(np.float32)
    single = fast(image.astype(np.float32))
    # float32 accumulates ~1e5 products: allow a few hundred float32 epsilons of the scale.
    scale = np.abs(fast.matrix).max() * np.abs(image).sum()
    assert np.abs(single - chain).max() <= 300 * np.finfo(np.float32).eps * scale / np.sqrt(image.size)
    out = np.empty(len(bench.modes), dtype=np.float32)
    assert fast(image.astype(np.float32), out=out) is out


def test_calibration_reconstructs_small_combinations(bench, calibration, rng):
    assert calibration.n_kept == len(bench.modes)
    errors = []
    for _ in range(8):
        combination = rng.uniform(-0.05, 0.05, 5)
        bench.set_dm("calibration", combination)
        measured = calibration.measure(op.calibration.average_frames(bench, 4))
        errors.append(measured - combination)
    bench.set_dm("calibration", np.zeros(5))
    rms = float(np.sqrt(np.mean(np.square(errors))))
    assert rms < 0.01  # radians RMS, for pokes up to 0.05


def test_linearity_unit_slope_low_cross_talk_and_saturation(bench, calibration):
    result = op.measure_linearity(bench, calibration, amplitude=0.6, n_amplitudes=25)
    linear = result.linear_range()
    assert np.all(linear >= 0.1), linear
    own, cross = result.slopes(0.1)
    assert np.all(np.abs(own - 1) <= 0.05) and np.all(cross <= 0.05)
    saturated, _ = result.slopes(0.6)
    assert np.all(saturated < 0.92)  # outside the linear range the response falls away


def test_alignment_recovers_the_injected_misalignment():
    bench = op.SimulatedBench(BenchConfig(static_aberration={}, seed=2))
    result = op.align(bench, op.sidelobe_geometry(bench.config))
    fine_step = result.fine[0][1] - result.fine[0][0]
    truth = -np.array(bench.config.misalignment)
    # Measured over seeds 0-3: tip within 0.02, tilt (across the pinhole, where the
    # fringe power varies least) within 0.25 of the fine step.
    assert np.all(np.abs(result.best_flat[:2] - truth) <= 0.5 * fine_step)
    np.testing.assert_array_equal(bench.dm_channel("flat"), result.best_flat)


def test_alignment_that_cannot_converge():
    bench = op.SimulatedBench(BenchConfig(misalignment=(0.95, 0.0), static_aberration={}))
    with pytest.raises(op.AlignmentError, match="did not converge"):
        op.align(bench, op.sidelobe_geometry(bench.config), coarse_span=0.4, coarse_points=5, fine_points=3)


class _DeadMirror(op.SimulatedBench):
    """A bench whose mirror ignores every command."""

    def set_dm(self, channel, command):
        return None


def test_calibration_that_sees_no_response():
    dead = _DeadMirror(BenchConfig())
    with pytest.raises(op.CalibrationError, match="no response"):
        op.calibrate(dead, op.FastSensor(op.sidelobe_geometry(dead.config)), np.zeros(5), n_average=2)


def test_alignment_check_passes_at_the_best_flat_and_catches_drift(bench, calibration):
    assert op.check_alignment(bench, calibration) is calibration
    drifted = op.SimulatedBench(BenchConfig(seed=4))
    drifted._offset = drifted._offset.copy()
    drifted._offset[0] += 0.05  # the beam moved on the mask after calibration
    with pytest.raises(op.AlignmentError, match="failed after 0 realignment"):
        op.check_alignment(drifted, calibration, attempts=0)
    recovered = op.check_alignment(drifted, calibration, attempts=1)
    assert recovered is not calibration
    assert recovered.best_flat[0] == pytest.approx(calibration.best_flat[0] - 0.05, abs=0.02)


def test_bad_frames_and_commands(bench, calibration):
    sensor = calibration.sensor
    with pytest.raises(tt.ShapeError, match=r"image must have shape \(320, 320\), got \(10, 10\)"):
        sensor.features(np.zeros((10, 10)))
    with pytest.raises(tt.ShapeError, match="real numeric"):
        sensor.features(np.zeros((320, 320), dtype=complex))
    image = np.ones((320, 320))
    image[3, 4] = np.nan
    with pytest.raises(tt.NonFiniteError, match=r"1 NaN/inf pixel\(s\), first at \[3, 4\]"):
        calibration.measure(image)
    with pytest.raises(tt.ParameterError, match="channel must be one of"):
        bench.set_dm("tweeter", np.zeros(5))
    with pytest.raises(tt.ShapeError, match=r"command must have shape \(5,\)"):
        bench.set_dm("flat", np.zeros(3))
    with pytest.raises(tt.ParameterError, match="exposure must be <="):
        bench.exposure = 0.5


def test_configuration_is_validated_and_round_trips(tmp_path):
    with pytest.raises(tt.ParameterError, match="pinhole_offset"):
        BenchConfig(pinhole_offset=1.0)
    with pytest.raises(tt.ParameterError, match="exposure"):
        BenchConfig(exposure=0.02)
    with pytest.raises(tt.ParameterError, match="modes must be among"):
        BenchConfig(modes=("tip", "tilt", "waffle"))
    path = tmp_path / "bench.json"
    BenchConfig(seed=5).save(path)
    assert BenchConfig.load(path) == BenchConfig(seed=5)


def test_commands_are_clipped_and_flagged(bench):
    bench.set_dm("disturbance", np.full(5, 0.8))
    bench.set_dm("correction", np.full(5, 0.8))
    np.testing.assert_array_equal(bench.dm_shape(), np.full(5, bench.max_command) + bench.dm_channel("flat") * 0)
    assert bench.clipped
    bench.set_dm("disturbance", np.zeros(5))
    bench.set_dm("correction", np.zeros(5))
    bench.dm_shape()
    assert not bench.clipped


def test_calibration_file_round_trip(tmp_path, bench, calibration):
    path = calibration.save(tmp_path / "calibration.h5")
    again = op.Calibration.load(path)
    image = bench.get_frame().image
    np.testing.assert_allclose(again.measure(image), calibration.measure(image), rtol=1e-12, atol=1e-15)
    import h5py

    with h5py.File(path) as handle:
        assert handle.attrs["schema"] == "ttlqg.fast_calibration" and handle.attrs["version"] == 2


def test_a_version_1_calibration_file_still_loads(tmp_path, bench, calibration):
    """The first layout (ttlqg.optics.files' docstring), written here as 0.1 wrote it."""
    import json

    import h5py

    path = tmp_path / "v1.h5"
    geometry = calibration.sensor.geometry
    with h5py.File(path, "w") as handle:
        handle.attrs.update(schema="ttlqg.fast_calibration", version=1, software_version="0.1.0", units="rad rms",
                            modes=json.dumps(list(calibration.modes)), created_utc="2026-01-01T00:00:00+00:00")
        for name in ("command_matrix", "interaction", "reference_features", "best_flat", "singular_values",
                     "validation_error", "measurement_noise"):
            handle[name] = getattr(calibration, name)
        group = handle.create_group("geometry")
        group.attrs.update(shape=list(geometry.shape), center=list(geometry.center), radius=geometry.radius,
                           central_radius=geometry.central_radius, sampling=geometry.sampling,
                           region_radius=calibration.sensor.region_radius, n_kept=calibration.n_kept,
                           amplitude=calibration.amplitude)  # fmt: skip
    again = op.Calibration.load(path)
    image = bench.get_frame().image
    np.testing.assert_allclose(again.measure(image), calibration.measure(image), rtol=1e-12, atol=1e-15)
    assert again.n_kept == calibration.n_kept and again.modes == calibration.modes




class _BackloggedCamera:
    """A free-running camera a busy client reads late: when the mirror moves, two frames
    exposed under the old shape (one published, one in flight) are still to come."""

    modes = ("tip", "tilt")
    frame_shape = (4, 4)
    max_command = 1.0
    exposure = 1e-3
    monotonic_clock = True

    def __init__(self):
        self._shape = np.zeros(2)
        self._queue: list[tuple[float, int]] = []
        self._counter = 0

    def set_dm(self, channel, command):
        exposed = time.monotonic_ns() - 1_000_000
        self._queue = [(float(self._shape[0]), exposed - 1_000_000), (float(self._shape[0]), exposed)]
        self._shape = np.asarray(command, dtype=float)

    def get_frame(self):
        self._counter += 1
        value, start = self._queue.pop(0) if self._queue else (float(self._shape[0]), time.monotonic_ns())
        return op.Frame(np.full(self.frame_shape, 100.0 + value), self._counter, start, start + 1)


def test_averaging_drops_every_frame_exposed_before_the_command():
    """A camera on the host's clock: frames exposed under the previous command never enter
    the mean, however many wait; without the clock only ``settle`` guards (and here fails)."""
    camera = _BackloggedCamera()
    camera.set_dm("flat", [0.5, 0.0])
    np.testing.assert_array_equal(op.calibration.average_frames(camera, 3), 100.5)
    camera.monotonic_clock = False
    camera.set_dm("flat", [0.7, 0.0])
    stale = op.calibration.average_frames(camera, 3)  # one stale frame past the settle frame
    np.testing.assert_allclose(stale, 100.0 + (0.5 + 0.7 + 0.7) / 3)
