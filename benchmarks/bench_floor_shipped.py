"""The shared telemetry against the honest floor and the old one (issue 26), per series, delay and axis.

Run: python benchmarks/bench_floor_shipped.py   (or `make bench`; needs ../shared/data)

For each shared series (Keck II pseudo-open loop at 1 kHz, three SEAL runs at 100 Hz) and
delay (1, 2): the replay a user runs (identify and tune on the first half, score on the
second). Printed per axis, as RMS ratios: LQG, tuned integrator and ``tt.Predictive``
over the honest floor (the validated predictor of :mod:`ttlqg.prediction`, replay's
default) and over the old one (AIC, at most 64 lags, trained and scored alike); then the
honest floor over the old and over the strong yardstick of ``tests/yardsticks.py``
(plain least squares, order 4-256 chosen on the last quarter of the training half).
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.yardsticks import strong_floor

from ttlqg.prediction import fit_ar_predictor
from ttlqg.tuning.evaluation import replay_experiment

DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data"
SERIES = (
    ("keck_n0088_pseudo_open_loop", 1000.0),
    ("seal_lab_openloop_tt_13_07_2021_12", 100.0),
    ("seal_lab_openloop_tt_13_07_2021_14", 100.0),
    ("seal_lab_openloop_tt_14_07_2021_16", 100.0),
)
CONTROLLERS = ("lqg", "integrator", "predictive")


def main() -> None:
    if not DATA.is_dir():
        print(f"skipped: no shared telemetry at {DATA}")
        return
    logging.disable(logging.WARNING)
    print("series d axis | honest floor: LQG int pred | old floor: LQG int pred | floor/old floor/strong | order")
    for name, fs in SERIES:
        data = np.load(DATA / f"{name}.npy")
        half = data.shape[0] // 2
        for delay in (1, 2):
            start = time.perf_counter()
            result = replay_experiment(data, fs, delay)
            seconds = time.perf_counter() - start
            old = fit_ar_predictor(data[:half], delay, order="aic", max_order=64)
            old_rms = np.sqrt(old.error_variance(data[half - old.order - delay + 1 :]))
            for axis in range(data.shape[1]):
                floor = float(result.floor[axis])
                strong = np.sqrt(strong_floor(data[:half, axis], data[half:, axis], delay))
                honest = [float(result.ratio_to_floor[c][axis]) for c in CONTROLLERS]
                against_old = [ratio * floor / old_rms[axis] for ratio in honest]
                print(
                    f"{name[:34]:34s} {delay} {axis} | {'  '.join(f'{r:.3f}' for r in honest)} | "
                    f"{'  '.join(f'{r:.3f}' for r in against_old)} | {floor / old_rms[axis]:.3f}  {floor / strong:.3f}"
                    f" | {result.config.floor_order} ({seconds:.1f} s)",
                    flush=True,
                )


if __name__ == "__main__":
    main()
