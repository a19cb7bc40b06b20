"""Closed-loop self-tuning: warm start, bumpless switch, refusals, and the paper's two models."""

from __future__ import annotations

import numpy as np
import pytest
from tests.adversarial import crowded_spectrum
from tests.switching import Increments, forced_switch_residuals

import ttlqg as tt
from ttlqg.paper import identity_model, three_vibration_case
from ttlqg.tuning.closed_loop_design import DEFAULT_IMPROVEMENT, design_from_closed_loop


@pytest.fixture(scope="module")
def case():
    return three_vibration_case()


def test_start_from_with_own_commands_is_the_running_estimate(case):
    """LQG.start_from over the frames an LQG ran on, with its own commands, gives its estimate and command."""
    plant = case.plant()
    lqg = tt.LQG(plant)
    run = tt.simulate(plant, {"lqg": lqg}, 400, seed=3)["lqg"]
    previous = np.vstack([np.zeros((1, 2)), run.commands[:-1]])  # u_{-1} = 0: the step's reset state
    fresh = tt.LQG(plant)
    command = fresh.start_from(run.residuals, previous)
    np.testing.assert_allclose(command, run.commands[-1], rtol=1e-9, atol=1e-12 * np.abs(run.commands).max())
    # ... and goes on as the original would have.
    y = np.array([0.01, -0.02])
    np.testing.assert_allclose(fresh.step(y), lqg.step(y), rtol=1e-9, atol=1e-14)


