"""The identification targets over many realisations of the adversarial family, and at another rate.

Run: python benchmarks/bench_adversarial.py [--seeds 0 1 2 3 4] [--fs 100 --seconds 120]

For every generator of ``tests/adversarial.py``, seed and delay (1, 2): the replay a user
runs (identify and tune on the first half, score on the second) and the issue's targets,
LQG no worse than the tuned integrator (0.5%) and LQG / floor <= 1.05 on every axis. The
test suite runs two seeds; this is the wider look (about 15 s a seed at 1 kHz on a
2-core machine). ``--fs`` re-runs the generators that take a rate at that rate.
"""

from __future__ import annotations

import argparse
import inspect
import logging
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.adversarial import FAMILY

from ttlqg.tuning.evaluation import replay_experiment


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--fs", type=float, default=None, help="Sampling rate for the generators that take one.")
    parser.add_argument("--seconds", type=float, default=None, help="Record length for those generators.")
    options = parser.parse_args(argv)
    logging.disable(logging.WARNING)
    failures, cases = [], 0
    for seed in options.seeds:
        for name, generator in FAMILY.items():
            keywords: dict[str, float] = {}
            accepted = inspect.signature(generator).parameters
            if options.fs is not None:
                if "fs" not in accepted or name in ("coupled_axes", "short_record"):
                    continue  # their lines are placed for their own rate
                keywords["fs"] = options.fs
            if options.seconds is not None and "seconds" in accepted:
                keywords["seconds"] = options.seconds
            data, fs = generator(seed=seed, **keywords)
            for delay in (1, 2):
                cases += 1
                result = replay_experiment(data, fs, delay).scores
                lqg, integrator = np.array(result["rms"]["lqg"]), np.array(result["rms"]["integrator"])
                floor = np.array(result["floor"])
                ok = bool(np.all(lqg <= 1.005 * integrator) and np.all(lqg <= 1.05 * floor))
                if not ok:
                    failures.append((seed, name, delay))
                against_integrator = np.array2string(lqg / integrator, precision=3)
                against_floor = np.array2string(lqg / floor, precision=3)
                print(
                    f"{'ok ' if ok else 'MISS'} seed {seed} {name:20s} d={delay} "
                    f"LQG/int {against_integrator} LQG/floor {against_floor}",
                    flush=True,
                )
    print(f"{cases - len(failures)} of {cases} cases meet the targets; misses: {failures or 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
