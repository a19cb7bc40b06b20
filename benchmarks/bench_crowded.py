"""Crowded short on-sky records (issue 26): every controller against the honest floor, the old and the strong one.

Run: python benchmarks/bench_crowded.py [--seeds 0 1 2 3 4 5 6 7]

For every seed of ``tests.adversarial.crowded_spectrum`` (5-8 s at 900 Hz-1 kHz, mains
and harmonics, a close pair, 8-15 lines narrower than a Welch bin, a hump, white noise
1e-4 to 1e-1) and delay (1, 2): the replay a user runs (identify and tune on the first
half, score on the second). Printed per axis, as RMS ratios to the honest floor (the
validated predictor of :mod:`ttlqg.prediction`, replay's default): the LQG, the tuned
integrator, ``tt.Predictive`` and ``ttlqg tune``'s choice (the best of the three on the
held-back half); then the floor itself against the old one (AIC, at most 64 lags) and
against the strong yardstick of ``tests/yardsticks.py`` (plain least squares, order
4-256 chosen on the last quarter of the training half). Issue 26's targets, printed
as met or missed: LQG / floor <= 1.05, the choice <= 1.03, LQG no worse than the
integrator. About 10 s a seed on a 2-core machine.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.adversarial import crowded_spectrum
from tests.yardsticks import strong_floor

from ttlqg.prediction import fit_ar_predictor
from ttlqg.tuning.evaluation import replay_experiment

CONTROLLERS = ("lqg", "integrator", "predictive")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(8)))
    options = parser.parse_args(argv)
    logging.disable(logging.WARNING)
    table: dict[str, list[float]] = {key: [] for key in (*CONTROLLERS, "choice", "old", "strong")}
    misses: dict[str, int] = {"lqg <= 1.05": 0, "choice <= 1.03": 0, "lqg <= integrator": 0}
    cases = 0
    print("seed d axis | LQG    int    pred   choice | floor/old floor/strong (RMS ratios)")
    for seed in options.seeds:
        data, fs = crowded_spectrum(seed)
        half = data.shape[0] // 2
        for delay in (1, 2):
            start = time.perf_counter()
            result = replay_experiment(data, fs, delay)
            seconds = time.perf_counter() - start
            ratios = {name: np.asarray(result.ratio_to_floor[name]) for name in CONTROLLERS}
            totals = {name: float(np.sum(result.rms[name] ** 2)) for name in CONTROLLERS}
            choice = ratios[min(totals, key=totals.__getitem__)]
            old = fit_ar_predictor(data[:half], delay, order="aic", max_order=64)
            old_rms = np.sqrt(old.error_variance(data[half - old.order - delay + 1 :]))
            for axis in range(data.shape[1]):
                cases += 1
                strong = np.sqrt(strong_floor(data[:half, axis], data[half:, axis], delay))
                floor = float(result.floor[axis])
                row = {name: float(ratios[name][axis]) for name in CONTROLLERS}
                row |= {"choice": float(choice[axis]), "old": floor / old_rms[axis], "strong": floor / strong}
                for key, value in row.items():
                    table[key].append(value)
                misses["lqg <= 1.05"] += row["lqg"] > 1.05
                misses["choice <= 1.03"] += row["choice"] > 1.03
                misses["lqg <= integrator"] += row["lqg"] > 1.005 * row["integrator"]
                print(
                    f"{seed:4d} {delay} {axis:4d} | {row['lqg']:.3f}  {row['integrator']:.3f}  {row['predictive']:.3f}"
                    f"  {row['choice']:.3f}  | {row['old']:.3f}     {row['strong']:.3f}"
                    f"   ({seconds:.1f} s, floor order {result.config.floor_order})",
                    flush=True,
                )
    print("median | " + "  ".join(f"{key} {np.median(values):.3f}" for key, values in table.items()))
    print("worst  | " + "  ".join(f"{key} {np.max(values):.3f}" for key, values in table.items()))
    for target, count in misses.items():
        verdict = "met" if count == 0 else f"MISSED on {count}"
        print(f"{target}: {verdict} (holds on {cases - count} of {cases} axis-cases)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
