"""A delay that jumps between modes by a Markov chain: the chain, the plant, the exact variance, the jump LQGs.

Invariants tested: one mode is the ordinary fixed-delay plant (the jump variance equals
``predicted_variance`` and the mode-dependent LQG the ordinary LQG); the coupled Lyapunov
solution equals the fixed-point iteration of its recursion, and the simulation is the
same Markov jump system frame by frame; the coupled Riccati solution is verified and
optimal (no perturbation of its gains does better, and it is never worse than any
fixed-delay or mode-independent design); the chain estimated from timestamps recovers
the chain that generated them within its standard errors.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

import ttlqg as tt
from ttlqg.controllers import ControllerStateSpace
from ttlqg.errors import ParameterError, ShapeError, UnstableClosedLoopError
from ttlqg.markov_delay import (
    JumpPlant,
    MarkovDelay,
    MarkovDelayComparison,
    ModeDependentLQG,
    _mode_loops,
    compare_markov_delay,
    coupled_lyapunov,
    design_noise_model,
    jump_variance,
    mean_square_radius,
    mode_independent_lqg,
    simulate_markov_delay,
    solve_coupled_riccati,
)
from ttlqg.models import covariance_factor
from ttlqg.realtime.delay import estimate_delay_modes, transport_delays
from ttlqg.realtime.telemetry import ExperimentResult

FS = 1000.0


def _model(noise: float = 0.002) -> tt.DisturbanceModel:
    """Two axes, each with a vibration above fs/10 (the case where the delay matters)."""
    tip = tt.AxisModel(tt.Atmosphere((0.95,), 0.003), (tt.Vibration(18.0, 0.02, 0.002),
                       tt.Vibration(140.0, 0.01, 0.0015)), noise, name="tip")  # fmt: skip
    tilt = tt.AxisModel(tt.Atmosphere((1.7, -0.72), 0.004), (tt.Vibration(120.0, 0.015, 0.002),), noise, name="tilt")
    return tt.DisturbanceModel((tip, tilt), fs=FS)


def _small_model() -> tt.DisturbanceModel:
    """One atmosphere per axis and a slow vibration, with noise: a loop that is mean-square stable by a margin."""
    axis = tt.AxisModel(tt.Atmosphere((0.9,), 0.01), (tt.Vibration(30.0, 0.05, 0.004),), 0.01)
    return tt.DisturbanceModel((axis, tt.AxisModel(tt.Atmosphere((0.8,), 0.01), (), 0.01, name="tilt")), fs=FS)


def test_chain_validation_and_its_derived_laws():
    with pytest.raises(ParameterError, match="delays must be"):
        MarkovDelay((0.5, 2.0), np.eye(2))
    with pytest.raises(ParameterError, match="increasing"):
        MarkovDelay((2.0, 1.0), np.eye(2))
    with pytest.raises(ParameterError, match="rows sum to 1"):
        MarkovDelay((1.0, 2.0), [[0.5, 0.4], [0.5, 0.5]])
    with pytest.raises(ShapeError):
        MarkovDelay((1.0, 2.0), np.eye(3))
    with pytest.raises(ParameterError, match="share"):
        MarkovDelay.two_modes((1, 2), 1.2)
    chain = MarkovDelay.two_modes((1.0, 2.0), 0.3, 0.6)
    np.testing.assert_allclose(chain.stationary, [0.7, 0.3], atol=1e-12)
    np.testing.assert_allclose(chain.stationary @ chain.transition, chain.stationary, atol=1e-12)
    assert chain.mean_delay == pytest.approx(1.3)
    # The persistence is the chain's second eigenvalue.
    assert sorted(np.linalg.eigvals(chain.transition).real) == pytest.approx([0.6, 1.0])
    assert chain.dwell_frames == pytest.approx(1.0 / (1.0 - np.diag(chain.transition)))
    modes = chain.sample(40_000, 1)
    share = modes.mean()
    # Binomial error inflated by the chain's correlation, (1 + rho) / (1 - rho) = 4.
    assert abs(share - 0.3) < 4 * np.sqrt(0.3 * 0.7 * 4 / modes.size)


def test_chain_estimated_from_modes_recovers_the_chain_and_round_trips(tmp_path):
    chain = MarkovDelay.two_modes((1.0, 2.0), 0.2, 0.7)
    modes = chain.sample(50_000, 2)
    estimate = MarkovDelay.from_modes(modes, chain.delays, fs=FS)
    errors = estimate.standard_errors
    assert np.all(np.abs(estimate.transition - chain.transition) < 5 * errors + 1e-12)
    path = estimate.save(tmp_path / "chain.json")
    again = MarkovDelay.load(path)
    np.testing.assert_array_equal(again.counts, estimate.counts)
    np.testing.assert_allclose(again.transition, estimate.transition)
    assert again.delays == estimate.delays and again.fs == FS
    with pytest.raises(ParameterError, match="never left"):
        MarkovDelay.from_modes(np.array([0, 0, 0, 1]), (1.0, 2.0))
    with pytest.raises(ParameterError, match="indices"):
        MarkovDelay.from_modes(np.array([0, 3, 0]), (1.0, 2.0))


@pytest.mark.parametrize("delay", [1, 2, 1.4])
def test_one_mode_is_the_fixed_delay_loop(delay):
    model = _model()
    plant = JumpPlant.from_model(model, MarkovDelay.fixed(delay))
    lqg = tt.LQG.from_model(model, delay)
    fixed = model.to_statespace(delay)
    np.testing.assert_allclose(jump_variance(plant, lqg), tt.predicted_variance(fixed, lqg), rtol=1e-8)
    integrator = tt.Integrator(0.3, n_inputs=2)
    np.testing.assert_allclose(jump_variance(plant, integrator), tt.predicted_variance(fixed, integrator), rtol=1e-8)
    jump = ModeDependentLQG(plant)
    assert jump.regulator.residual < 1e-10
    np.testing.assert_allclose(jump_variance(plant, jump), tt.predicted_variance(fixed, lqg), rtol=1e-7)


def test_coupled_lyapunov_is_the_fixed_point_of_its_recursion_and_tests_stability():
    rng = np.random.default_rng(3)
    n = 5
    systems = [0.5 * rng.standard_normal((n, n)) / np.sqrt(n) for _ in range(3)]
    drives = [(lambda f: f @ f.T)(rng.standard_normal((n, 2))) for _ in range(3)]
    transition = rng.dirichlet(np.ones(3), size=3)
    radius = mean_square_radius(transition, systems)
    assert radius < 1.0
    solution = coupled_lyapunov(transition, systems, drives)
    iterate = [np.zeros((n, n)) for _ in range(3)]
    for _ in range(3000):
        iterate = [sum(transition[i, j] * (systems[i] @ iterate[i] @ systems[i].T + drives[i]) for i in range(3))
                   for j in range(3)]  # fmt: skip
    for got, want in zip(solution, iterate, strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    # The adjoint: X_i = G_i + A_i^T (sum_j p_ij X_j) A_i.
    adjoint = coupled_lyapunov(transition, systems, drives, adjoint=True)
    for i in range(3):
        expected = drives[i] + systems[i].T @ sum(transition[i, j] * adjoint[j] for j in range(3)) @ systems[i]
        np.testing.assert_allclose(adjoint[i], expected, rtol=1e-9, atol=1e-12)
    # Scaled past the mean-square boundary: refused, as the radius says.
    scale = 1.05 / np.sqrt(radius)
    assert mean_square_radius(transition, [scale * A for A in systems]) > 1.0
    with pytest.raises(UnstableClosedLoopError, match="mean-square"):
        coupled_lyapunov(transition, [scale * A for A in systems], drives)


def test_every_mode_stable_is_not_mean_square_stable():
    """Two loops each stable alone, switched fast, are not: the test is the coupled one, not per mode."""
    A1 = np.array([[0.0, 2.0], [0.0, 0.0]])
    A2 = np.array([[0.0, 0.0], [2.0, 0.0]])
    assert max(abs(np.linalg.eigvals(A1))) == 0.0 and max(abs(np.linalg.eigvals(A2))) == 0.0
    transition = np.full((2, 2), 0.5)
    assert mean_square_radius(transition, [A1, A2]) > 1.0
    with pytest.raises(UnstableClosedLoopError):
        coupled_lyapunov(transition, [A1, A2], [np.eye(2), np.eye(2)])


def test_simulation_is_the_markov_jump_system_frame_by_frame():
    model = _model()
    chain = MarkovDelay.two_modes((1.0, 2.0), 0.3, 0.5)
    plant = JumpPlant.from_model(model, chain)
    jump = ModeDependentLQG(plant)
    fixed = tt.LQG.from_model(design_noise_model(model, 0.05), 1.3)
    n = 1500
    runs, modes = simulate_markov_delay(plant, {"jump": jump, "fixed": fixed}, n, 7)
    # The same draws, in the simulation's order: modes, initial state, process, noise.
    rng = np.random.default_rng(7)
    assert np.array_equal(chain.sample(n, rng), modes)
    nd = plant.n_disturbance_states
    Ad, Wd = plant.A[:nd, :nd], plant.W[:nd, :nd]
    x0 = covariance_factor(scipy.linalg.solve_discrete_lyapunov(Ad, Wd), drop_null=False) @ rng.standard_normal(nd)
    process = rng.standard_normal((n, nd)) @ covariance_factor(Wd, drop_null=False).T
    noise = rng.standard_normal((n, 2)) @ covariance_factor(plant.V, drop_null=False).T
    for name, controller in (("jump", jump), ("fixed", fixed)):
        loops = _mode_loops(plant, controller)
        z = np.zeros(loops[0].A.shape[0])
        z[:nd] = x0
        residual = np.empty((n, 2))
        for k in range(n):
            loop = loops[modes[k]]
            residual[k] = loop.C @ z
            w = np.zeros(plant.n_states)
            w[:nd] = process[k]
            z = loop.A @ z + loop.process_feed @ w + loop.noise_feed @ noise[k]
        np.testing.assert_allclose(runs[name].noiseless_residuals, residual, rtol=1e-9, atol=1e-12)


def test_ensemble_variance_matches_the_coupled_lyapunov_solution():
    """Independent realisations of the closed loop (an ensemble, so the standard error is honest)."""
    model = _small_model()
    chain = MarkovDelay.two_modes((1.0, 2.0), 0.3, 0.5)
    plant = JumpPlant.from_model(model, chain)
    controller = ModeDependentLQG(plant)
    loops = _mode_loops(plant, controller)
    predicted = jump_variance(plant, controller, include_noise=False)
    rng = np.random.default_rng(11)
    runs, n_steps, start = 3000, 400, 200
    nz = loops[0].A.shape[0]
    Fw, Fv = covariance_factor(plant.W, drop_null=False), covariance_factor(plant.V, drop_null=False)
    z = np.zeros((runs, nz))
    theta = (rng.random(runs) < chain.stationary[1]).astype(int)
    squares = np.zeros((runs, 2))
    for k in range(n_steps):
        residual = np.where(theta[:, None] == 0, z @ loops[0].C.T, z @ loops[1].C.T)
        if k >= start:
            squares += residual**2
        w = rng.standard_normal((runs, Fw.shape[1])) @ Fw.T
        v = rng.standard_normal((runs, Fv.shape[1])) @ Fv.T
        nxt = [z @ L.A.T + w @ L.process_feed.T + v @ L.noise_feed.T for L in loops]
        z = np.where(theta[:, None] == 0, nxt[0], nxt[1])
        theta = (rng.random(runs) < chain.transition[theta, 1]).astype(int)
    per_run = squares / (n_steps - start)
    mean, stderr = per_run.mean(axis=0), per_run.std(axis=0, ddof=1) / np.sqrt(runs)
    assert np.all(np.abs(mean - predicted) < 5 * stderr), (mean / predicted, stderr / predicted)


def test_coupled_riccati_is_verified_and_its_gains_are_optimal():
    model = _model()
    chain = MarkovDelay.two_modes((1.0, 2.0), 0.3, 0.5)
    plant = JumpPlant.from_model(model, chain)
    solution = solve_coupled_riccati(plant)
    assert solution.residual < 1e-8
    for X in solution.X:
        assert np.linalg.eigvalsh(X).min() > -1e-10 * np.linalg.norm(X)
    jump = ModeDependentLQG(plant)
    best = jump_variance(plant, jump, include_noise=False).sum()
    # No perturbation of the regulator gains does better (the filter is exact; see the module).
    rng = np.random.default_rng(5)
    compared = 0
    for _ in range(4):
        perturbed = ModeDependentLQG(plant)
        perturbed.L = tuple(L + 1e-3 * np.linalg.norm(L) * rng.standard_normal(L.shape) / np.sqrt(L.size)
                            for L in jump.L)  # fmt: skip
        perturbed._build()
        try:
            assert jump_variance(plant, perturbed, include_noise=False).sum() >= best * (1 - 1e-9)
            compared += 1
        except UnstableClosedLoopError:
            pass
    assert compared >= 2
    # Never worse than a design that does not see the mode.
    independent = mode_independent_lqg(model, chain)
    assert best <= independent.variance * (1 + 1e-9)
    for delay in (1.0, 1.3, 2.0):
        try:
            fixed = jump_variance(plant, tt.LQG.from_model(model, delay), include_noise=False).sum()
        except UnstableClosedLoopError:
            continue
        assert best <= fixed * (1 + 1e-9)


def test_mode_independent_design_is_never_worse_than_the_fixed_designs():
    model = _small_model()
    chain = MarkovDelay.two_modes((1.0, 2.0), 0.1, 0.8)
    plant = JumpPlant.from_model(model, chain)
    design = mode_independent_lqg(model, chain)
    assert chain.delays[0] <= design.delay <= chain.delays[-1]
    np.testing.assert_allclose(jump_variance(plant, design.controller, include_noise=False).sum(), design.variance)
    for delay in (1.0, chain.mean_delay, 2.0):
        try:
            fixed = jump_variance(plant, tt.LQG.from_model(model, delay), include_noise=False).sum()
        except UnstableClosedLoopError:
            continue
        assert design.variance <= fixed * (1 + 1e-9)
    # Its design model adds the stated share of the disturbance's variance to the noise.
    noisy = design_noise_model(model, 0.1)
    signal = model.to_statespace(0).output_variance() - np.array([a.noise_sigma**2 for a in model.axes])
    np.testing.assert_allclose([a.noise_sigma**2 for a in noisy.axes],
                               [a.noise_sigma**2 for a in model.axes] + 0.1 * signal)  # fmt: skip


def test_mode_dependent_step_is_its_realisation_and_allocates_nothing():
    model = _small_model()
    chain = MarkovDelay.two_modes((1.0, 2.5), 0.4, 0.2)
    jump = ModeDependentLQG.from_model(model, chain)
    rng = np.random.default_rng(0)
    ys = rng.standard_normal((50, 2)) * 0.01
    modes = chain.sample(50, 1)
    # The realisation per mode, stepped by hand.
    state = np.zeros(jump.plant.n_states)
    realisations = [jump.mode_state_space(i) for i in range(2)]
    for y, mode in zip(ys, modes, strict=True):
        r: ControllerStateSpace = realisations[mode]
        expected = r.Cc @ state + r.Dc @ y
        got = jump.step_mode(y, mode)
        np.testing.assert_allclose(got, expected, rtol=1e-10, atol=1e-14)
        assert not got.flags.writeable
        state = r.Ac @ state + r.Bc @ y
    with pytest.raises(ShapeError):
        jump.step_mode(np.zeros(3), 0)
    jump.reset()
    first = jump.step(ys[0]).copy()
    jump.reset()
    assert np.array_equal(jump.step(ys[0]), first)


def test_jump_plant_refuses_what_it_cannot_model():
    model = _small_model()
    with pytest.raises(ParameterError, match="undelayed"):
        JumpPlant.from_model(model.to_statespace(1), MarkovDelay.fixed(1))
    with pytest.raises(ParameterError, match="MarkovDelay"):
        JumpPlant.from_model(model, (1, 2))
    with pytest.raises(ParameterError, match="residual"):
        design_noise_model(
            tt.DisturbanceModel((tt.AxisModel(None, (), 0.01, residual=tt.Residual((0.5,), 0.01)),), fs=FS), 0.1
        )


def test_comparison_table_and_its_file(tmp_path):
    model = _small_model()
    chain = MarkovDelay.two_modes((1.0, 2.0), 0.3, 0.5)
    table = compare_markov_delay(model, chain, n_steps=4000, seed=1)
    assert table.names[-2:] == ("mode-dependent", "integrator")
    dependent = table.names.index("mode-dependent")
    finite = [row for row in range(len(table.names)) if np.all(np.isfinite(table.analytic[row]))]
    assert all(table.analytic[dependent].sum() <= table.analytic[row].sum() * (1 + 1e-9) for row in finite)
    assert table.gain("mode-dependent") >= 0.0
    # No controller beats the bound, and the bound is the fixed-delay optimum's where the delay is fixed.
    assert np.all(table.analytic >= table.bound * (1 - 1e-9))
    one = compare_markov_delay(model, MarkovDelay.fixed(2.0))
    np.testing.assert_allclose(one.bound, one.analytic[one.names.index("mode-dependent")], rtol=1e-7)
    again = MarkovDelayComparison.load(table.save(tmp_path / "table.h5"))
    np.testing.assert_allclose(again.analytic, table.analytic)
    assert again.names == table.names and again.chain.delays == chain.delays


def test_transport_delays_and_the_chain_from_timestamps():
    chain = MarkovDelay.two_modes((1.0, 2.0), 0.25, 0.6)
    modes = chain.sample(20_000, 4)
    period = 10_000_000
    starts = np.arange(modes.size, dtype=np.int64) * period + 5_000
    # Exposure k + 1 sees u_{k-1} (mode 2) when command k lands after exposure k + 1 began.
    late = np.r_[modes[1:] == 1, False]
    commands = np.maximum.accumulate(starts + np.where(late, period + period // 2, period // 3))
    delays = transport_delays(starts, commands)
    # Exposure 0 has no command before it (nor exposure 1 if command 0 was late).
    assert delays[0] == -1 and np.array_equal(delays[2:], modes[2:] + 1)
    result = ExperimentResult({"exposure_start_ns": starts, "command_ns": commands}, "completed", {}, 100.0)
    estimate = estimate_delay_modes(result, base_delay=1.25)
    assert estimate.delays == (1.25, 2.25) and estimate.fs == 100.0
    assert np.all(np.abs(estimate.transition - chain.transition) < 5 * estimate.standard_errors)
    # A frame without a command, and a stall older than max_frames: no mode there.
    commands[100] = 0
    stalled = transport_delays(starts, commands, max_frames=1)
    assert stalled[101] == -1 or stalled[101] == 1
    single = ExperimentResult({"exposure_start_ns": starts, "command_ns": starts + period // 3}, "completed", {}, 100.0)
    fixed = estimate_delay_modes(single)
    assert fixed.delays == (1.0,) and fixed.n_modes == 1


def test_controller_file_of_the_mode_dependent_lqg_reads_back(tmp_path):
    model = _small_model()
    chain = MarkovDelay.two_modes((1.0, 2.0), 0.3, 0.5, fs=FS)
    jump = ModeDependentLQG.from_model(model, chain)
    path = tt.save_controller(tmp_path / "jump.json", jump, delay=1, fs=FS)
    loaded, document = tt.load_controller(path)
    assert document["kind"] == "markov-lqg" and type(loaded) is ModeDependentLQG
    rng = np.random.default_rng(2)
    for y, mode in zip(rng.standard_normal((100, 2)) * 0.01, chain.sample(100, 3), strict=True):
        np.testing.assert_allclose(loaded.step_mode(y, mode), jump.step_mode(y, mode), rtol=1e-12, atol=1e-15)
    with pytest.raises(ParameterError, match="plant alone"):
        ModeDependentLQG(JumpPlant.from_model(model, chain)).parameters()
    # The loop's transport delay maps to the nearest mode.
    assert [jump.mode_for(t) for t in (0, 1, 2, 3, 7)] == [0, 0, 1, 1, 1]


def test_cli_delay_modes_and_a_run_told_each_frames_mode(tmp_path, small_bench_json):
    from click.testing import CliRunner

    from ttlqg.cli import cli

    axis = tt.AxisModel(tt.Atmosphere((0.9,), 0.01), (tt.Vibration(8.0, 0.05, 0.004),), 0.005)
    model = tt.DisturbanceModel((axis, axis), fs=50.0).save(tmp_path / "m.json")
    chain = MarkovDelay.two_modes((1.0, 2.0), 0.2, 0.5, fs=50.0).save(tmp_path / "chain.json")
    run = tmp_path / "run.h5"
    arguments = ["run", "--controller", "markov-lqg", "--model", str(model), "--delay-model", str(chain),
                 "--duration", "1", "--config", small_bench_json, "--offline", "-o", str(run)]  # fmt: skip
    result = CliRunner().invoke(cli, arguments)
    assert result.exit_code == 0, result.output
    assert "the loop tells the LQG each frame's mode" in " ".join(result.output.split())
    found = CliRunner().invoke(cli, ["delay-modes", str(run), "--model", str(model), "-o", str(tmp_path / "c.json")])
    assert found.exit_code == 0, found.output
    estimate = MarkovDelay.load(tmp_path / "c.json")
    assert estimate.fs == 50.0 and estimate.delays[0] == 1.0
    # Each refusal is one error line.
    for bad in (["run", "--controller", "markov-lqg", "--model", str(model), "--duration", "1", "--offline",
                 "--config", small_bench_json],
                ["run", "--controller", "lqg", "--model", str(model), "--delay-model", str(chain), "--duration", "1",
                 "--offline", "--config", small_bench_json],
                ["delay-modes", str(run), "-o", str(run)]):  # fmt: skip
        refused = CliRunner().invoke(cli, bad)
        assert refused.exit_code == 2 and refused.output.startswith("error:") and refused.output.count("\n") == 1


def test_the_loop_reads_each_frames_transport_delay_from_the_write_times():
    from ttlqg.realtime.loop import _transport

    written = np.array([5, 15, 0, 38, 0, 0], dtype=np.int64)  # frame 2 had no command, 4 and 5 not yet
    assert _transport(written, 1, 10) == 1  # command 0 landed at 5, before exposure 1 at 10
    assert _transport(written, 2, 14) == 2  # command 1 lands at 15, after exposure 2 began: it sees command 0
    assert _transport(written, 3, 30) == 2  # frame 2 had none: exposure 3 sees command 1
    assert _transport(written, 4, 40) == 1
    assert _transport(written, 1, 4) == 0  # nothing landed yet


def test_simulate_takes_a_jump_plant_and_the_replay_with_one_mode_is_the_replay():
    from ttlqg.markov_delay import replay_markov_delay

    model = _small_model()
    chain = MarkovDelay.two_modes((1.0, 2.0), 0.3, 0.5)
    plant = JumpPlant.from_model(model, chain)
    jump = ModeDependentLQG(plant)
    direct, modes = simulate_markov_delay(plant, {"jump": jump}, 500, 3)
    via = tt.simulate(plant, {"jump": jump}, 500, 3)
    np.testing.assert_array_equal(via["jump"].residuals, direct["jump"].residuals)
    given = tt.simulate(plant, {"jump": jump}, 500, 4, modes=modes)
    assert not np.array_equal(given["jump"].residuals, direct["jump"].residuals)  # other noise, same modes
    with pytest.raises(ParameterError, match="JumpPlant"):
        tt.simulate(model.to_statespace(1), {"jump": tt.Integrator(0.3, n_inputs=2)}, 10, modes=modes[:10])
    rng = np.random.default_rng(8)
    open_loop = np.cumsum(rng.standard_normal((400, 2)), axis=0) * 1e-3
    for delay in (1.0, 1.4, 2.0):
        integrator = tt.Integrator(0.3, n_inputs=2)
        once = tt.replay(open_loop, {"i": integrator}, delay)["i"].residuals
        jumps, _ = replay_markov_delay(open_loop, {"i": integrator}, MarkovDelay.fixed(delay))
        np.testing.assert_allclose(jumps["i"].residuals, once, rtol=1e-12, atol=1e-15)
    # Two modes: frame k sees the command of its own mode's delay.
    recorded = np.zeros(400, dtype=np.int64)
    recorded[200:] = 1
    runs, used = replay_markov_delay(open_loop, {"i": tt.Integrator(0.3, n_inputs=2)}, chain, recorded)
    assert np.array_equal(used, recorded)
    commands = runs["i"].commands
    np.testing.assert_allclose(runs["i"].residuals[150], open_loop[150] + commands[149], rtol=1e-12)
    np.testing.assert_allclose(runs["i"].residuals[250], open_loop[250] + commands[248], rtol=1e-12)


def test_the_demo_report_paragraph_for_a_delay_that_jumps():
    from dataclasses import replace

    from ttlqg.demo.report import _delay_modes_paragraph
    from ttlqg.demo.result import DemoResult

    chain = MarkovDelay.two_modes((1.0, 2.0), 0.3, 0.5, fs=FS)
    chain = replace(chain, config={**chain.config, "frames_with_mode": 100, "frames_without_mode": 1})
    table = compare_markov_delay(_model(), chain)
    holder = type("Holder", (), {"delay_modes": chain, "delay_modes_comparison": table})()
    summary = DemoResult._delay_modes_summary(holder)
    assert any(row["variance"] is None for row in summary["comparison"]["rows"])  # the unstable fixed designs
    text = _delay_modes_paragraph(summary)
    assert "not mean-square stable" in text and "markov-lqg" in text and "30.00%" in text


def test_tune_for_delay_modes_replays_every_candidate_on_the_same_modes(tmp_path):
    from click.testing import CliRunner

    from ttlqg.cli import cli
    from ttlqg.tuning.delay_modes import DelayModesTuning, tune_for_delay_modes

    model = tt.DisturbanceModel((tt.AxisModel(tt.Atmosphere((0.95,), 0.003), (tt.Vibration(12.0, 0.02, 0.004),),
                                              0.003),) * 2, fs=100.0)  # fmt: skip
    plant = model.to_statespace(0)
    runs = tt.simulate(plant.with_delay(1), {"open": tt.OpenLoop(2)}, 6000, 3)
    data = runs["open"].residuals
    chain = MarkovDelay.two_modes((1.0, 2.0), 0.3, 0.5, fs=100.0)
    tuned = tune_for_delay_modes(data, 100.0, chain, options={"refine": False})
    rms, predicted = tuned.scores["rms"], tuned.scores["predicted"]
    assert tuned.winner in rms and set(rms) <= set(predicted)
    total = {name: sum(v**2 for v in values) for name, values in rms.items()}
    assert total[tuned.winner] == min(total.values())
    again = DelayModesTuning.load(tuned.save(tmp_path / "tuned.json"))
    assert again.winner == tuned.winner and type(again.controller) is type(tuned.controller)
    # The CLI: one of --delay or --delay-model, and the controller file written.
    np.save(tmp_path / "ol.npy", data)
    path = chain.save(tmp_path / "chain.json")
    out = tmp_path / "c.json"
    result = CliRunner().invoke(cli, ["tune", str(tmp_path / "ol.npy"), "--fs", "100", "--delay-model", str(path),
                                      "--no-refine", "-o", str(out)])  # fmt: skip
    assert result.exit_code == 0, result.output
    _, document = tt.load_controller(out)
    assert document["scores"]["rms"]
    refused = CliRunner().invoke(cli, ["tune", str(tmp_path / "ol.npy"), "--fs", "100", "-o", str(out)])
    assert refused.exit_code == 2 and refused.output.startswith("error: give one of --delay or --delay-model")
