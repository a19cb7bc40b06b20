"""Identify your own telemetry
===========================

Identify a disturbance model from your own telemetry, and see what LQG would gain on it.

Run::

    python examples/identify_your_telemetry.py                       # the example series
    python examples/identify_your_telemetry.py FILE --fs 1000 --out DIR

Reads an open-loop (or pseudo-open-loop) tip/tilt series, identifies the model on the
whole of it (printing the report and writing ``identification.png``), then replays
open loop, a tuned integrator, LQG and the data-driven predictor on its second half,
trained on the first (``rejection.png`` and the table). The documentation renders this
script's figures.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import ttlqg as tt
from ttlqg.tuning.evaluation import replay_experiment

EXAMPLE_NAME = "synthetic_openloop_100hz.npy"
"""The example series, in ``examples/data`` beside this script."""


def main(file: Path, fs: float, out: Path, delay: int = 1, units: str = "units") -> None:
    out.mkdir(parents=True, exist_ok=True)
    data = tt.read_telemetry(file)
    result = tt.identify(data, fs, units=units)  # the model, the spectrum it was fitted to, each axis's fit
    print(result.report())
    result.save(out / "identification.h5")  # tt.IdentificationResult.load reads it back
    result.plot(title=f"{file.name}: data and model").savefig(out / "identification.png", dpi=100)

    replay = replay_experiment(data, fs, delay)  # identify and tune on the first half, score on the second
    replay.plot(title=f"{file.name}: rejection, delay {delay}").savefig(out / "rejection.png", dpi=100)
    print(f"\nheld-back half, delay {delay}: residual RMS / prediction floor per axis {replay.axis_names}")
    for name, ratios in replay.ratio_to_floor.items():
        print(f"  {name:10s} " + "  ".join(f"{ratio:7.3f}" for ratio in ratios))


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("file", nargs="?", type=Path, default=None, help="default: the example series")
    parser.add_argument("--fs", type=float, default=100.0, help="sampling frequency, Hz")
    parser.add_argument("--out", type=Path, default=Path("identify_output"))
    parser.add_argument("--units", default=None, help="the series' units (default: rad for the example, else units)")
    arguments = parser.parse_args()
    units = arguments.units or ("units" if arguments.file else "rad")  # the example series is in radians
    main(arguments.file or Path(__file__).parent / "data" / EXAMPLE_NAME, arguments.fs, arguments.out, units=units)
