"""Pseudo-open-loop reconstruction and the ttlqg command end to end."""

from __future__ import annotations

import numpy as np
import pytest
from tests.data_paths import KECK_CENTROIDS, KECK_COMMANDS, KECK_POL, requires_shared_data

import ttlqg as tt


@requires_shared_data
def test_keck_pseudo_open_loop_matches_the_provided_file_to_float32():
    residuals, commands = tt.read_telemetry(KECK_CENTROIDS), tt.read_telemetry(KECK_COMMANDS)
    provided = np.load(KECK_POL)
    rebuilt = tt.pseudo_open_loop(residuals, commands, delay=1)
    assert rebuilt.shape == provided.shape
    # The file was written in float32: rounding our float64 sum to float32 gives it exactly,
    # and the unrounded sum is within one float32 rounding of it.
    np.testing.assert_array_equal(rebuilt.astype(np.float32), provided)
    spacing = np.spacing(np.abs(provided).astype(np.float32)).astype(float)
    assert np.all(np.abs(rebuilt - provided) <= spacing)


def test_pseudo_open_loop_inverts_replay(rng):
    open_loop = rng.standard_normal((500, 2))
    run = tt.replay(open_loop, {"i": tt.Integrator(0.4)}, delay=2)["i"]
    rebuilt = tt.pseudo_open_loop(run.residuals, run.commands, 2, commands_add=True)
    np.testing.assert_allclose(rebuilt, open_loop[2:], atol=1e-12)
    # In the AO-telemetry convention the recorded correction is minus the corrector position.
    np.testing.assert_allclose(tt.pseudo_open_loop(run.residuals, -run.commands, 2), open_loop[2:], atol=1e-12)


def test_pseudo_open_loop_errors(rng):
    with pytest.raises(tt.ShapeError, match="commands must have the shape"):
        tt.pseudo_open_loop(np.zeros((10, 2)), np.zeros((9, 2)), 1)
    with pytest.raises(tt.ParameterError, match="delay must be an integer"):
        tt.pseudo_open_loop(np.zeros((10, 2)), np.zeros((10, 2)), -1)


