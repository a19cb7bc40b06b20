"""ttlqg inside pyRTC (issue 30): pyRTC's controllers and ttlqg's on pyRTC's own synthetic loop, and their cost.

Run: python benchmarks/bench_pyrtc.py [--quick]   (or `make bench`; needs the pyrtc extra)

1. **Residuals.** pyRTC's synthetic Shack-Hartmann loop (its sensor, slopes process and
   Loop, stepped in one process with a frame-locked, seeded disturbance:
   :mod:`ttlqg.integrations.pyrtc_synthetic`) closed by pyRTC's integrator (its best gain
   on a grid, chosen on the scored frames), its ``ar_kalman`` and ``least_squares``
   (8 lags) predictors, and ttlqg's, each fitted on the same recorded pseudo-open loop and
   scored on the frames after it by the true tip/tilt residual. Target: ttlqg below each
   of pyRTC's where the disturbance has lines, within 5% of the best where it has none.
2. **Per-frame cost** of ``update`` + ``predict`` for each predictor on the same POL
   stream, interleaved in rounds in this process, at 2, 8 and 32 modes: ttlqg as
   configured by default (a one-axis model of each mode beyond tip and tilt, one filter
   for all) and with those modes left to ``ar_kalman``; and the time its fit took.
3. **The loop's step** (pyRTC's ``predictive_integrator`` or ``standard_integrator``, the
   predictor included) of three fitted loops stepped in turns: median and 99th percentile,
   and ttlqg's difference from ``ar_kalman`` against ``ar_kalman``'s own round-to-round
   spread (pyRTC's measurement noise).
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import ttlqg as tt

try:
    from pyrtc.predictive import make_predictor

    from ttlqg.integrations.pyrtc_synthetic import (
        CONTROLLERS,
        SyntheticCase,
        SyntheticLoop,
        compare_controllers,
        loop_config,
    )
except ImportError as error:  # the extra is optional: say so and stop
    make_predictor = None
    MISSING = str(error)

FS = 500.0


def _axis(lines: tuple[tuple[float, float], ...], name: str) -> tt.AxisModel:
    return tt.AxisModel(tt.Atmosphere((0.98,), 0.01), tuple(tt.Vibration(f, 0.002, s) for f, s in lines), 0.0,
                        name=name)  # fmt: skip


def cases() -> list[SyntheticCase]:
    """The disturbances: pyRTC's own drift with lines, a close pair and mains, the drift alone, turbulence alone."""
    turbulence = tt.AxisModel(tt.Atmosphere((1.6, -0.62), 0.01), (), 0.0)
    return [
        SyntheticCase("drift + lines", tt.DisturbanceModel(axes=(
            _axis(((17.0, 0.01), (41.0, 0.006)), "tip"), _axis(((23.0, 0.01),), "tilt")), fs=FS), 0.3),
        SyntheticCase("close pair + mains", tt.DisturbanceModel(axes=(
            _axis(((47.0, 0.008), (51.0, 0.008)), "tip"), _axis(((60.0, 0.01), (120.0, 0.004)), "tilt")), fs=FS), 0.3),
        SyntheticCase("pyRTC's drift alone", tt.DisturbanceModel(axes=(
            tt.AxisModel(None, (), 0.0), tt.AxisModel(None, (), 0.0)), fs=FS), 0.3),
        SyntheticCase("turbulence, no lines", tt.DisturbanceModel(axes=(turbulence, turbulence), fs=FS), 0.0,
                      has_vibration=False),
    ]  # fmt: skip


def residual_table(delays: tuple[int, ...], train: int, score: int, gains: tuple[float, ...]) -> None:
    print(f"tip/tilt residual RMS (pyRTC modal units), {train} frames fitted, {score} scored; "
          "ratio = ttlqg / best of pyRTC's")  # fmt: skip
    header = f"{'case':<24} d  " + "  ".join(f"{name:>13}" for name in CONTROLLERS) + "   ratio  target"
    print(header)
    for delay in delays:
        for comparison in compare_controllers(cases(), delay=delay, train_frames=train, score_frames=score,
                                              integrator_gains=gains):  # fmt: skip
            cells = "  ".join(f"{comparison.score(name).total:13.4g}" for name in CONTROLLERS)
            ratio = comparison.ttlqg_ratio()
            if comparison.has_vibration:
                ours = comparison.score("ttlqg").total
                met = all(ours < s.total for s in comparison.scores if s.controller != "ttlqg")
                target = "< each: " + ("met" if met else "MISSED")
            else:
                target = "<= 1.05: " + ("met" if ratio <= 1.05 else "MISSED")
            gain = comparison.score("integrator").options["gain"]
            print(f"{comparison.case:<24} {delay}  {cells}   {ratio:5.3f}  {target} (integrator gain {gain:g})")


