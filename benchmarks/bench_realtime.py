"""Real-time timing on the shared simulated bench: dropped frames and latency.

Run: python benchmarks/bench_realtime.py [--frames-100hz 10000] [--frames-1khz 20000]
(or `make bench`, which runs shorter defaults).

0. The host's own stalls, the baseline of this run: a process spinning on one CPU (the
   other idle) records every gap of its clock, then sleeps 8.7 ms at a time and records
   how late it wakes (a guest whose idle vCPU halts waits for the host to run it again);
   a stall longer than a loop's slack drops a frame whatever the code does. Measured
   before and after the runs.
1. 100 Hz, the 320 x 320 SEAL-like bench, sleep-then-spin, unpinned and pinned: dropped
   frames (the paper lost at most 1 per 1000; target 0) and the exposure-to-command
   latency median, p99 and max as a fraction of the frame.
2. The same at 100 Hz on the demo's 160 x 160 bench.
3. 1 kHz, a lightweight 64 x 64 bench, both scheduling modes, unpinned and pinned:
   dropped-frame fraction (target at most 0.3%).

Each run's drops are split by cause: "bench" (the image came more than half the loop's
slack late, or never came) and "loop" (the image was on time, the command was not).

Numbers depend on the machine and its load (a shared VM steals milliseconds at a time);
read them as what this machine did in this run.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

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


DEMO_BENCH = BenchConfig(pupil_pixels=30, detector_pixels=160)  # what `ttlqg demo` runs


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
        pin_cpus=pin,
    )
    return realtime.run(tt.Integrator(0.3))


def host_stalls(seconds: float) -> str:
    """Spin on each CPU in turn for ``seconds`` and summarise the gaps of the clock."""
    previous = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    parts = []
    for cpu in sorted(previous) if previous is not None else [None]:
        if cpu is not None:
            os.sched_setaffinity(0, {cpu})
        gaps = []
        last = time.monotonic_ns()
        end = last + round(seconds * 1e9)
        while last < end:
            now = time.monotonic_ns()
            if now - last > 200_000:
                gaps.append(now - last)
            last = now
        wakes = _wake_lateness(seconds / 2)
        gaps = np.array(gaps) / 1e6
        per_minute = 60.0 / seconds
        counts = "  ".join(f">={t:g} ms {per_minute * np.sum(gaps >= t):5.0f}" for t in (0.5, 1, 2, 5))
        late = ", ".join(f">={t:g} ms {1000 * np.mean(wakes >= t):4.1f}" for t in (1, 3))
        parts.append(
            f"cpu {cpu}: spinning, gaps {counts} per minute, longest {gaps.max() if gaps.size else 0:5.1f} ms;"
            f" sleeping 8.7 ms, woken late {late} per 1000, latest {wakes.max():5.1f} ms"
        )
    if previous is not None:
        os.sched_setaffinity(0, previous)
    return "".join(f"\n  {part}" for part in parts)


def _wake_lateness(seconds: float) -> np.ndarray:
    """How late (ms) sleeps of 8.7 ms wake up: an idle vCPU may wait for the host to run it."""
    late = []
    end = time.monotonic_ns() + round(seconds * 1e9)
    while time.monotonic_ns() < end:
        target = time.monotonic_ns() + 8_700_000
        time.sleep(8.7e-3)
        late.append(time.monotonic_ns() - target)
    return np.array(late) / 1e6


def drop_causes(result: rt.ExperimentResult, config: BenchConfig) -> tuple[int, int]:
    """Drops blamed on the bench (image late or never delivered) and on the loop (command late)."""
    a = result.arrays
    period = 1e9 / config.frame_rate
    ready_after = 1e9 * (config.exposure + config.readout_time)
    seen = a["exposure_start_ns"] > 0
    late = seen & (a["command_ns"] > a["exposure_start_ns"] + period)
    bench_late = a["image_ready_ns"] - a["exposure_start_ns"] > ready_after + (period - ready_after) / 2
    loop = int(np.sum(late & ~bench_late))
    return result.n_dropped - loop, loop


def report(label: str, result: rt.ExperimentResult, config: BenchConfig) -> None:
    n = result.arrays["frame"].size
    latency = result.latency_percentiles()["exposure_to_command"]
    share = 100 * result.n_dropped / max(n, 1)
    bench, loop = drop_causes(result, config)
    print(
        f"{label:<38} {result.reason:<10} dropped {result.n_dropped:5d}/{n:<6d} ({share:5.2f}%;"
        f" bench {bench}, loop {loop})"
        f"  exposure->command p50 {latency[0]:.3f}  p99 {latency[1]:.3f}  max {latency[2]:.3f} frames"
    )


def main(frames_100hz: int = 2000, frames_1khz: int = 5000, probe_seconds: float = 10.0) -> None:
    print(f"host stalls before:{host_stalls(probe_seconds)}")
    runs = [
        ("100 Hz, 320x320, sleep-spin", BenchConfig(), frames_100hz, "sleep-spin", False),
        ("100 Hz, 320x320, sleep-spin, pinned", BenchConfig(), frames_100hz, "sleep-spin", True),
        ("100 Hz, 160x160 (demo), sleep-spin", DEMO_BENCH, frames_100hz, "sleep-spin", False),
    ]
    light = BenchConfig(**LIGHT_1KHZ)
    for pin in (False, True):
        for mode in ("sleep-spin", "spin"):
            runs.append((f"1 kHz, 64x64, {mode}{', pinned' if pin else ''}", light, frames_1khz, mode, pin))
    for label, config, n_frames, mode, pin in runs:
        report(label, run(config, n_frames, mode, pin=pin), config)
    print(f"host stalls after:{host_stalls(probe_seconds)}")
    print("targets: 0 dropped at 100 Hz; <= 0.3% at 1 kHz")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames-100hz", type=int, default=10_000)
    parser.add_argument("--frames-1khz", type=int, default=20_000)
    parser.add_argument("--probe-seconds", type=float, default=10.0, help="seconds of host-stall probe per CPU")
    arguments = parser.parse_args()
    main(arguments.frames_100hz, arguments.frames_1khz, arguments.probe_seconds)
