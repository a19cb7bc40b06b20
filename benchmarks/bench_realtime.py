"""Real-time timing on the shared simulated bench: dropped frames and latency.

Run: python benchmarks/bench_realtime.py [--frames-100hz 10000] [--frames-1khz 20000]
(or `make bench`, which runs shorter defaults).

First, latency as the RTC field publishes it (issue 29): at 100 Hz on the demo's 160 x 160
bench and at 1 kHz on a 64 x 64 quadratic one, pinned (the loop on the first CPU, the bench
on the last), each with and without real-time priority (``Experiment(realtime_priority=)``),
idle and with one busy process pinned to the loop's CPU: dropped frames, image-ready to
command written and exposure start to command landed (p50, p99, p99.9, max, us), and the
missed deadlines (commands that landed after the next exposure had begun). Targets: with a
busy process on the loop's CPU and real-time priority, drops <= 0.5% at 100 Hz and <= 1% at
1 kHz; idle at 1 kHz <= 0.5%; ready to command at 1 kHz p99 <= 150 us, p99.9 <= 400 us.
(pyRTC's published 1 kHz figures, sensor to corrector: 154-287 us mean, 281-560 us p99.)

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
import contextlib
import os
import time
from dataclasses import replace

import numpy as np

import ttlqg as tt
from ttlqg import realtime as rt
from ttlqg.optics import BenchConfig
from ttlqg.optics.budget import BenchTooSlowError

try:
    from benchmarks.bench_contention import competitors
except ImportError:  # run as a script from benchmarks/
    from bench_contention import competitors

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
    config: BenchConfig,
    n_frames: int,
    scheduling: str,
    pin: bool = False,
    fold: bool = True,
    priority: int | None = rt.DEFAULT_PRIORITY,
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
        realtime_priority=priority,
    )
    try:
        return realtime.run(tt.Integrator(0.3))
    except BenchTooSlowError as error:
        return rt.ExperimentResult(_empty(), f"refused: {error}", {}, config.frame_rate)


def run_fitted(
    config: BenchConfig, n_frames: int, *, pin: bool, priority: int | None
) -> tuple[rt.ExperimentResult, str]:
    """The largest bench of the ladder that keeps up here (``fit_to_machine``), and its size in words."""
    try:
        experiment = rt.Experiment(
            rt.Sine(0.02, 3.0), n_frames / config.frame_rate, config=config, offline=False, pin_cpus=pin,
            fit_to_machine=True, realtime_priority=priority,
        )  # fmt: skip
    except BenchTooSlowError as error:
        return rt.ExperimentResult(_empty(), f"refused: {error}", {}, config.frame_rate), "none"
    chosen = experiment.config
    experiment.prepare()
    return experiment.run(tt.Integrator(0.3)), f"{chosen.detector_pixels}x{chosen.detector_pixels} {chosen.fidelity}"


def _empty() -> dict:
    arrays = {name: np.zeros(0, dtype=np.int64) for name in ("frame", "exposure_start_ns", "command_ns")}
    arrays["flags"] = np.zeros(0, dtype=np.uint8)
    return arrays


def busy_process(cpu: int | None) -> contextlib.AbstractContextManager[None]:
    """One process spinning at normal priority, pinned to ``cpu`` (None: no process)."""
    return competitors(0 if cpu is None else 1, cpu=cpu)


def latency_row(label: str, result: rt.ExperimentResult) -> str:
    """Drops, the two latencies (p50, p99, p99.9, max in us) and missed deadlines of one run."""
    if result.reason.startswith("refused") or result.reason != "completed":
        return f"{label:<40} {result.reason[:150]}"
    a = result.arrays
    kept = result.kept & (a["command_ns"] > 0)
    n = a["frame"].size
    period = 1e9 / result.fs
    ready = (a["command_ns"] - a["image_ready_ns"])[kept] / 1e3
    exposure = (a["command_ns"] - a["exposure_start_ns"])[kept] / 1e3
    missed = int(np.count_nonzero((a["command_ns"] - a["exposure_start_ns"])[kept] > period))
    levels = (50, 99, 99.9, 100)
    cells = [" ".join(f"{v:6.0f}" for v in np.percentile(x, levels)) for x in (ready, exposure)]
    granted = result.metadata.get("realtime", {}).get("priority", {}).get("loop", {}).get("policy", "?")
    return (
        f"{label:<40} {granted:<11} dropped {100 * result.n_dropped / max(n, 1):5.2f}% ({result.n_dropped:4d}/{n})"
        f"  ready->command {cells[0]}  exposure->command {cells[1]}  missed {missed}"
    )


def priority_table(frames_100hz: int, frames_1khz: int) -> None:
    """The issue-29 table: priority on and off, idle and with a busy process on the loop's CPU."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0]
    benches = (
        ("100 Hz 160x160", DEMO_BENCH, frames_100hz),
        ("1 kHz 64x64 quadratic", replace(BenchConfig(**LIGHT_1KHZ), fidelity="quadratic"), frames_1khz),
    )
    print(f"{'':<40} {'loop ran':<11} {'':<23}  {'p50 p99 p99.9 max (us)':<30}  {'p50 p99 p99.9 max (us)'}")
    for name, config, n_frames in benches:
        for busy in (None, cpus[0]):
            for priority in (rt.DEFAULT_PRIORITY, None):
                label = f"{name}, {'busy loop CPU' if busy is not None else 'idle'}, {'FIFO' if priority else 'normal'}"
                with busy_process(busy):
                    result = run(config, n_frames, "sleep-spin", pin=len(cpus) >= 2, priority=priority)
                    if result.reason.startswith("refused"):  # too slow here: the largest bench that fits
                        result, fitted = run_fitted(config, n_frames, pin=len(cpus) >= 2, priority=priority)
                        label = f"{label} (fits: {fitted})"
                print(latency_row(label, result), flush=True)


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
    priority_table(frames_100hz, frames_1khz)
    print("the ladder below runs at real-time priority where permitted (the default)")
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