def test_start_from_forgets_its_start_within_the_settling_frames(case):
    """Under another controller's commands, the estimate from the last settling_frames equals the whole history's."""
    plant = case.plant()
    run = tt.simulate(plant, {"int": tt.Integrator(0.3)}, 6000, seed=5)["int"]
    previous = np.vstack([np.zeros((1, 2)), run.commands[:-1]])
    lqg = tt.LQG(plant)
    frames = lqg.settling_frames(1e-6)
    assert 1 < frames < 5000
    whole = tt.LQG(plant).start_from(run.residuals, previous).copy()
    recent = tt.LQG(plant).start_from(run.residuals[-frames:], previous[-frames:]).copy()
    short = tt.LQG(plant).start_from(run.residuals[-frames // 20 :], previous[-frames // 20 :]).copy()
    scale = np.abs(whole).max()
    assert np.abs(recent - whole).max() <= 1e-4 * scale
    assert np.abs(short - whole).max() > 10 * np.abs(recent - whole).max()  # too few frames do not settle


def test_start_from_takes_a_dropped_frame_as_a_time_update(case):
    plant = case.plant()
    run = tt.simulate(plant, {"int": tt.Integrator(0.3)}, 300, seed=1)["int"]
    previous = np.vstack([np.zeros((1, 2)), run.commands[:-1]])
    measured = run.residuals.copy()
    measured[150] = np.nan
    command = tt.LQG(plant).start_from(measured, previous)
    assert np.all(np.isfinite(command))
    with pytest.raises(tt.ShapeError, match="measurements"):
        tt.LQG(plant).start_from(np.full((3, 2), np.inf), np.zeros((3, 2)))


def test_switch_is_bumpless(case):
    """The 50 frames after a switch stay within 3 sigma of the new steady state, as often as Gaussian noise does.

    The frames are those the new controller's commands act on (from the one after the
    switch, at delay 1; the switch frame's own residual is the old controller's). Over
    20 switches (2000 residual samples), a residual beyond 3 sigma of the LQG's
    predicted steady state is expected 0.27% of the time (5.4 samples); more than 16
    has a probability below 1e-4 without a transient. The same switch with the new
    LQG's estimate started from zero throws the loop off for its first frames.
    """
    plant = case.plant()
    new = tt.LQG(plant)
    sigma = np.sqrt(tt.predicted_variance(plant, new))
    warm = forced_switch_residuals(plant, new, 20, seed=7, warm=True)
    beyond = int(np.sum(np.abs(warm) > 3 * sigma))
    assert beyond <= 16, f"{beyond} of {warm.size} residuals beyond 3 sigma after a bumpless switch"
    cold = forced_switch_residuals(plant, new, 3, seed=7, warm=False)
    assert np.sum(np.abs(cold) > 3 * sigma) >= 15  # chance alone: 0.8 of these 300 samples


def test_refuses_a_design_predicted_worse_than_the_running_controller(case):
    """Closed loop under the true LQG: a design from 20 s of its telemetry cannot beat it by 20%."""
    plant = case.plant()
    best = tt.LQG(plant)
    run = tt.simulate(plant, {"lqg": best}, 20_000, seed=2)["lqg"]
    design = design_from_closed_loop(run.residuals, run.commands, case.fs, case.delay, best, improvement=0.2)
    assert not design.accepted and "no design is better" in design.reason
    assert design.controller is not None and len(design.predicted_new) == 2
    assert sum(design.predicted_new) > 0.8 * sum(design.predicted_running)


def test_a_model_the_verdict_finds_wanting_leaves_the_choice_to_the_held_back_tail():
    """Issue 26: adequacy is reported, not a veto; the choice among the candidates is made on the held-back tail.

    A crowded short record (mains harmonics, a close pair, lines narrower than a bin)
    under an integrator. Without escalation the model class misses part of the spectrum
    (its verdict is well above the limit): its LQG still beats the integrator on the
    tail it did not see, but the long predictive controller beats the LQG by more than
    the margin, so the predictive one is switched in, with the verdict in the reason.
    With escalation (the default) the residual brings the verdict to the limit, the
    LQG comes within the margin of the predictive controller and is the one kept.
    """
    data, fs = crowded_spectrum(0)
    run = tt.replay(data, {"int": tt.Integrator(0.3)}, 1)["int"]
    options = {"escalate": False}
    design = design_from_closed_loop(run.residuals, run.commands, fs, 1, tt.Integrator(0.3), identify_options=options)
    assert max(design.adequacy) > tt.ADEQUACY_LIMIT
    assert design.accepted and "held-back last" in design.reason and "best linear predictor" in design.reason
    held = design.held_back_designs
    assert sum(held["LQG"]) < (1 - DEFAULT_IMPROVEMENT) * sum(design.held_back_running)
    assert sum(held["predictive"]) < (1 - DEFAULT_IMPROVEMENT) * sum(held["LQG"])
    assert isinstance(design.controller, tt.Predictive) and design.held_back_new == held["predictive"]
    assert design.reason.startswith("the predictive:") and "trained again on all" in design.reason
    # The tail is identify's holdout: the last 20% of the pseudo-open loop (one frame fewer at delay 1).
    assert f"last {round(0.2 * (data.shape[0] - 1))} frames" in design.reason
    escalated = design_from_closed_loop(run.residuals, run.commands, fs, 1, tt.Integrator(0.3))
    assert escalated.accepted and max(escalated.adequacy) <= tt.ADEQUACY_LIMIT
    assert isinstance(escalated.controller, tt.LQG) and escalated.held_back_new == escalated.held_back_designs["LQG"]
    assert sum(escalated.held_back_new) < sum(held["LQG"])
    assert sum(escalated.held_back_new) * (1 - DEFAULT_IMPROVEMENT) <= sum(escalated.held_back_designs["predictive"])


def test_a_failed_identification_leaves_the_predictive_candidate(case, monkeypatch):
    """Where no model can be made from the window, the model-free candidate is still chosen on the tail."""
    import ttlqg.identification

    def refuse(*args, **kwargs):
        raise tt.ParameterError("no model today")

    plant = case.plant()
    run = tt.simulate(plant, {"int": tt.Integrator(0.3)}, 6000, seed=4)["int"]
    monkeypatch.setattr(ttlqg.identification, "identify", refuse)
    design = design_from_closed_loop(run.residuals, run.commands, case.fs, case.delay, tt.Integrator(0.3))
    assert design.accepted and isinstance(design.controller, tt.Predictive)
    assert "no LQG: no model today" in design.reason and design.model is None and design.predicted_new is None
    assert set(design.held_back_designs) == {"predictive"}
    assert sum(design.held_back_new) < (1 - DEFAULT_IMPROVEMENT) * sum(design.held_back_running)


def test_a_replay_that_fails_is_a_refusal_not_a_crash(case, monkeypatch):
    """design_from_closed_loop never raises for what the data do: a candidate the replay refuses is a refusal."""
    import ttlqg.tuning.closed_loop_design as design_module

    def refuse(*args, **kwargs):
        raise tt.ShapeError("no replay today")

    plant = case.plant()
    run = tt.simulate(plant, {"int": tt.Integrator(0.3)}, 6000, seed=4)["int"]
    monkeypatch.setattr(design_module, "replay", refuse)
    design = design_from_closed_loop(run.residuals, run.commands, case.fs, case.delay, tt.Integrator(0.3))
    assert not design.accepted and "could not be replayed on the window: no replay today" in design.reason
    assert isinstance(design.controller, tt.LQG) and design.model is not None


def test_refuses_when_no_model_can_be_identified():
    run = np.zeros((500, 2))  # a loop that measured nothing: degenerate, refused with the reason
    design = design_from_closed_loop(run, np.zeros((500, 2)), 1000.0, 1, tt.Integrator(0.3))
    assert not design.accepted and design.reason.startswith("no design from") and design.controller is None


def test_self_tuning_reaches_the_true_lqg_after_its_first_switch(case):
    """Three-vibration case, from an integrator: after the first re-tune the loop is within 5% of the true LQG.

    Judged by analytic variance on the true plant (no sampling noise): the switched-in
    design against the LQG designed from the true model. The first switch is logged with
    its model, both predictions and both held-back scores, and the residual after it
    matches its prediction.
    """
    plant = case.plant()
    tuning = tt.SelfTuning(case.fs, case.delay, interval=20.0)
    run = tt.simulate(plant, {"self": tuning}, 30_000, seed=11)["self"]
    switches = [e for e in tuning.events if e.accepted]
    assert switches and switches[0].frame == 20_000
    first = switches[0]
    assert first.model["schema"] == "ttlqg.disturbance_model" and "held-back last 4000 frames" in first.reason
    # Chosen on the tail the model did not see: the replayed design beat the integrator there by the margin.
    assert sum(first.held_back_new) < (1 - DEFAULT_IMPROVEMENT) * sum(first.held_back_running)
    assert set(first.held_back_designs) == {"LQG", "predictive"}
    assert first.held_back_new == first.held_back_designs["LQG"]
    tuned = tuning.controller
    achieved = tt.predicted_variance(plant, tuned).sum()
    optimal = tt.predicted_variance(plant, tt.LQG(plant)).sum()
    integrator = tt.predicted_variance(plant, tt.Integrator(0.3)).sum()
    assert achieved <= 1.05 * optimal < integrator
    settled = run.residuals[21_000:]
    assert np.var(settled, axis=0).sum() == pytest.approx(achieved, rel=0.15)


def test_self_tuning_on_the_identity_model():
    """The paper's identity model (a random walk, commands integrated, two frames late): within 5% of its LQG.

    The loop commands positions differenced into the model's increments (:class:`Increments`);
    the pseudo-open loop of positions two frames late is then the random walk plus noise,
    which identification sees. A stationary model of a random walk has no exact integral
    action, so its loop has no finite steady-state variance to predict; it is judged on
    the frames after its switch against the true LQG run on the same noise (paired, 30 000
    frames: the ratio's sampling error is well under 1%).
    """
    plant = identity_model()
    tuning = tt.SelfTuning(plant.fs, 2, n_axes=1, interval=60.0)
    runs = tt.simulate(plant, {"self": Increments(tuning), "lqg": tt.LQG(plant)}, 36_000, seed=4)
    first = next(e for e in tuning.events if e.accepted)
    assert first.frame == 6_000
    after = slice(first.frame + 100, None)
    tuned = np.mean(runs["self"].residuals[after] ** 2)
    optimal = np.mean(runs["lqg"].residuals[after] ** 2)
    assert tuned <= 1.05 * optimal
    assert optimal == pytest.approx((3 + np.sqrt(5)) / 2 + 1, rel=0.05)  # the two-step prediction error


def test_events_are_json_ready_and_reset_clears_them(case):
    import json

    plant = case.plant()
    tuning = tt.SelfTuning(case.fs, case.delay, interval=5.0)
    tt.simulate(plant, {"self": tuning}, 5_500, seed=1)
    assert tuning.events
    text = json.dumps([event.to_dict() for event in tuning.events])
    assert "reason" in text and "held_back_designs" in text
    back = [tt.TuningEvent.from_dict(data) for data in json.loads(text)]
    assert json.dumps([e.to_dict() for e in back]) == text
    tuning.reset()
    assert tuning.events == [] and tuning.controller is tuning.initial


def test_parameters_are_checked():
    with pytest.raises(tt.ParameterError, match="interval"):
        tt.SelfTuning(100.0, 1, interval=0.0)
    with pytest.raises(tt.ParameterError, match="interval"):
        tt.SelfTuning(100.0, 1, interval="10")
    with pytest.raises(tt.ParameterError, match=r"window must hold at least 257 frames"):
        tt.SelfTuning(100.0, 1, interval=2.0)
    with pytest.raises(tt.ParameterError, match="delay"):
        tt.SelfTuning(100.0, 0)
    with pytest.raises(tt.ParameterError, match="improvement"):
        tt.SelfTuning(100.0, 1, improvement=1.5)
    with pytest.raises(tt.ParameterError, match=r"controller must be a ttlqg\.LQG or a ttlqg\.Predictive"):
        tt.SelfTuning(100.0, 1).switch(tt.Integrator(0.2))


def _bench_experiment(**options):
    """A 50 Hz long-exposure bench (fits its budget on a loaded machine) with the demo's disturbance."""
    from ttlqg import realtime as rt
    from ttlqg.demo import injected_disturbance
    from ttlqg.optics import BenchConfig

    config = BenchConfig(
        seed=12, pupil_pixels=24, detector_pixels=128, frame_rate=50.0, exposure=0.01, readout_time=0.005
    )
    schedule = rt.Stochastic(injected_disturbance(config.frame_rate), seed=3)
    return rt.Experiment(schedule, options.pop("duration"), config=config, **options)


@pytest.fixture(scope="module")
def bench_calibration():
    return _bench_experiment(duration=0.1).prepare()


def test_self_tuning_on_the_bench_offline_logs_its_switch_in_the_telemetry(bench_calibration, tmp_path):
    """Offline Experiment: the first re-tune from closed loop switches to an LQG that beats the integrator."""
    from ttlqg import realtime as rt

    experiment = _bench_experiment(duration=24.0, calibration=bench_calibration, verify_alignment=False)
    tuning = tt.SelfTuning(50.0, 1, initial=tt.Integrator(0.3), interval=12.0)
    result = experiment.run(tuning, output=tmp_path / "run.h5")
    assert result.completed
    events = rt.ExperimentResult.load(tmp_path / "run.h5").metadata["controller"]["self_tuning"]
    assert events and events[0]["accepted"] and events[0]["frame"] == 600, [e["reason"] for e in events]
    switch = events[0]["frame"]
    before = np.mean(result.residuals[100:switch] ** 2, axis=0).sum()
    after = np.mean(result.residuals[switch + 25 :] ** 2, axis=0).sum()
    assert after < before  # the injected vibrations are what an integrator cannot reject


def test_self_tuning_in_real_time_designs_in_its_worker(bench_calibration, tmp_path):
    """Real time: the loop keeps its frames while the worker designs; the decision lands in the telemetry."""
    from ttlqg import realtime as rt

    with pytest.raises(tt.ParameterError, match="asynchronous=True"):
        _bench_experiment(duration=1.0, calibration=bench_calibration, offline=False).run(tt.SelfTuning(50.0, 1))
    experiment = _bench_experiment(duration=16.0, calibration=bench_calibration, offline=False, verify_alignment=False)
    tuning = tt.SelfTuning(50.0, 1, initial=tt.Integrator(0.3), interval=6.0, asynchronous=True)
    result = experiment.run(tuning, output=tmp_path / "run.h5")
    assert result.completed, result.reason
    assert tuning._executor is None  # the worker is stopped with the run
    events = rt.ExperimentResult.load(tmp_path / "run.h5").metadata["controller"]["self_tuning"]
    assert events, "no re-tune came back from the worker"
    for event in events:
        assert 299 <= event["requested"] < event["frame"] < experiment.n_frames  # a full window first
        assert event["seconds"] > 0 and event["reason"]
    a = result.arrays
    assert np.all(np.isfinite(a["command"]))
    # A switch, where there was one, is bumpless: of the 100 residuals of the 50 frames after
    # it, at most 3 lie beyond 3 sigma of the new steady state (measured after them; 0.27
    # expected from Gaussian noise, 4 or more has a probability near 1e-4).
    for event in (e for e in events if e["accepted"]):
        k = event["frame"]
        kept = (a["flags"] & rt.DROPPED) == 0
        steady = result.residuals[k + 51 :][kept[k + 51 :]]
        if steady.shape[0] < 100:
            continue  # switched too late in the run for a steady state to compare with
        sigma = steady.std(axis=0)
        window = result.residuals[k + 1 : k + 51][kept[k + 1 : k + 51]]
        assert np.sum(np.abs(window - steady.mean(axis=0)) > 3 * sigma) <= 3


def test_a_re_tune_bridges_short_gaps_and_avoids_long_ones(case):
    """Dropped frames in the window: runs of <= 2 are interpolated (and counted), a longer one splits the window."""
    from ttlqg.tuning.closed_loop_design import _fill_short_gaps, _longest_finite_stretch

    rows = np.arange(20.0).reshape(10, 2)
    rows[3] = np.nan
    rows[[6, 7]] = np.nan
    filled, count = _fill_short_gaps(rows)
    assert count == 3
    np.testing.assert_allclose(filled, np.arange(20.0).reshape(10, 2))  # a line is interpolated exactly
    rows[[6, 7, 8]] = np.nan
    filled, count = _fill_short_gaps(rows)
    assert count == 1 and _longest_finite_stretch(filled) == slice(0, 6)
    # A window with a drop every 150 frames is identified whole, its drops said.
    plant = case.plant()
    run = tt.simulate(plant, {"int": tt.Integrator(0.3)}, 6000, seed=8)["int"]
    measured = run.residuals.copy()
    measured[75::150] = np.nan
    design = design_from_closed_loop(measured, run.commands, case.fs, case.delay, tt.Integrator(0.3))
    assert design.accepted and design.frames_used == 5999 and design.frames_filled == 40
    assert "40 dropped frames bridged" in design.reason
    tuning = tt.SelfTuning(case.fs, case.delay, interval=np.inf)
    tuning._decide(5999, design)
    tuning.step(np.zeros(2))
    import json

    json.dumps(tuning.events[0].to_dict(), allow_nan=False)  # plain JSON: no numpy scalar, no NaN


@pytest.mark.skipif(not hasattr(__import__("os"), "SCHED_IDLE"), reason="scheduling classes are Linux's")
def test_the_design_worker_runs_idle_and_is_promoted_when_a_design_waits(case):
    """The worker starts in the idle class; a design pending beyond promote_after moves it to the normal one."""
    import os
    import time

    plant = case.plant()
    run = tt.simulate(plant, {"int": tt.Integrator(0.3)}, 2100, seed=2)["int"]
    tuning = tt.SelfTuning(case.fs, case.delay, interval=2.0, asynchronous=True, promote_after=1e-3)
    try:
        tuning.reset()
        tuning.start_worker(wait=True)
        pid = tuning._worker.result()
        expected_nice = min(19, os.getpriority(os.PRIO_PROCESS, 0) + 10)  # os.nice adds to the parent's
        assert os.sched_getscheduler(pid) == os.SCHED_IDLE and os.getpriority(os.PRIO_PROCESS, pid) == expected_nice
        for y in run.residuals[:2000]:
            tuning.step(y)
        deadline = time.monotonic() + 60
        while not tuning.events and time.monotonic() < deadline:
            time.sleep(0.005)
            tuning.step(np.zeros(2))
        assert tuning.events and tuning.promotions == 1
        assert os.sched_getscheduler(pid) == os.SCHED_OTHER
    finally:
        tuning.close()
