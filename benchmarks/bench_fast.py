"""FAST measurement speed: one matrix product against the FFT chain, and the bench's frame time.

Run: python benchmarks/bench_fast.py   (or `make bench`)

All timed in the same run. Targets: the float32 single matrix at least 30x faster than
the FFT chain on the 320 x 320 frame and under 100 microseconds; the simulated 320 x 320
frame at least 2x faster than today's (the bench of commit 8dcfdba, kept in
benchmarks/frame_baseline.py and timed in alternating blocks with this one); a 160 x 160
quadratic frame at 1 kHz under 0.3 ms; the quadratic frame's compiled call against its
numpy path (32 x 32 at 8 kHz, 64 x 64 and 160 x 160 at 1 kHz). Frames are timed with one BLAS thread, as the
bench process runs, with the shot-noise sampler the package picks (compiled when numba
is installed; both samplers are timed against each other first).
"""

from __future__ import annotations

import timeit

import numpy as np
from threadpoolctl import threadpool_limits

from ttlqg import optics as op
from ttlqg.optics import photons
from ttlqg.optics.budget import measure_frame_cost

try:
    from benchmarks.frame_baseline import BaselineBench
except ImportError:  # run as a script from benchmarks/
    from frame_baseline import BaselineBench

TARGET_RATIO = 30.0
TARGET_SECONDS = 100e-6
TARGET_SPEEDUP = 2.0  # the 320 x 320 frame against today's, same run
TARGET_QUADRATIC = 0.3e-3  # a 160 x 160 quadratic frame at 1 kHz, seconds
LIGHT_1KHZ = dict(frame_rate=1000.0, exposure=0.0004, readout_time=0.0002, dm_time_constant=0.0001, source_flux=2e10)


def best_per_call(function, number: int, repeats: int = 5) -> float:
    return min(timeit.repeat(function, number=number, repeat=repeats)) / number


def main() -> None:
    bench = op.SimulatedBench()
    geometry = op.sidelobe_geometry(bench.config)
    flat = np.zeros(len(bench.modes))
    flat[:2] = -np.array(bench.config.misalignment)
    calibration = op.calibrate(bench, op.FastSensor(geometry), flat)
    image64 = bench.get_frame().image.astype(np.float64)
    image32 = image64.astype(np.float32)
    single32 = calibration.linear_measurement(np.float32)
    single64 = calibration.linear_measurement(np.float64)
    out = np.empty(len(bench.modes), dtype=np.float32)
    chain = best_per_call(lambda: calibration.measure(image64), 50)
    fast64 = best_per_call(lambda: single64(image64), 500)
    fast32 = best_per_call(lambda: single32(image32, out=out), 2000)
    expected = bench.intensity(flat) * (bench.config.source_flux * bench.config.exposure)
    rng = np.random.default_rng(0)
    poisson = best_per_call(lambda: rng.poisson(expected), 20, repeats=3)
    print(f"FFT chain (validate, FFT, side lobe, inverse FFT, project): {chain * 1e6:9.1f} us")
    print(f"single matrix, float64:                                   {fast64 * 1e6:9.1f} us ({chain / fast64:6.1f}x)")
    print(f"single matrix, float32, preallocated output:              {fast32 * 1e6:9.1f} us ({chain / fast32:6.1f}x)")
    verdict = "meets" if chain / fast32 >= TARGET_RATIO and fast32 <= TARGET_SECONDS else "MISSES"
    print(f"{verdict} the target of >= {TARGET_RATIO:.0f}x and <= {TARGET_SECONDS * 1e6:.0f} us")
    with threadpool_limits(1):  # the bench process has one core (SharedBench)
        detect = []
        for _ in range(60):
            bench.prepare_noise()
            started = timeit.default_timer()
            bench._detect(expected)
            detect.append(timeit.default_timer() - started)
        detect = float(np.percentile(detect, 10))
        print(
            f"shot + read noise on the critical path: numpy Poisson per pixel {poisson * 1e3:5.2f} ms, "
            f"the bench's (its part drawn ahead) {detect * 1e3:5.2f} ms ({poisson / detect:4.1f}x)"
        )
        compare_samplers()
        compare_with_baseline()
        compare_fidelities()
        compare_frame_paths()


