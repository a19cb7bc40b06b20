"""Per-step cost of the predictive controller (2 axes x 32 and x 256 taps) against a naive numpy implementation.

Run: python benchmarks/bench_predictive_step.py   (or `make bench`)

Both run the same predictor in the same process; the naive version keeps its history in
a list and stacks it each step. Read the ratio and the p99: MagAO-X reports under 10 us
for its C++ tip/tilt predictor of 32 taps, the aim here. The validated predictor chooses
up to 512 lags (crowded spectra take 128-512, issue 26), so 256 taps are timed too: its
aim is the same 10 us (one product of a 512-long window, no allocation).
"""

from __future__ import annotations

import time

import numpy as np

import ttlqg as tt

AXES, DELAY = 2, 1
TAPS = (32, 256)
TARGET_P99 = 10e-6


def predictor(taps: int) -> tt.ARPredictor:
    rng = np.random.default_rng(0)
    coefficients = rng.standard_normal((taps * AXES, AXES)) * 0.01 / np.sqrt(taps)
    return tt.ARPredictor(coefficients, np.zeros(AXES), taps, DELAY, np.ones(AXES))


def naive_factory(model: tt.ARPredictor):
    history = [np.zeros(AXES) for _ in range(model.order)]
    commands = [np.zeros(AXES) for _ in range(DELAY)]

    def step(y: np.ndarray) -> np.ndarray:
        history.insert(0, y - commands[0])
        history.pop()
        u = -(np.concatenate(history) @ model.coefficients)
        commands.pop(0)
        commands.append(u)
        return u

    return step


def per_step(step, n: int = 20_000) -> np.ndarray:
    y = np.array([0.01, -0.02])
    times = np.empty(n)
    clock = time.perf_counter_ns
    for k in range(n):
        start = clock()
        step(y)
        times[k] = clock() - start
    return times * 1e-9


def main() -> None:
    for taps in TAPS:
        model = predictor(taps)
        controller = tt.Predictive(model)
        naive = naive_factory(model)
        fast_times, naive_times = [], []
        for _ in range(3):  # alternated, so a burst of load hits both alike
            fast_times.append(per_step(controller.step))
            naive_times.append(per_step(naive))
        fast, slow = np.concatenate(fast_times), np.concatenate(naive_times)
        p99 = np.percentile(fast, 99)
        print(f"{AXES} axes x {taps} taps:")
        print(f"  naive numpy step:  p50 {np.median(slow) * 1e6:6.2f} us, p99 {np.percentile(slow, 99) * 1e6:6.2f} us")
        print(f"  Predictive.step:   p50 {np.median(fast) * 1e6:6.2f} us, p99 {p99 * 1e6:6.2f} us")
        print(
            f"  ratio (p50): {np.median(slow) / np.median(fast):.1f}x; "
            f"{'meets' if p99 < TARGET_P99 else 'MISSES'} the aim of {TARGET_P99 * 1e6:.0f} us at p99"
        )


if __name__ == "__main__":
    main()
