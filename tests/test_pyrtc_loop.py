"""End to end on pyRTC's own synthetic Shack-Hartmann loop, stepped in one process (the pyrtc extra).

The loop is pyRTC's (sensor, slopes, Loop, streams); the disturbance is frame-locked and
seeded, so each controller meets the same frames and a run is reproducible. Checked: the
stepped delay is the one pyRTC's bookkeeping assumes (its pseudo-open loop is the
disturbance only at the right ``delay_frames``), and ttlqg's predictor beats each of
pyRTC's controllers where the disturbance has lines, and is within 5% of the best where
it has none (the issue's target, on one seeded realisation per case).
"""

from __future__ import annotations

import numpy as np
import pytest

import ttlqg as tt

pytest.importorskip("pyrtc", reason="pyRTC (the pyrtc extra) is not installed")
synthetic = pytest.importorskip("ttlqg.integrations.pyrtc_synthetic")

FS = 200.0


def _lines() -> tt.DisturbanceModel:
    atmosphere = tt.Atmosphere((0.98,), 0.01)
    return tt.DisturbanceModel(axes=(
        tt.AxisModel(atmosphere, (tt.Vibration(17.0, 0.002, 0.01), tt.Vibration(41.0, 0.002, 0.006)), 0.0, name="tip"),
        tt.AxisModel(atmosphere, (tt.Vibration(23.0, 0.002, 0.01),), 0.0, name="tilt")), fs=FS)  # fmt: skip


def _turbulence() -> tt.DisturbanceModel:
    axis = tt.AxisModel(tt.Atmosphere((1.6, -0.62), 0.01), (), 0.0)
    return tt.DisturbanceModel(axes=(axis, axis), fs=FS)


@pytest.mark.parametrize("assumed", [1, 2, 3])
def test_pyrtcs_pseudo_open_loop_is_the_disturbance_at_the_stepped_delay(assumed):
    added = np.random.default_rng(1).standard_normal((600, 2)).astype(np.float32) * 0.05
    conf = {"gain": 0.3, "predictor": {"type": "persistence", "delay_frames": assumed, "fit_frames": 600}}
    with synthetic.SyntheticLoop(4, FS, delay=2, added=added, loop_conf=conf) as system:
        disturbance = np.empty((400, 2))
        for k in range(400):
            system.step("predictive_integrator")
            disturbance[k] = system.wfs.last_modal_disturbance[:2]
        pol = system.loop.recorded_pol()[:, :2]
    # pyRTC's modal frame has residual = corrector - disturbance (its IM is measured by
    # pushing the corrector), so its pseudo-open loop is minus the disturbance.
    mismatch = np.std(pol[100:] + disturbance[100:]) / np.std(disturbance[100:])
    if assumed == 2:
        assert mismatch < 0.1
    else:
        assert mismatch > 0.3


@pytest.fixture(scope="module")
def comparison():
    cases = [synthetic.SyntheticCase("lines", _lines(), native_amplitude=0.3),
             synthetic.SyntheticCase("turbulence", _turbulence(), has_vibration=False)]  # fmt: skip
    return synthetic.compare_controllers(cases, n_modes=4, train_frames=1024, score_frames=1024,
                                         integrator_gains=(0.5,))  # fmt: skip


def test_every_controller_closes_the_loop(comparison):
    for case in comparison:
        assert [s.controller for s in case.scores] == list(synthetic.CONTROLLERS)
        for score in case.scores:
            assert np.all(np.isfinite(score.rms)) and score.total > 0
            assert score.step_us[0] > 0 and score.step_us[1] >= score.step_us[0]
        assert case.score("integrator").total > case.score("ttlqg").total


def test_ttlqg_beats_each_pyrtc_controller_where_there_are_lines(comparison):
    lines = comparison[0]
    ttlqg = lines.score("ttlqg").total
    for name in ("integrator", "ar_kalman", "least_squares"):
        assert ttlqg < lines.score(name).total, f"{name}: {lines.score(name).total:.4g} vs ttlqg {ttlqg:.4g}"


def test_ttlqg_is_within_five_percent_of_the_best_where_there_are_none(comparison):
    turbulence = comparison[1]
    assert not turbulence.has_vibration
    assert turbulence.ttlqg_ratio() <= 1.05


def test_the_comparison_serialises(comparison):
    document = comparison[0].to_dict()
    assert document["case"] == "lines" and len(document["scores"]) == len(synthetic.CONTROLLERS)
    with pytest.raises(tt.ParameterError, match="no controller"):
        comparison[0].score("nothing")


def test_pyrtcs_manager_builds_the_loop_with_ttlqgs_predictor_from_a_config():
    # As a lab enables it: a config naming the loop through ttlqg, run by pyRTC's soft-RTC
    # manager (its threads, its streams). Only the wiring is asserted: timing here is real.
    import os
    import time

    from pyrtc.manager import RTCManager
    from pyrtc.streams import clear_shms

    tag = f"ttlqgmgr{os.getpid()}"
    names = {name: f"{tag}_{name}" for name in ("wfs", "wfs_raw", "signal", "signal_2d", "wfc", "wfc_2d")}
    config = {
        "wfs": {"class_name": "SyntheticSHWFS", "name": f"{tag}-wfs", "width": 32, "height": 32,
                "frame_rate_hz": 200.0, "sub_ap_spacing": 8, "num_modes": 4, "functions": ["expose"],
                "input_streams": {"wfc": names["wfc"]},
                "output_streams": {"wfs": names["wfs"], "wfs_raw": names["wfs_raw"]}},
        "slopes": {"class_name": "SlopesProcess", "type": "SHWFS", "signal_type": "slopes", "sub_ap_spacing": 8,
                   "sub_ap_offset_x": 0, "sub_ap_offset_y": 0, "functions": ["compute_signal"],
                   "input_streams": {"wfs": names["wfs"]},
                   "output_streams": {"signal": names["signal"], "signal_2d": names["signal_2d"]}},
        "wfc": {"class_name": "SyntheticWFC", "name": f"{tag}-wfc", "num_actuators": 4, "num_modes": 4,
                "functions": ["send_to_hardware"], "input_streams": {"wfc": names["wfc"]},
                "output_streams": {"wfc": names["wfc"], "wfc_2d": names["wfc_2d"]}},
        "loop": {"class_name": "ttlqg.integrations.pyrtc.Loop", "gain": 0.3, "functions": ["predictive_integrator"],
                 "input_streams": {"signal": names["signal"]}, "output_streams": {"wfc": names["wfc"]},
                 "predictor": {"type": "ttlqg", "fs": 200.0, "delay_frames": 1, "fit_frames": 512}},
        "manager": {"mode": "soft-rtc"},
    }  # fmt: skip
    manager = RTCManager.from_config(config, mode="soft")
    try:
        manager.validate()
        manager.start()
        loop = manager.get_component("loop")
        assert type(loop.predictor).__name__ == "TtlqgPredictor" and loop.predictor.horizon == 1
        deadline = time.monotonic() + 60.0
        while loop._pol_count < 20 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert loop._pol_count >= 20  # the predictor is called every frame (before a fit: persistence)
    finally:
        manager.stop()
        clear_shms(list(names.values()))