def compare_frame_paths() -> None:
    """The quadratic frame in one compiled call against its numpy path (the same frames, tested), interleaved."""
    from ttlqg.optics.frame_kernel import frame_kernel_reason

    print("quadratic frame, numpy path against the compiled frame (noise drawn ahead), interleaved:")
    light_8khz = dict(frame_rate=8000.0, exposure=1e-4, readout_time=6.25e-6, dm_time_constant=1.25e-5,
                      source_flux=1e10)  # fmt: skip  # the loop ladder's 8 kHz bench (loop_rates.py)
    for pupil, detector, timing in ((16, 32, light_8khz), (16, 64, LIGHT_1KHZ), (30, 160, LIGHT_1KHZ)):
        config = op.BenchConfig(pupil_pixels=pupil, detector_pixels=detector, fidelity="quadratic", **timing)
        compiled = op.SimulatedBench(config)
        reason = frame_kernel_reason(compiled)
        if reason is not None:
            print(f"  {detector} x {detector}: no compiled frame ({reason})")
            return
        numpy_path = op.SimulatedBench(config, compiled_frame=False)
        for bench in (compiled, numpy_path):
            for _ in range(50):
                critical(bench)()
        t_numpy, t_compiled, ratio = interleaved(critical(numpy_path), critical(compiled), rounds=21, frames=50)
        size = f"{detector} x {detector} at {config.frame_rate:g} Hz"
        print(f"  {size}: {t_numpy * 1e6:6.1f} -> {t_compiled * 1e6:6.1f} us ({ratio:4.2f}x)"
              f" of a {1e6 / config.frame_rate:g} us period")  # fmt: skip


def compare_samplers() -> None:
    """The shot-noise sampler's two implementations (same counts), on the images of two benches."""
    if not photons.compiled_available():
        print("shot noise, compiled sampler: numba is not installed (pip install 'ttlqg[fast]'); numpy's only")
        return
    print("shot noise on the critical path (the next frame's part drawn apart), numpy against compiled, interleaved:")
    quadratic = op.BenchConfig(pupil_pixels=30, detector_pixels=160, fidelity="quadratic", **LIGHT_1KHZ)
    for label, config in (("320 x 320 at 100 Hz", op.BenchConfig()), ("160 x 160 quadratic at 1 kHz", quadratic)):
        bench = op.SimulatedBench(config)
        c = bench.config
        image = (bench.intensity(-bench._offset) * (c.source_flux * c.exposure)).astype(np.float32)
        numpy_, compiled = (  # the same counts, from the same seed
            photons.ShotNoise.for_image(image, np.random.default_rng(1), compiled=f) for f in (False, True)
        )
        t_numpy, t_compiled, ratio = interleaved(sample_time(numpy_, image), sample_time(compiled, image))
        lit = float(np.mean(numpy_._first < image.reshape(-1)))
        times = f"{t_numpy * 1e3:6.3f} -> {t_compiled * 1e3:6.3f} ms ({ratio:4.2f}x)"
        print(f"  {label}: {times}, {100 * lit:.0f}% of the pixels lit")


def sample_time(sampler, image):
    """A function drawing the next frame's part ahead, then returning the time of the image's part."""
    out = np.empty_like(image)

    def draw() -> float:
        sampler.prepare()
        started = timeit.default_timer()
        sampler.sample(image, out)
        return timeit.default_timer() - started

    return draw


def interleaved(first, second, rounds: int = 15, frames: int = 10) -> tuple[float, float, float]:
    """Median per-frame seconds of two frame functions timed in alternating blocks, and the median ratio.

    Each round times a block of ``frames`` calls of each (which goes first alternates),
    so both see the same stretch of a shared machine; the ratio is the median over rounds
    of first / second. A function that returns a number returns its own time (the part
    of the call that counts); otherwise the whole call is timed.
    """
    a, b = [], []
    for index in range(rounds):
        order = ((first, a), (second, b)) if index % 2 == 0 else ((second, b), (first, a))
        for function, times in order:
            started = timeit.default_timer()
            own = [function() for _ in range(frames)]
            whole = timeit.default_timer() - started
            counted = sum(own) if all(isinstance(t, float) for t in own) else whole
            times.append(counted / frames)
    a, b = np.array(a), np.array(b)
    return float(np.median(a)), float(np.median(b)), float(np.median(a / b))