def cost_table(rounds: int = 5, frames: int = 2000) -> None:
    print("\nper-frame cost of update + predict (us; median of rounds, each the median of its frames; "
          "ratio to ar_kalman in the same rounds)")  # fmt: skip
    print(f"{'modes':>5}  {'ttlqg':>9}  {'+ar_kal.':>9}  {'ar_kalman':>9}  {'least_sq.':>9}  "
          f"{'ttlqg/ar_kalman':>15}  {'p99 ttlqg':>9}  {'ttlqg fit s':>11}")  # fmt: skip
    rng = np.random.default_rng(0)
    tip_tilt = cases()[0].tip_tilt
    for n_modes in (2, 8, 32):
        run = tt.simulate(tip_tilt.to_statespace(delay=1), {"open": tt.OpenLoop(2)}, 8192, seed=1)["open"]
        others = np.zeros((8192, n_modes - 2))
        for k in range(1, 8192):
            others[k] = 0.95 * others[k - 1] + 0.01 * rng.standard_normal(n_modes - 2)
        pol = np.hstack([run.noiseless_residuals, others]) + 0.005 * rng.standard_normal((8192, n_modes))
        predictors = {}
        variants = (("ttlqg", "ttlqg", {"fs": FS}), ("+ar_kalman", "ttlqg", {"fs": FS, "others": "ar_kalman"}),
                    ("ar_kalman", "ar_kalman", {}), ("least_squares", "least_squares", {}))  # fmt: skip
        for label, name, conf in variants:
            start = time.perf_counter()
            predictors[label] = make_predictor({"type": name, "horizon": 1, **conf}, n_modes).fit(pol)
            if label == "ttlqg":
                fit_seconds = time.perf_counter() - start
        stream = pol.astype(np.float32)
        medians: dict[str, list[float]] = {name: [] for name in predictors}
        tails: list[float] = []
        clock = time.perf_counter_ns
        for _ in range(rounds):
            for name, predictor in predictors.items():
                times = np.empty(frames)
                for k in range(frames):
                    row = stream[k]
                    start = clock()
                    predictor.update(row)
                    predictor.predict()
                    times[k] = clock() - start
                medians[name].append(float(np.median(times)) * 1e-3)
                if name == "ttlqg":
                    tails.append(float(np.percentile(times, 99)) * 1e-3)
        value = {name: float(np.median(v)) for name, v in medians.items()}
        print(f"{n_modes:>5}  {value['ttlqg']:9.1f}  {value['+ar_kalman']:9.1f}  {value['ar_kalman']:9.1f}  "
              f"{value['least_squares']:9.1f}  {value['ttlqg'] / value['ar_kalman']:15.2f}  {np.median(tails):9.1f}  "
              f"{fit_seconds:11.1f}")  # fmt: skip


def loop_table(rounds: int = 7, frames: int = 300, train: int = 2048) -> None:
    print("\npyRTC's loop step (its Loop method, the predictor included), us: the three loops fitted, then "
          f"stepped in turns, {frames} frames each, {rounds} rounds")  # fmt: skip
    case = cases()[0]
    added = tt.simulate(case.tip_tilt.to_statespace(delay=1), {"open": tt.OpenLoop(2)}, 4 * train, seed=1)["open"]
    added = added.noiseless_residuals.astype(np.float32)
    systems = {}
    try:
        for name in ("integrator", "ar_kalman", "ttlqg"):
            options = {"gain": 0.5} if name == "integrator" else {}
            conf, method = loop_config(name, options, fs=FS, delay=1, train_frames=train)
            system = SyntheticLoop(6, FS, 1, added=added, native_amplitude=case.native_amplitude, loop_conf=conf)
            systems[name] = (system, method)
            for _ in range(train):
                system.step(method)
            if method == "predictive_integrator":
                system.loop.fit_predictor()
        medians: dict[str, list[float]] = {name: [] for name in systems}
        tails: dict[str, list[float]] = {name: [] for name in systems}
        for _ in range(rounds):
            for name, (system, method) in systems.items():
                times = np.array([system.step(method) for _ in range(frames)]) * 1e6
                medians[name].append(float(np.median(times)))
                tails[name].append(float(np.percentile(times, 99)))
    finally:
        for system, _ in systems.values():
            system.close()
    for name in systems:
        print(f"  {name:<11} p50 {np.median(medians[name]):7.1f} (rounds {min(medians[name]):.1f}-"
              f"{max(medians[name]):.1f})   p99 {np.median(tails[name]):7.1f}")  # fmt: skip
    difference = np.median(medians["ttlqg"]) - np.median(medians["ar_kalman"])
    spread = max(medians["ar_kalman"]) - min(medians["ar_kalman"])
    print(f"  ttlqg - ar_kalman p50: {difference:+.1f} us; ar_kalman's own round-to-round spread: {spread:.1f} us "
          f"({'within' if abs(difference) <= spread else 'beyond'} it)")  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="delay 1 only, shorter records, two integrator gains")
    options = parser.parse_args(argv)
    if make_predictor is None:
        print(f"skipped: pyRTC is not installed ({MISSING}); pip install 'ttlqg[pyrtc]'")
        return 0
    logging.disable(logging.WARNING)  # pyRTC logs each component at INFO, the fits' flags at WARNING
    if options.quick:
        residual_table((1,), 2048, 1024, (0.4, 0.7))
    else:
        residual_table((1, 2), 4096, 2048, (0.3, 0.5, 0.7, 0.9))
    cost_table()
    loop_table()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
