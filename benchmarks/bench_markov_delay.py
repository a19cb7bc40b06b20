"""A delay that jumps (issue 28): fixed-delay LQGs against the jump-aware ones, analytic and simulated.

Run: python benchmarks/bench_markov_delay.py [--frames 30000] [--seeds 16]   (or `make bench`)

1. **Variance table.** For each disturbance model and each delay chain, the residual
   variance (true residual, summed over the axes, ``tt.jump_variance``: the coupled
   Lyapunov equations) of the LQG designed for the shortest mode, the longest, the mean
   delay; the mode-independent LQG (``tt.mode_independent_lqg``: the best design delay and
   design noise); the mode-dependent LQG (``tt.ModeDependentLQG``: the coupled Riccati
   gains, the mode known each frame); and the best integrator on the jumping delay, for
   reference. "unstable" is a design that is not mean-square stable on that chain. Gains
   are ``1 - variance / variance(best fixed design)``. Every variance is printed as a ratio
   to a bound no causal controller can beat, even one told the future modes
   (``MarkovDelayComparison.bound``: the stationary mix of the disturbance's prediction
   errors at each mode's whole delay): where the bound is close to the best fixed design,
   no controller can gain much, and the table shows how close. Targets: the mode-dependent LQG
   never worse than the best fixed design and at least 10% lower where the delay is
   bimodal and a vibration sits above fs/10; the mode-independent one never worse than
   the best fixed design.

   Models: a synthetic one with lines at 140 Hz (tip) and 120 Hz (tilt) at 1 kHz, and the
   models identified (``tt.identify``, defaults) from the first half of the shared Keck
   pseudo-open loop (1 kHz) and of a SEAL run (100 Hz), when ``../shared/data`` is there.
   Chains: 1 or 2 frames with 0.7/0.3 and persistence 0.5 (bimodal); the same without
   persistence; a rare jump (2 frames 2% of the time, persistence 0.9); fractional modes
   1.2/1.7 (a command landing early or late in the exposure), 0.6/0.4, persistence 0.3.
2. **Monte Carlo check.** For the bimodal chain on the synthetic model: ``--seeds``
   independent runs of ``tt.simulate_markov_delay`` (``--frames`` each, the first 1000
   left out), all controllers on the same noise and modes; the mean over runs against the
   analytic value, with the standard error of that mean (from the spread over the
   independent runs). Target: within 2%.
3. **Step cost.** ``ModeDependentLQG.step_mode`` against ``LQG.step`` on the same model,
   in the same run (microseconds per frame, median of blocks).
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

import numpy as np

import ttlqg as tt
from ttlqg.markov_delay import JumpPlant, MarkovDelay, ModeDependentLQG, compare_markov_delay, simulate_markov_delay

DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data"


def synthetic_model(noise: float = 0.002) -> tt.DisturbanceModel:
    tip = tt.AxisModel(tt.Atmosphere((0.95,), 0.003), (tt.Vibration(18.0, 0.02, 0.002),
                       tt.Vibration(140.0, 0.01, 0.0015)), noise, name="tip")  # fmt: skip
    tilt = tt.AxisModel(tt.Atmosphere((1.7, -0.72), 0.004), (tt.Vibration(120.0, 0.015, 0.002),), noise, name="tilt")
    return tt.DisturbanceModel((tip, tilt), fs=1000.0)


def models() -> dict[str, tt.DisturbanceModel]:
    found = {"synthetic 1 kHz, lines 140 and 120 Hz, noise 0.002": synthetic_model(),
             "the same, noise 0.02": synthetic_model(0.02)}  # fmt: skip
    for name, file, fs in (("Keck II 1 kHz (identified)", "keck_n0088_pseudo_open_loop.npy", 1000.0),
                           ("SEAL 100 Hz (identified)", "seal_lab_openloop_tt_13_07_2021_12.npy", 100.0)):  # fmt: skip
        path = DATA / file
        if not path.exists():
            print(f"   ({name}: no {path}, left out)")
            continue
        data = np.asarray(np.load(path), dtype=float)
        data = data[: data.shape[0] // 2] - data[: data.shape[0] // 2].mean(axis=0)
        found[name] = tt.identify(data, fs).model
    return found


CHAINS = {
    "1|2 0.7/0.3 persistent": MarkovDelay.two_modes((1.0, 2.0), 0.3, 0.5),
    "1|2 0.7/0.3 independent": MarkovDelay.two_modes((1.0, 2.0), 0.3, 0.0),
    "1|2 rare (2%, persistence 0.9)": MarkovDelay.two_modes((1.0, 2.0), 0.02, 0.9),
    "1.2|1.7 0.6/0.4": MarkovDelay.two_modes((1.2, 1.7), 0.4, 0.3),
}


def variance_table() -> None:
    worst_dependent, worst_independent = np.inf, np.inf
    bimodal_gains = []
    for model_name, model in models().items():
        lines = [v.frequency for axis in model.axes for v in axis.vibrations]
        high = any(f > model.fs / 10 for f in lines)
        print(f"   {model_name}: {sum(len(a.vibrations) for a in model.axes)} lines "
              f"({'one above' if high else 'none above'} fs/10)")  # fmt: skip
        for chain_name, chain in CHAINS.items():
            started = time.perf_counter()
            table = compare_markov_delay(model, chain)
            seconds = time.perf_counter() - started
            totals = table.analytic.sum(axis=1)
            best_fixed = table.best_fixed
            reference = totals[best_fixed]
            bound = table.bound.sum()
            cells = []
            for name, total, delay, share in zip(table.names, totals, table.design_delays, table.design_noise,
                                                 strict=True):  # fmt: skip
                label = name if name != "mode-independent" else f"mode-indep. (d={delay:.2f}, noise {share:.1e})"
                cells.append(f"{label} " + ("unstable" if not np.isfinite(total) else f"{total / bound:.3f}"))
            print(f"     {chain_name} ({seconds:.1f} s): variance / bound ({bound:.3e}, no causal controller does "
                  "better)")  # fmt: skip
            print("       " + "; ".join(cells))
            dependent = totals[table.names.index("mode-dependent")]
            independent = (totals[table.names.index("mode-independent")]
                           if "mode-independent" in table.names else np.inf)  # fmt: skip
            if np.isfinite(reference):
                dependent_gain, independent_gain = 1 - dependent / reference, 1 - independent / reference
                print(f"       gain over the best fixed design ({table.names[best_fixed]}): mode-dependent "
                      f"{100 * dependent_gain:.1f}%, mode-independent {100 * independent_gain:.1f}%")  # fmt: skip
                worst_dependent = min(worst_dependent, dependent_gain)
                worst_independent = min(worst_independent, independent_gain)
                if high and "rare" not in chain_name:
                    # What any controller could gain at most: down to the bound.
                    bimodal_gains.append((dependent_gain, 1 - bound / reference, f"{model_name}, {chain_name}"))
            else:
                print(
                    "       every fixed design is mean-square unstable on this chain: the jump-aware ones are the "
                    f"only LQGs that hold (mode-dependent {dependent:.3e}, mode-independent {independent:.3e})"
                )
                if high and "rare" not in chain_name:
                    bimodal_gains.append((1.0, 1.0, f"{model_name}, {chain_name}"))
    print(f"   worst gain over the best fixed design: mode-dependent {100 * worst_dependent:.1f}% (target >= 0), "
          f"mode-independent {100 * worst_independent:.1f}% (target >= 0)")  # fmt: skip
    room = [g for g in bimodal_gains if g[1] >= 0.10]
    tight = [g for g in bimodal_gains if g[1] < 0.10]
    if room:
        gain, _, where = min(room)
        print(f"   bimodal chains, a line above fs/10, where the bound leaves >= 10% below the best fixed design: "
              f"smallest mode-dependent gain {100 * gain:.1f}% ({where}; target >= 10%)")  # fmt: skip
    if tight:
        _, most, where = max(tight, key=lambda g: g[1])
        print(f"   elsewhere the best fixed design is already within {100 * most:.1f}% of the bound ({where} at most): "
              "no controller, told the modes or not, can gain 10% there")  # fmt: skip


def monte_carlo(frames: int, seeds: int) -> None:
    model = synthetic_model()
    chain = CHAINS["1|2 0.7/0.3 persistent"]
    plant = JumpPlant.from_model(model, chain)
    dependent = ModeDependentLQG(plant)
    independent = tt.mode_independent_lqg(model, chain)
    controllers = {"mode-dependent": dependent, "mode-independent": independent.controller,
                   "integrator 0.3": tt.Integrator(0.3, n_inputs=2)}  # fmt: skip
    analytic = {name: tt.jump_variance(plant, c, include_noise=False).sum() for name, c in controllers.items()}
    per_run = {name: [] for name in controllers}
    started = time.perf_counter()
    for seed in range(seeds):
        runs, _ = simulate_markov_delay(plant, controllers, frames, seed)
        for name, run in runs.items():
            per_run[name].append(float(np.mean(run.noiseless_residuals[1000:] ** 2, axis=0).sum()))
    print(f"   {seeds} independent runs of {frames} frames ({time.perf_counter() - started:.0f} s)")
    worst = 0.0
    for name, values in per_run.items():
        values = np.array(values)
        ratio = values.mean() / analytic[name]
        stderr = values.std(ddof=1) / np.sqrt(values.size) / analytic[name]
        worst = max(worst, abs(ratio - 1))
        print(f"     {name:18s} simulated / analytic {ratio:.4f} +- {stderr:.4f}")
    print(f"   largest deviation {100 * worst:.2f}% (target <= 2%)")


def step_cost() -> None:
    model = synthetic_model()
    chain = CHAINS["1|2 0.7/0.3 persistent"]
    dependent = ModeDependentLQG.from_model(model, chain)
    lqg = tt.LQG.from_model(model, 1)
    rng = np.random.default_rng(0)
    ys = rng.standard_normal((2000, 2)) * 1e-3
    modes = chain.sample(2000, 1)
    blocks = {"LQG.step": [], "ModeDependentLQG.step_mode": []}
    for _ in range(15):
        started = time.perf_counter_ns()
        for y in ys:
            lqg.step(y)
        blocks["LQG.step"].append((time.perf_counter_ns() - started) / ys.shape[0] / 1e3)
        started = time.perf_counter_ns()
        for y, mode in zip(ys, modes, strict=True):
            dependent.step_mode(y, mode)
        blocks["ModeDependentLQG.step_mode"].append((time.perf_counter_ns() - started) / ys.shape[0] / 1e3)
    states = dependent.plant.n_states
    for name, values in blocks.items():
        print(f"   {name:28s} {np.median(values):.2f} us per frame (median of 15 blocks of 2000; {states} states)")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=30000, help="frames of each Monte Carlo run")
    parser.add_argument("--seeds", type=int, default=16, help="independent Monte Carlo runs")
    arguments = parser.parse_args(argv)
    logging.getLogger("ttlqg").setLevel(logging.ERROR)
    print("1. residual variance on a jumping delay (analytic, summed over axes, units^2)")
    variance_table()
    print("2. Monte Carlo against the analytic variance (bimodal persistent chain, synthetic model)")
    monte_carlo(arguments.frames, arguments.seeds)
    print("3. step cost")
    step_cost()


if __name__ == "__main__":
    main()
