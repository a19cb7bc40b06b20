"""Self-tuning on recorded telemetry against the honest floor (issue 26, item 4).

Run: python benchmarks/bench_self_tuning_floor.py [--seeds 0 1 2 3]   (or `make bench`)

Each series is replayed from ``Integrator(0.3)`` through ``tt.SelfTuning`` re-tuning
every quarter of the record (the crowded generator's 5-8 s records: windows of 1.2-2 s at
900 Hz-1 kHz; the shared Keck night, 1 kHz: its quarter, and again with 1.5 s windows; the
SEAL runs at 100 Hz: theirs), at delays 1 and 2. Each re-tune chooses between the LQG and
the long predictive controller on the window's held-back tail (``chosen``: the one the
first accepted re-tune switched in). After the first accepted re-tune, the loop's RMS residual (from the
switch on, the first 50 frames left to the transient) is divided by the honest floor on
the same frames: the validated predictor of :mod:`ttlqg.prediction` trained on everything
before the switch (what the loop had seen), scored on what follows. Issue 26's target:
within 5% of the floor (printed as met or missed). The integrator's ratio on the same
frames is beside it.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench_floor_shipped import DATA, SERIES
from tests.adversarial import crowded_spectrum

import ttlqg as tt
from ttlqg.prediction import fit_ar_predictor

TRANSIENT = 50
TARGET = 1.05


def after_first_retune(
    data: np.ndarray, fs: float, delay: int, interval: float
) -> tuple[float, str, np.ndarray, np.ndarray] | None:
    """Seconds of the first accepted re-tune, what it chose, and the loop's and integrator's RMS / floor after it."""
    data = data - data.mean(axis=0)
    tuning = tt.SelfTuning(fs, delay, initial=tt.Integrator(0.3), interval=interval)
    runs = tt.replay(data, {"self": tuning, "integrator": tt.Integrator(0.3)}, delay)
    accepted = [event for event in tuning.events if event.accepted]
    if not accepted:
        return None
    switch = accepted[0].frame
    start = switch + TRANSIENT
    predictor = fit_ar_predictor(data[:switch], delay)
    context = start - predictor.order - delay + 1
    floor = np.sqrt(predictor.error_variance(data[context:]))
    rms = {name: np.sqrt(np.mean(run.residuals[start:] ** 2, axis=0)) for name, run in runs.items()}
    chosen = accepted[0].controller.split(" (")[0]
    return switch / fs, chosen, rms["self"] / floor, rms["integrator"] / floor


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    options = parser.parse_args(argv)
    logging.disable(logging.WARNING)
    cases = []
    for seed in options.seeds:
        data, fs = crowded_spectrum(seed)
        cases.append((f"crowded seed {seed}", data, fs, data.shape[0] / fs / 4))
    if DATA.is_dir():
        for name, fs in SERIES:
            data = np.load(DATA / f"{name}.npy")
            cases.append((name, data, fs, data.shape[0] / fs / 4))
            if fs >= 1000.0:  # the shortest windows at 1 kHz
                cases.append((f"{name} (1.5 s)", data, fs, 1.5))
    print("series                              d | window (s) switch (s) chosen     | "
          "self-tuned / floor  integrator / floor")
    worst, misses, total = 0.0, 0, 0
    for name, data, fs, window in cases:
        for delay in (1, 2):
            outcome = after_first_retune(data, fs, delay, window)
            if outcome is None:
                print(f"{name:35s} {delay} | {window:9.2f}  no re-tune accepted")
                misses += 1
                total += 1
                continue
            seconds, chosen, tuned, integrator = outcome
            total += 1
            misses += bool(np.any(tuned > TARGET))
            worst = max(worst, float(tuned.max()))
            print(
                f"{name:35s} {delay} | {window:9.2f}  {seconds:9.2f} {chosen:10s} | "
                + " ".join(f"{v:.3f}" for v in tuned)
                + "        "
                + " ".join(f"{v:.3f}" for v in integrator),
                flush=True,
            )
    verdict = "met" if misses == 0 else f"MISSED on {misses}"
    held = f"{total - misses} of {total}; worst {worst:.3f}"
    print(f"within {TARGET} of the floor after the first re-tune: {verdict} ({held})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
