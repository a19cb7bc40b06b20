"""The continuous-time model (issue 27): a model at any rate, and an LQG that steps by the real frame times.

Run: python benchmarks/bench_continuous.py [--frames 12000] [--seeds 3] [--seconds 30]   (or `make bench`)

1. **Rate transfer.** One continuous disturbance (an AR(2) atmosphere and lines at 18, 63
   and 145 Hz on tip, 27 and 95 Hz on tilt) seen by exposure-averaging sensors at 1 kHz,
   500 Hz, 1.5 kHz and 250 Hz: 30 s identified at each rate (``tt.identify``, defaults).
   At each other rate: the LQG designed from the 1 kHz model taken there
   (``DisturbanceModel.at_rate``) against the LQG from that rate's own identification,
   both as variance on the exact plant at that rate (``ContinuousModel.discretise``), and
   each against the optimum (the LQG designed on that exact plant). Target: the
   resampled design within 2% of the native one.
2. **Frame timing.** The same kind of disturbance with a lightly damped line above fs/10
   (150 Hz, damping 0.002, at 1 kHz), delay 1: frames jittered (independent intervals,
   standard deviation 5, 10, 20% of the period) with 0.5-2% random drops, and intervals
   drawn from the ones this machine's real-time loop measured (a 1 kHz run of the simulated
   bench with a busy process beside it). Per case, the residual variance along the same
   timing, analytically (``tt.timed_variance``) for: the optimum (``TimingAwareLQG`` with the
   exact time-varying Riccati gains and the prediction averaged over the interval law),
   the timing-aware LQG with its gain table (the real-time one), and the fixed-rate
   ``tt.LQG`` (steps by its period whatever the timestamps say); then a Monte Carlo run of
   the optimum on the same timing, several noise draws (target: their mean within 2% of the
   analytic value; the standard error of that mean printed beside). Targets: the
   timing-aware LQG never worse than the fixed-rate one, and at least 10% lower variance at
   20% jitter.
3. **Step cost.** ``TimingAwareLQG.step_timed`` against ``LQG.step`` on the same model, in
   the same run (microseconds per frame, median of blocks).
4. **Real time on the simulated bench**, paired runs (the same disturbance, interleaved):
   the fixed-rate and the timing-aware LQG at 100 Hz on the demo's bench, a vibration at
   15 Hz injected. The simulated camera exposes on its grid (frame ``k`` at ``start + k T``)
   and the disturbance is written per frame, so here the measured intervals are whole
   periods and the two controllers should agree: what this shows is that the timed path
   runs in the real-time loop at no cost in drops, not a gain.
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np

import ttlqg as tt

FS = 1000.0


def rate_model() -> tt.DisturbanceModel:
    tip = tt.AxisModel(
        tt.Atmosphere((1.75, -0.7525), 0.004),
        (tt.Vibration(18.0, 0.02, 0.002), tt.Vibration(63.0, 0.008, 0.0015), tt.Vibration(145.0, 0.01, 0.001)),
        0.01,
        name="tip",
    )
    tilt = tt.AxisModel(
        tt.Atmosphere((1.7, -0.72), 0.004), (tt.Vibration(27.0, 0.015, 0.002), tt.Vibration(95.0, 0.01, 0.0012)), 0.01,
        name="tilt",
    )  # fmt: skip
    return tt.DisturbanceModel((tip, tilt), fs=FS)


def timing_model() -> tt.DisturbanceModel:
    tip = tt.AxisModel(
        tt.Atmosphere((1.75, -0.7525), 0.004), (tt.Vibration(18.0, 0.02, 0.002), tt.Vibration(150.0, 0.002, 0.002)),
        0.01, name="tip",
    )  # fmt: skip
    tilt = tt.AxisModel(tt.Atmosphere((1.7, -0.72), 0.004), (tt.Vibration(27.0, 0.015, 0.002),), 0.01, name="tilt")
    return tt.DisturbanceModel((tip, tilt), fs=FS)


def rate_transfer(seconds: float) -> None:
    truth = rate_model().continuous()
    models = {}
    for fs, seed in ((FS, 1), (500.0, 2), (1500.0, 3), (250.0, 4)):
        plant = truth.discretise(1.0 / fs).with_delay(1)
        data = tt.simulate(plant, {"ol": tt.OpenLoop()}, int(seconds * fs), seed=seed)["ol"].residuals
        start = time.perf_counter()
        models[fs] = tt.identify(data, fs).model
        print(f"  identified {seconds:g} s at {fs:6.0f} Hz in {time.perf_counter() - start:5.1f} s")
    print(f"  {'rate':>8} | {'resampled / own':>15} {'own / optimum':>14} {'resampled / optimum':>20} | verdict")
    for fs in (500.0, 1500.0, 250.0):
        plant = truth.discretise(1.0 / fs).with_delay(1)
        optimum = tt.predicted_variance(plant, tt.LQG(plant)).sum()
        own = tt.predicted_variance(plant, tt.LQG.from_model(models[fs], 1)).sum()
        moved = tt.predicted_variance(plant, tt.LQG.from_model(models[FS].at_rate(fs), 1)).sum()
        verdict = "meets" if moved / own <= 1.02 else "MISSES"
        print(f"  {fs:6.0f} Hz | {moved / own:15.4f} {own / optimum:14.4f} {moved / optimum:20.4f} | {verdict} 1.02")


def measured_intervals(seconds: float = 5.0) -> tuple[np.ndarray, str] | None:
    """Frame intervals with this host's stalls: a camera triggered by a loop that wakes when the host lets it.

    The simulated camera exposes on its grid, so its exposure times show no stall; the loop's
    own wake lateness does (telemetry column ``wake_late_ns``: how late each wait returned).
    Measured in a real-time run of the demo's bench at 100 Hz with a busy process beside it, at
    normal scheduling priority (at real-time priority the loop wakes within microseconds here),
    and applied at 1 kHz as a software-triggered camera would see it: exposure ``k`` starts
    at ``k T + late_k``, so an interval is ``T + late_k - late_{k-1}`` (kept above 5% of the
    period). A stall costs the same milliseconds whatever the rate.
    """
    import subprocess
    import sys

    from ttlqg import realtime as rt
    from ttlqg.optics import BenchConfig
    from ttlqg.optics.budget import BenchTooSlowError

    config = BenchConfig(pupil_pixels=30, detector_pixels=160)  # the demo's, at 100 Hz
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        # At normal priority: with real-time priority the loop wakes within microseconds here.
        experiment = rt.Experiment(rt.Sine(0.02, 3.0), seconds, config=config, offline=False, realtime_priority=None)
        experiment.prepare()
        result = experiment.run(tt.Integrator(0.3))
    except BenchTooSlowError as error:
        print(f"  (no measured stalls: the 100 Hz bench does not fit this machine now: {error})")
        return None
    finally:
        busy.kill()
    kept = (result.arrays["flags"] & rt.DROPPED) == 0
    late = result.arrays["wake_late_ns"][kept] * 1e-9
    intervals = np.maximum(1.0 / FS + np.diff(late), 0.05 / FS)
    return intervals, f"the loop's wake lateness, 100 Hz, normal priority, a busy process beside ({late.size} frames)"


def timing_table(n_frames: int, seeds: int) -> None:
    model = timing_model()
    plant = tt.TimedPlant(model, 1)
    fixed = tt.LQG.from_model(model, 1)
    table = tt.TimingAwareLQG(plant)
    laws = [("regular, no drops", lambda n, rng: tt.FrameTiming.regular(n, FS))]
    for jitter in (0.05, 0.1, 0.2):
        for drops in (0.005, 0.02):
            laws.append((f"jitter {jitter:.0%}, drops {drops:.1%}",
                         lambda n, rng, j=jitter, r=drops: tt.FrameTiming.jittered(n, FS, j, r, seed=rng)))  # fmt: skip
    found = measured_intervals()
    if found is not None and found[0].size > 10:
        measured, how = found
        print(f"  measured intervals: {how}, {measured.size} frames")
        label = f"measured here (sd {np.std(measured) * FS:.0%}, max {measured.max() * 1e3:.1f} ms), drops 1%"
        laws.append((label, lambda n, rng: tt.FrameTiming.resampled(measured, n, FS, 0.01, seed=rng)))
    rng = np.random.default_rng(0)
    print(
        f"  {'timing':<44} | {'fixed / opt':>11} {'timed / opt':>11} {'timed / fixed':>13} | "
        f"{'MC / analytic (opt)':>19} | verdict"
    )
    for label, law in laws:
        timing = law(n_frames, rng)
        best = tt.TimingAwareLQG(plant, gains="exact", interval_law=timing.intervals)
        variance = tt.timed_variance(plant, {"best": best, "table": table, "fixed": fixed}, timing)
        opt, timed, held = (variance[k].sum() for k in ("best", "table", "fixed"))
        # The Monte Carlo of the optimum on the same timing, against its analytic value: independent noise
        # draws, their spread the sampling error (a lightly damped line's residual stays correlated long).
        draws = [
            float((tt.simulate_timed(plant, {"best": best}, timing, seed=rng)["best"].residuals[200:] ** 2)
                  .sum(axis=1).mean()) / opt
            for _ in range(seeds)
        ]  # fmt: skip
        ratio = float(np.mean(draws))
        error = float(np.std(draws, ddof=1) / np.sqrt(seeds)) if seeds > 1 else float("nan")
        ok = timed <= held * (1 + 1e-9) and abs(ratio - 1) <= 0.02
        if label.startswith("jitter 20%"):
            ok = ok and timed <= 0.9 * held
        print(
            f"  {label:<44} | {held / opt:11.4f} {timed / opt:11.4f} {timed / held:13.4f} | "
            f"{ratio:10.4f} +- {error:.4f} | {'meets' if ok else 'MISSES'}",
            flush=True,
        )


def step_cost(frames: int = 20000) -> None:
    model = timing_model()
    plant = tt.TimedPlant(model, 1)
    timed, fixed = tt.TimingAwareLQG(plant), tt.LQG.from_model(model, 1)
    intervals = tt.FrameTiming.jittered(frames, FS, 0.2, seed=1).intervals.tolist()
    y = np.array([0.01, -0.01])
    blocks = {"timed": [], "fixed": []}
    for _ in range(5):
        start = time.perf_counter()
        for dt in intervals:
            timed.step_timed(y, dt)
        blocks["timed"].append((time.perf_counter() - start) / frames)
        start = time.perf_counter()
        for _ in intervals:
            fixed.step(y)
        blocks["fixed"].append((time.perf_counter() - start) / frames)
    t, f = (float(np.median(blocks[k])) * 1e6 for k in ("timed", "fixed"))
    n = timed._n
    print(f"  TimingAwareLQG.step_timed ({n} states): {t:6.2f} us;  LQG.step ({fixed.plant.n_states} states): "
          f"{f:6.2f} us;  ratio {t / f:.2f}")  # fmt: skip


def realtime_pairs(seconds: float = 10.0, pairs: int = 2) -> None:
    from ttlqg import realtime as rt
    from ttlqg.optics import BenchConfig
    from ttlqg.optics.budget import BenchTooSlowError

    config = BenchConfig(pupil_pixels=30, detector_pixels=160)
    axis = tt.AxisModel(tt.Atmosphere((0.9,), 0.001), (tt.Vibration(15.0, 0.02, 0.004),), 0.003)
    model = tt.DisturbanceModel((axis, axis), fs=config.frame_rate)
    schedule = rt.parse_schedule("sine:amplitude=0.03,frequency=15+noise:tip=0.003,tilt=0.003")
    experiment = rt.Experiment(schedule, seconds, config=config, offline=False)
    experiment.prepare()
    rows = {"fixed": [], "timed": []}
    for _ in range(pairs):
        for name, controller in (
            ("fixed", tt.LQG.from_model(model, 1)),
            ("timed", tt.TimingAwareLQG(tt.TimedPlant(model, 1))),
        ):
            try:
                result = experiment.run(controller)
            except BenchTooSlowError as error:
                print(f"  refused: {error}")
                return
            rows[name].append((float(np.mean(result.rms**2)), result.n_dropped, result.arrays["frame"].size))
    for name, runs in rows.items():
        text = ", ".join(f"{v:.3e} ({d}/{n} dropped)" for v, d, n in runs)
        print(f"  {name:<6} mean square residual per run: {text}")
    ratio = np.mean([t[0] / f[0] for t, f in zip(rows["timed"], rows["fixed"], strict=True)])
    print(f"  timed / fixed over the pairs: {ratio:.4f}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=12000, help="frames of each timing case")
    parser.add_argument("--seeds", type=int, default=3, help="Monte Carlo noise draws per timing case")
    parser.add_argument("--seconds", type=float, default=30.0, help="seconds identified at each rate")
    arguments = parser.parse_args(argv)
    logging.getLogger("ttlqg").setLevel(logging.ERROR)
    print("1. rate transfer: the LQG from a model made at 1 kHz, taken to each rate (variance on the exact plant)")
    rate_transfer(arguments.seconds)
    print("2. frame timing: residual variance along the same timing (analytic), delay 1, 150 Hz line, damping 0.002")
    timing_table(arguments.frames, arguments.seeds)
    print("3. step cost")
    step_cost()
    print("4. real time on the simulated bench, paired runs at 100 Hz")
    realtime_pairs()


if __name__ == "__main__":
    main()
