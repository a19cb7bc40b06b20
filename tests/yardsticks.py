"""An independent yardstick for the floor: the "strong floor" issue 26 measured against.

Plain least squares on one axis, its order (4 to 256 lags) chosen on the last quarter of
the training part, refitted on all of it and scored on the test part. It shares nothing
with :mod:`ttlqg.prediction` but :func:`ttlqg.prediction.lagged_regression` (the lagged
matrix is built and solved by ``numpy.linalg.lstsq``), so a floor at least as strong as
this one is not an artefact of the fast algebra that computes it.
"""

from __future__ import annotations

import numpy as np

from ttlqg.prediction import lagged_regression

ORDERS = (4, 8, 16, 32, 64, 96, 128, 192, 256)


def strong_floor(train: np.ndarray, test: np.ndarray, delay: int) -> float:
    """Mean square ``delay``-step error on ``test`` (1-D, units squared) of the yardstick predictor of ``train``."""
    train, test = np.asarray(train, dtype=float), np.asarray(test, dtype=float)
    cut = 3 * train.size // 4
    best = None
    for order in ORDERS:
        if cut - order - delay + 1 < 3 * order:
            break
        lagged, target = lagged_regression(train[:cut, None], order, delay)
        theta = np.linalg.lstsq(lagged, target, rcond=None)[0]
        held_lagged, held_target = lagged_regression(train[cut - order - delay + 1 :, None], order, delay)
        error = float(np.mean((held_target - held_lagged @ theta) ** 2))
        if best is None or error < best[0]:
            best = (error, order)
    if best is None:
        raise ValueError(f"train of {train.size} samples is too short for order {ORDERS[0]}")
    lagged, target = lagged_regression(train[:, None], best[1], delay)
    theta = np.linalg.lstsq(lagged, target, rcond=None)[0]
    # The test part's first predictions use the training part's last samples as lags, as replay's floor does.
    context = np.concatenate([train[train.size - best[1] - delay + 1 :], test])
    test_lagged, test_target = lagged_regression(context[:, None], best[1], delay)
    return float(np.mean((test_target - test_lagged @ theta) ** 2))
