"""LQG from an identified model against the data-driven predictive controller, as the training data grow.

Run: python benchmarks/bench_training_length.py [--plot training_length.png]

On the paper's three-vibration case (two axes at 1 kHz, delay 1), each controller is
trained on an open-loop record of N samples, then judged by its *analytic* residual
variance on the true plant (``tt.predicted_variance``: no Monte Carlo noise), as a ratio
to the LQG designed on the true model. Where the data are short, the LQG's few
parameters win; as they grow the predictor catches up. Three records per length (seeds)
and the median is printed. The paper's identity case is left out: its plant integrates
its commands, outside the ``y = ol + u`` convention the predictor rebuilds ol from.
"""

from __future__ import annotations

import argparse
import logging

import numpy as np

import ttlqg as tt
from ttlqg.paper import three_vibration_case

LENGTHS = (1_000, 2_000, 5_000, 10_000, 20_000, 50_000)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plot", default=None, help="Write the figure (PNG) here.")
    parser.add_argument("--seeds", type=int, default=3)
    options = parser.parse_args(argv)
    logging.disable(logging.WARNING)
    case = three_vibration_case()
    plant = case.plant()
    best = float(np.sum(tt.predicted_variance(plant, tt.LQG(plant))))
    rows = []
    print(f"{'N':>7} {'LQG (identified)':>17} {'predictive':>11}   (total variance / LQG on the true model)")
    for n in LENGTHS:
        lqg, predictive = [], []
        for seed in range(options.seeds):
            record = tt.simulate(plant, {"ol": tt.OpenLoop()}, n, seed=100 + seed)["ol"].residuals
            model = tt.identify(record, case.fs).model
            lqg.append(float(np.sum(tt.predicted_variance(plant, tt.LQG(model.to_statespace(delay=case.delay))))))
            controller = tt.Predictive.from_training(record - record.mean(axis=0), case.delay)
            predictive.append(float(np.sum(tt.predicted_variance(plant, controller))))
        row = (n, np.median(lqg) / best, np.median(predictive) / best)
        rows.append(row)
        print(f"{row[0]:>7} {row[1]:>17.3f} {row[2]:>11.3f}", flush=True)
    if options.plot:
        from matplotlib.figure import Figure

        figure = Figure(figsize=(6, 4))
        ax = figure.add_subplot()
        lengths = [r[0] for r in rows]
        ax.semilogx(lengths, [r[1] for r in rows], "o-", label="LQG, identified model")
        ax.semilogx(lengths, [r[2] for r in rows], "s-", label="predictive (ridge AR)")
        ax.axhline(1.0, color="0.5", lw=0.8)
        ax.set_xlabel("training samples (1 kHz)")
        ax.set_ylabel("residual variance / LQG on the true model")
        ax.set_title("three-vibration case, delay 1", fontsize=9)
        ax.legend()
        figure.tight_layout()
        figure.savefig(options.plot, dpi=110)
        print(f"figure written to {options.plot}")


if __name__ == "__main__":
    main()
