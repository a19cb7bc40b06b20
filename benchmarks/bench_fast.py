"""FAST measurement speed: one matrix product against the FFT chain, and the bench's frame time.

Run: python benchmarks/bench_fast.py   (or `make bench`)

All timed in the same run on the same 320 x 320 frame. Targets: the float32 single
matrix at least 30x faster than the FFT chain and under 100 microseconds; the
simulated bench sustaining 100 Hz on one core (frame time under 10 ms).
"""

from __future__ import annotations

import timeit

import numpy as np

from ttlqg import optics as op
from ttlqg.optics.budget import measure_frame_cost

TARGET_RATIO = 30.0
TARGET_SECONDS = 100e-6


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
    frame = best_per_call(bench.get_frame, 50, repeats=3)
    expected = bench.intensity(flat) * (bench.config.source_flux * bench.config.exposure)
    rng = np.random.default_rng(0)
    poisson = best_per_call(lambda: rng.poisson(expected), 20, repeats=3)
    # The bench's shot and read noise once the image-independent part is drawn (what the
    # real-time bench leaves on the critical path), timed per call with that part drawn
    # outside the timer.
    detect = []
    for _ in range(60):
        bench.prepare_noise()
        start = timeit.default_timer()
        bench._detect(expected)
        detect.append(timeit.default_timer() - start)
    detect = float(np.percentile(detect, 10))
    print(f"FFT chain (validate, FFT, side lobe, inverse FFT, project): {chain * 1e6:9.1f} us")
    print(f"single matrix, float64:                                   {fast64 * 1e6:9.1f} us ({chain / fast64:6.1f}x)")
    print(f"single matrix, float32, preallocated output:              {fast32 * 1e6:9.1f} us ({chain / fast32:6.1f}x)")
    verdict = "meets" if chain / fast32 >= TARGET_RATIO and fast32 <= TARGET_SECONDS else "MISSES"
    print(f"{verdict} the target of >= {TARGET_RATIO:.0f}x and <= {TARGET_SECONDS * 1e6:.0f} us")
    print(
        f"shot + read noise on the critical path: numpy Poisson per pixel {poisson * 1e3:5.2f} ms, "
        f"first-photon draw prepared ahead {detect * 1e3:5.2f} ms ({poisson / detect:4.1f}x)"
    )
    print(
        f"simulated bench frame (3 FFTs of {bench.config.n_fft}^2, noise): {frame * 1e3:6.2f} ms "
        f"-> {1 / frame:5.0f} Hz on one core ({'meets' if frame < 0.01 else 'MISSES'} 100 Hz)"
    )
    # Fourier against quadratic image, same run, each bench timed warm as a real-time bench
    # process times itself (frame with its shot noise; the next frame's noise drawn apart).
    for pupil, detector in ((60, 320), (30, 160), (16, 64)):
        costs = {}
        for fidelity in ("fourier", "quadratic"):
            config = op.BenchConfig(pupil_pixels=pupil, detector_pixels=detector, fidelity=fidelity)
            costs[fidelity] = measure_frame_cost(op.SimulatedBench(config), n_frames=60)
        f, q = costs["fourier"], costs["quadratic"]
        print(
            f"{detector} x {detector} frame p50/p99: fourier {f.frame_p50 * 1e3:.3f}/{f.frame_p99 * 1e3:.3f} ms,"
            f" quadratic {q.frame_p50 * 1e3:.3f}/{q.frame_p99 * 1e3:.3f} ms ({f.frame_p50 / q.frame_p50:.1f}x);"
            f" noise drawn ahead p99 {f.noise_p99 * 1e3:.3f} ms"
        )


if __name__ == "__main__":
    main()
