"""``ttlqg sweep`` on Dask: 1 against 2 local workers, and Dask's overhead per cell against a plain loop.

Run: python benchmarks/bench_sweep.py   (or `make bench`)

The grid is the shared telemetry (``../shared/data``: the Keck night at 1 kHz and the
three SEAL runs at 100 Hz) x delays 1 and 2, or, where those files are absent, four
synthetic series of the same lengths. All three runs are timed in the same process on
the same cells: a plain loop over :func:`ttlqg.sweep.run_cell`, then the sweep on one
and on two workers (fresh output folders, so nothing is skipped; cluster start-up
included). Read the ratios.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from ttlqg.tuning.sweep import expand_paths, plan_sweep, run_cell, run_sweep

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
REAL = {
    "keck_n0088_pseudo_open_loop.npy": 1000.0,
    "seal_lab_openloop_tt_13_07_2021_12.npy": 100.0,
    "seal_lab_openloop_tt_13_07_2021_14.npy": 100.0,
    "seal_lab_openloop_tt_14_07_2021_16.npy": 100.0,
}


def grid(folder: Path) -> list[str]:
    if all((SHARED / name).exists() for name in REAL):
        return [f"{SHARED / name}@{fs:g}" for name, fs in REAL.items()]
    rng = np.random.default_rng(0)
    paths = []
    for index, (n, fs) in enumerate(((100_000, 1000.0), (10_000, 100.0), (10_000, 100.0), (10_000, 100.0))):
        data = np.cumsum(rng.standard_normal((n, 2)), axis=0) * 0.01 + 0.05 * rng.standard_normal((n, 2))
        path = folder / f"synthetic{index}.npy"
        np.save(path, data)
        paths.append(f"{path}@{fs:g}")
    return paths


def main() -> None:
    with tempfile.TemporaryDirectory() as scratch:
        folder = Path(scratch)
        cells = plan_sweep(expand_paths(grid(folder)), [1, 2])
        start = time.perf_counter()
        for cell in cells:
            run_cell(cell)
        loop = time.perf_counter() - start
        timings = {}
        for workers in (1, 2):
            result = run_sweep(cells, folder / f"out{workers}", n_workers=workers, report=False)
            timings[workers] = result.seconds
        n = len(cells)
        print(f"{n} cells (files x delays), plain loop over run_cell: {loop:6.2f} s ({loop / n:.2f} s a cell)")
        for workers, seconds in timings.items():
            print(f"sweep on {workers} local worker(s), cluster start-up included: {seconds:6.2f} s")
        print(f"speed-up, 2 workers against 1: {timings[1] / timings[2]:.2f}x")
        print(f"Dask's overhead per cell (1 worker against the plain loop): {(timings[1] - loop) / n:+.2f} s")


if __name__ == "__main__":
    main()
