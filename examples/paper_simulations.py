"""The paper's simulations
=======================

Reproduce the simulation section (2.4) of the SEAL LQG paper and print its table.

Usage: python examples/paper_simulations.py --out DIR [--steps N] [--seed S]

Writes time-series, PSD and rejection-transfer figures for both cases to DIR and
prints, per controller, the simulated and predicted residual RMS.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

from ttlqg import paper, plots


def _format_table(title: str, run: paper.ScenarioRun) -> str:
    lines = [title, f"{'controller':<24}{'simulated rms':>28}{'predicted rms':>28}{'flatness':>18}"]
    for row in run.table():
        predicted = "unstable" if row["predicted_rms"] is None else _vector(row["predicted_rms"])
        lines.append(
            f"{row['controller']:<24}{_vector(row['rms']):>28}{predicted:>28}{_vector(row['flatness'], 2):>18}"
        )
    return "\n".join(lines)


def _vector(values: np.ndarray, digits: int = 4) -> str:
    return " ".join(f"{value:.{digits}g}" for value in np.atleast_1d(values))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="folder for the figures")
    parser.add_argument("--steps", type=int, default=100_000, help="frames per simulation (default 100000)")
    parser.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    args.out.mkdir(parents=True, exist_ok=True)

    started = time.perf_counter()
    identity = paper.run_identity_case(args.steps, args.seed)
    vibrations = paper.run_three_vibration_case(args.steps, args.seed)
    for label, run in (("identity", identity), ("three_vibrations", vibrations)):
        fs = run.plant.fs
        plots.plot_time_series(run.results, fs, title=f"{label}: residuals").savefig(
            args.out / f"{label}_time_series.png", dpi=110
        )
        plots.plot_psds(run.results, fs, title=f"{label}: residual PSDs").savefig(
            args.out / f"{label}_psd.png", dpi=110
        )
        plots.plot_rejection(
            run.results,
            "open loop",
            fs,
            plant=run.plant,
            controllers=run.controllers,
            title=f"{label}: rejection transfer functions",
        ).savefig(args.out / f"{label}_rejection.png", dpi=110)

    print(_format_table(f"Case 1: identity model with a frame delay ({args.steps} frames)", identity))
    print()
    print(_format_table(f"Case 2: three vibrations + AR(2) atmosphere, delay 1 ({args.steps} frames)", vibrations))
    print(f"\nintegrator gain chosen by predicted variance: {vibrations.controllers['integrator'].name}")
    print(f"figures written to {args.out.resolve()} in {time.perf_counter() - started:.1f} s")


if __name__ == "__main__":
    main()
