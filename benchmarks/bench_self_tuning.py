"""Self-tuning from closed loop: how close the first switch lands to the true LQG, and its transient.

Run: python benchmarks/bench_self_tuning.py   (or `make bench`)

1. The paper's three-vibration case, from Integrator(0.3), re-tuned every 20 s: the
   switched-in LQG's analytic variance on the true plant over the true-model LQG's
   (target: within 5% after the first switch), for a few seeds, and the time one design takes.
2. The paper's identity model (position commands differenced into its increments): the
   tuned loop's residual variance over the true LQG's on the same noise, after the switch.
3. The switching transient: over 20 switches from the integrator to the LQG, how many of
   the residuals of the 50 frames the new commands act on lie beyond 3 sigma of the new
   steady state (Gaussian noise alone: 0.27%), bumpless against the estimate started from
   zero; and the warm start's cost.
"""

from __future__ import annotations

import logging
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.switching import Increments, forced_switch_residuals

import ttlqg as tt
from ttlqg.paper import identity_model, three_vibration_case


def main(seeds: tuple[int, ...] = (1, 2, 3)) -> None:
    logging.getLogger("ttlqg").setLevel(logging.ERROR)  # each identification's flags are in its model
    case = three_vibration_case()
    plant = case.plant()
    optimal = tt.predicted_variance(plant, tt.LQG(plant)).sum()
    start = tt.predicted_variance(plant, tt.Integrator(0.3)).sum()
    ratios, seconds = [], []
    for seed in seeds:
        tuning = tt.SelfTuning(case.fs, case.delay, interval=20.0)
        tt.simulate(plant, {"self": tuning}, 20_001, seed=seed)
        first = next(e for e in tuning.events if e.accepted)
        ratios.append(tt.predicted_variance(plant, tuning.controller).sum() / optimal)
        seconds.append(first.seconds)
    verdict = "meets" if max(ratios) <= 1.05 else "MISSES"
    print(
        f"three-vibration case, first switch after 20 s from the integrator ({start / optimal:.1f}x optimal): "
        f"{', '.join(f'{r:.4f}' for r in ratios)} of the true LQG ({verdict} the 1.05 target); "
        f"a design takes {min(seconds):.2f}-{max(seconds):.2f} s"
    )
    identity = identity_model()
    tuning = tt.SelfTuning(identity.fs, 2, n_axes=1, interval=60.0)
    runs = tt.simulate(identity, {"self": Increments(tuning), "lqg": tt.LQG(identity)}, 36_000, seed=4)
    first = next(e for e in tuning.events if e.accepted)
    after = slice(first.frame + 100, None)
    ratio = np.mean(runs["self"].residuals[after] ** 2) / np.mean(runs["lqg"].residuals[after] ** 2)
    print(f"identity model, after the switch at {first.frame / identity.fs:g} s: {ratio:.4f} of the true LQG")
    new = tt.LQG(plant)
    sigma = np.sqrt(tt.predicted_variance(plant, new))
    warm = forced_switch_residuals(plant, new, 20, seed=7, warm=True)
    cold = forced_switch_residuals(plant, new, 20, seed=7, warm=False)
    expected = 0.0027 * warm.size
    print(
        f"switching transient, 20 switches x 50 frames x 2 axes: beyond 3 sigma bumpless "
        f"{int(np.sum(np.abs(warm) > 3 * sigma))} (max {np.max(np.abs(warm) / sigma):.2f} sigma), "
        f"cold start {int(np.sum(np.abs(cold) > 3 * sigma))} (max {np.max(np.abs(cold) / sigma):.1f} sigma); "
        f"noise alone {expected:.1f}"
    )
    frames = new.settling_frames(1e-4)
    run = tt.simulate(plant, {"int": tt.Integrator(0.3)}, 2 * frames, seed=1)["int"]
    previous = np.vstack([np.zeros((1, 2)), run.commands[:-1]])[-frames:]
    costs = []
    for _ in range(20):
        started = time.perf_counter()
        new.start_from(run.residuals[-frames:], previous)
        costs.append(time.perf_counter() - started)
    print(f"warm start over {frames} frames (LQG.start_from): {1e3 * np.median(costs):.2f} ms (median of 20)")


if __name__ == "__main__":
    main()