def compare_with_baseline() -> None:
    """Today's frame (benchmarks/frame_baseline.py, commit 8dcfdba) against the package's, same run."""
    print("frame, today's (8dcfdba) against this one, interleaved, one BLAS thread:")
    for pupil, detector in ((60, 320), (30, 160), (16, 64)):
        config = op.BenchConfig(pupil_pixels=pupil, detector_pixels=detector)
        old, new = BaselineBench(config), op.SimulatedBench(config)
        for bench in (old, new):  # warm: FFT plans, caches
            for _ in range(5):
                bench.get_frame()
        t_old, t_new, ratio = interleaved(old.get_frame, new.get_frame)
        verdict = ""
        if detector == 320:
            verdict = f" ({'meets' if ratio >= TARGET_SPEEDUP else 'MISSES'} the {TARGET_SPEEDUP:g}x target)"
        print(
            f"  {detector} x {detector}, whole frame (noise drawn inline): {t_old * 1e3:6.3f} -> {t_new * 1e3:6.3f} ms"
            f" ({ratio:4.2f}x){verdict}"
        )

        c_old, c_new, c_ratio = interleaved(critical(old), critical(new))
        o_old, o_new, o_ratio = interleaved(image(old), image(new))
        print(
            f"  {detector} x {detector}, critical path (noise drawn ahead): {c_old * 1e3:6.3f} -> {c_new * 1e3:6.3f} ms"
            f" ({c_ratio:4.2f}x); image alone {o_old * 1e3:6.3f} -> {o_new * 1e3:6.3f} ms ({o_ratio:4.2f}x)"
        )


def critical(bench):
    """A frame function timing what the real-time bench computes between exposure start and read-out.

    The next frame's noise is drawn first, untimed, as the bench process draws it while idle.
    """

    def frame() -> float:
        bench.prepare_noise()
        started = timeit.default_timer()
        bench.get_frame()
        return timeit.default_timer() - started

    return frame


def image(bench):
    """The noise-free image at the flat that cancels the bench's static offset."""
    flat = -bench._offset
    return lambda: bench.intensity(flat)


def compare_fidelities() -> None:
    """Fourier against quadratic image, each bench timed warm as a real-time bench process times itself."""
    print("Fourier against quadratic image (frame with its shot noise; the next frame's noise drawn apart):")
    cases = [((60, 320), {}), ((30, 160), {}), ((16, 64), {}), ((30, 160), LIGHT_1KHZ), ((16, 64), LIGHT_1KHZ)]
    for (pupil, detector), timing in cases:
        costs = {}
        for fidelity in ("fourier", "quadratic"):
            config = op.BenchConfig(pupil_pixels=pupil, detector_pixels=detector, fidelity=fidelity, **timing)
            costs[fidelity] = measure_frame_cost(op.SimulatedBench(config), n_frames=200)
        f, q = costs["fourier"], costs["quadratic"]
        rate = f"{config.frame_rate:g} Hz"
        verdict = ""
        if detector == 160 and timing:
            verdict = f" ({'meets' if q.frame_p50 < TARGET_QUADRATIC else 'MISSES'} the 0.3 ms target)"
        print(
            f"  {detector} x {detector} at {rate}, p50/p99: fourier {f.frame_p50 * 1e3:.3f}/{f.frame_p99 * 1e3:.3f} ms,"
            f" quadratic {q.frame_p50 * 1e3:.3f}/{q.frame_p99 * 1e3:.3f} ms ({f.frame_p50 / q.frame_p50:.1f}x)"
            f"{verdict}; noise drawn ahead p99 {f.noise_p99 * 1e3:.3f}/{q.noise_p99 * 1e3:.3f} ms"
        )


if __name__ == "__main__":
    main()
