"""Write the example telemetry
===========================

Write the small example telemetry files of ``examples/data`` (run from the repository root).

``synthetic_openloop_100hz.npy``: 60 s of open-loop tip/tilt at 100 Hz, shape (6000, 2),
radians RMS: the demo's injected disturbance (AR(2) atmosphere; 9 Hz in tip, 14 and
27 Hz in tilt) plus white measurement noise of 2 and 4 mrad, the levels the simulated
FAST bench measures. Seeded, so the file is reproducible.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ttlqg.demo import injected_disturbance
from ttlqg.realtime import Stochastic

FS = 100.0


def main() -> None:
    folder = Path(__file__).parent / "data"
    folder.mkdir(exist_ok=True)
    n = round(60 * FS)
    disturbance = Stochastic(injected_disturbance(FS), seed=11).values(n, FS)
    noise = np.random.default_rng(12).standard_normal((n, 2)) * np.array([0.002, 0.004])
    np.save(folder / "synthetic_openloop_100hz.npy", disturbance + noise)
    print(f"wrote {folder / 'synthetic_openloop_100hz.npy'}")


if __name__ == "__main__":
    main()
