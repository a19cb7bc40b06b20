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
3. 1 kHz, a lightweight 64 x 64 bench (Fourier and quadratic image), both scheduling
   modes, unpinned and pinned: dropped-frame fraction (target at most 1% where the host
   probe shows no stall longer than the loop's slack); and the 128 x 128 and 160 x 160
   quadratic benches.
4. The disturbance written by the bench process itself (default) against a separate
   writer process (the path a lab's own optics take), on the demo's bench.

Each run's drops are split by the cause the experiment recorded (telemetry column
``drop_cause``): startup, bench (its own computation), loop (image on time, command
late, loop on its CPU) and host (a process lost its CPU longer than the slack). Beside
them: the control loop's own image-ready-to-command time in microseconds (p50, p99,
max) and where it goes: pick-up and copy out of shared memory, measurement, then
controller and mirror write.

Numbers depend on the machine and its load (a shared VM steals milliseconds at a time);
read them as what this machine did in this run.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace

import numpy as np

import ttlqg as tt
from ttlqg import realtime as rt
from ttlqg.optics import BenchConfig
from ttlqg.optics.budget import BenchTooSlowError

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


def run(
    config: BenchConfig, n_frames: int, scheduling: str, pin: bool = False, fold: bool = True
) -> rt.ExperimentResult:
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
        disturbance_in_bench=fold,
    )
    try:
        return realtime.run(tt.Integrator(0.3))
    except BenchTooSlowError as error:
        return rt.ExperimentResult(_empty(), f"refused: {error}", {}, config.frame_rate)


def _empty() -> dict:
    arrays = {name: np.zeros(0, dtype=np.int64) for name in ("frame", "exposure_start_ns", "command_ns")}
    arrays["flags"] = np.zeros(0, dtype=np.uint8)
    return arrays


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


def report(label: str, result: rt.ExperimentResult, config: BenchConfig) -> None:
    if result.reason.startswith("refused"):
        print(f"{label:<44} {result.reason[:160]}")
        return
    n = result.arrays["frame"].size
    latency = result.latency_percentiles()
    share = 100 * result.n_dropped / max(n, 1)
    causes = ", ".join(f"{name} {count}" for name, count in result.drops_by_cause().items())
    frame_us = 1e6 / config.frame_rate
    ready = " ".join(f"{frame_us * v:.0f}" for v in latency["ready_to_command"])
    parts = [latency[key][0] * frame_us for key in ("ready_to_received", "ready_to_measured", "ready_to_command")]
    first = int(np.count_nonzero(result.arrays["flags"][:200] & rt.DROPPED))
    print(
        f"{label:<44} {result.reason:<10} dropped {result.n_dropped:5d}/{n:<6d} ({share:5.2f}%; {causes};"
        f" first 200: {first})  ready->command p50/p99/max {ready} us"
        f" (p50: pick-up+copy {parts[0]:.0f}, measure {parts[1] - parts[0]:.0f},"
        f" control+write {parts[2] - parts[1]:.0f})"
    )


def main(frames_100hz: int = 2000, frames_1khz: int = 5000, probe_seconds: float = 10.0) -> None:
    print(f"host stalls before:{host_stalls(probe_seconds)}")
    light = BenchConfig(**LIGHT_1KHZ)
    runs = [
        ("100 Hz, 320x320, sleep-spin", BenchConfig(), frames_100hz, "sleep-spin", False, True),
        ("100 Hz, 320x320, sleep-spin, pinned", BenchConfig(), frames_100hz, "sleep-spin", True, True),
        ("100 Hz, 160x160 (demo), sleep-spin", DEMO_BENCH, frames_100hz, "sleep-spin", False, True),
        ("100 Hz, 160x160, writer process", DEMO_BENCH, frames_100hz, "sleep-spin", False, False),
    ]
    for fidelity in ("fourier", "quadratic"):
        config = replace(light, fidelity=fidelity)
        for pin in (False, True):
            for mode in ("sleep-spin", "spin"):
                label = f"1 kHz, 64x64 {fidelity}, {mode}{', pinned' if pin else ''}"
                runs.append((label, config, frames_1khz, mode, pin, True))
    for pupil, detector in ((24, 128), (30, 160)):  # the larger quadratic benches: refused where they do not fit
        quadratic = replace(light, pupil_pixels=pupil, detector_pixels=detector, fidelity="quadratic")
        label = f"1 kHz, {detector}x{detector} quadratic, sleep-spin, pinned"
        runs.append((label, quadratic, frames_1khz, "sleep-spin", True, True))
    for label, config, n_frames, mode, pin, fold in runs:
        report(label, run(config, n_frames, mode, pin=pin, fold=fold), config)
    print(f"host stalls after:{host_stalls(probe_seconds)}")
    print(
        "targets: 100 Hz: no drop from startup, bench or loop; 1 kHz 64x64: <= 1% with no host stall beyond the slack"
    )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames-100hz", type=int, default=10_000)
    parser.add_argument("--frames-1khz", type=int, default=20_000)
    parser.add_argument("--probe-seconds", type=float, default=10.0, help="seconds of host-stall probe per CPU")
    arguments = parser.parse_args()
    main(arguments.frames_100hz, arguments.frames_1khz, arguments.probe_seconds)
