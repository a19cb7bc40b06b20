"""Real-time timing on the shared simulated bench: dropped frames and latency.

Run: python benchmarks/bench_realtime.py [--frames-100hz 10000] [--frames-1khz 20000]
(or `make bench`, which runs shorter defaults).

1. 100 Hz, the 320 x 320 SEAL-like bench, sleep-then-spin: dropped frames (the paper
   lost at most 1 per 1000; target 0) and the exposure-to-command latency median, p99
   and max as a fraction of the frame.
2. The same at 100 Hz on the demo's 160 x 160 bench (2 ms per simulated frame instead
   of 6-7 ms).
3. 1 kHz, a lightweight 64 x 64 bench, both scheduling modes: dropped-frame fraction
   (target at most 0.3%).

Numbers depend on the machine and its load (a shared VM steals milliseconds at a time);
read them as what this machine did in this run.
"""

from __future__ import annotations

import argparse

import ttlqg as tt
from ttlqg import realtime as rt
from ttlqg.optics import BenchConfig

LIGHT_1KHZ = dict(
    pupil_pixels=16,
    detector_pixels=64,
    frame_rate=1000.0,
    exposure=0.0004,
    readout_time=0.0002,
    dm_time_constant=0.0001,
    source_flux=2e10,
)


def run(config: BenchConfig, n_frames: int, scheduling: str, pin: bool = False) -> rt.ExperimentResult:
    experiment = rt.Experiment(rt.Sine(0.02, 3.0), n_frames / config.frame_rate, config=config)
    calibration = experiment.prepare()
    realtime = rt.Experiment(
        rt.Sine(0.02, 3.0),
        n_frames / config.frame_rate,
        config=config,
        calibration=calibration,
        offline=False,
        scheduling=scheduling,
        verify_alignment=False,
    )
    return realtime.run(tt.Integrator(0.3))


def report(label: str, result: rt.ExperimentResult) -> None:
    n = result.arrays["frame"].size
    latency = result.latency_percentiles()["exposure_to_command"]
    share = 100 * result.n_dropped / max(n, 1)
    print(
        f"{label:<34} {result.reason:<10} dropped {result.n_dropped:5d}/{n:<6d} ({share:5.2f}%)"
        f"  exposure->command p50 {latency[0]:.3f}  p99 {latency[1]:.3f}  max {latency[2]:.3f} frames"
    )


def main(frames_100hz: int = 2000, frames_1khz: int = 5000) -> None:
    report("100 Hz, 320x320, sleep-spin", run(BenchConfig(), frames_100hz, "sleep-spin"))
    report("100 Hz, 320x320, sleep-spin, pinned", run(BenchConfig(), frames_100hz, "sleep-spin", pin=True))
    demo_bench = BenchConfig(pupil_pixels=30, detector_pixels=160)  # what `ttlqg demo` runs
    report("100 Hz, 160x160 (demo), sleep-spin", run(demo_bench, frames_100hz, "sleep-spin"))
    light = BenchConfig(**LIGHT_1KHZ)
    for mode in ("sleep-spin", "spin"):
        report(f"1 kHz, 64x64, {mode}", run(light, frames_1khz, mode))
    print("targets: 0 dropped at 100 Hz; <= 0.3% at 1 kHz")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames-100hz", type=int, default=10_000)
    parser.add_argument("--frames-1khz", type=int, default=20_000)
    arguments = parser.parse_args()
    main(arguments.frames_100hz, arguments.frames_1khz)
