"""Close a loop on the simulated bench
===================================

Close a loop on the simulated FAST bench: bring it up, identify, then integrator against LQG.

Run::

    python examples/close_a_loop_on_the_bench.py [--out DIR]

A small bench (64 x 64 detector at 100 Hz) is aligned and calibrated; 30 s of open loop
with an injected atmosphere and vibrations are acquired and identified; then the same
disturbance realisation runs 20 s under a tuned integrator and under the LQG designed
from the identified model. Everything runs offline on the bench's simulated clock, so
the result is the same on any machine (``Experiment(offline=False)`` runs it in real
time). Writes ``closed_loop.png`` (PSDs, measured and predicted) and prints the RMS.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import ttlqg as tt
from ttlqg import optics, plots
from ttlqg.realtime import Experiment, Stochastic

FS = 100.0


def injected() -> tt.DisturbanceModel:
    """An AR(2) atmosphere and one vibration per axis (9 Hz in tip, 14 Hz in tilt), in rad rms."""
    axes = tuple(
        tt.AxisModel(tt.Atmosphere((1.5, -0.56), 0.004), (tt.Vibration(frequency, 0.02, 0.02),), 0.0, name)
        for frequency, name in ((9.0, "tip"), (14.0, "tilt"))
    )
    return tt.DisturbanceModel(axes, FS, units="rad rms")


def main(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    config = optics.BenchConfig(pupil_pixels=24, detector_pixels=64, frame_rate=FS, seed=1)
    setup = optics.bring_up(optics.SimulatedBench(config), config)  # align, then calibrate
    disturbance = injected()

    def run(controller: tt.Controller, seconds: float, seed: int) -> tt.realtime.ExperimentResult:
        experiment = Experiment(Stochastic(disturbance, seed=seed), seconds, config=config,
                                calibration=setup.calibration, verify_alignment=False)  # fmt: skip
        return experiment.run(controller)

    open_loop = run(tt.OpenLoop(2), 30.0, seed=1)
    model = tt.identify(open_loop.residuals - open_loop.residuals.mean(axis=0), FS, units="rad rms").model
    plant = model.to_statespace(delay=1)
    integrator, _ = tt.best_integrator(plant, per_axis=True, gain_margin=2.0)
    controllers = {"open loop": tt.OpenLoop(2), "integrator": integrator, "LQG": tt.LQG(plant)}
    runs = {name: run(controller, 20.0, seed=2) for name, controller in controllers.items()}
    for name, result in runs.items():
        print(f"{name:10s} rms tip {result.rms[0]:.4f}, tilt {result.rms[1]:.4f} rad")
    figure = plots.plot_closed_loop_psds(
        {name: result.residuals for name, result in runs.items()}, FS, plant=plant,
        controllers={name: c for name, c in controllers.items() if name != "open loop"},
        title="closed loop on the simulated bench (offline)",
    )  # fmt: skip
    figure.savefig(out / "closed_loop.png", dpi=100)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("bench_example_output"))
    main(parser.parse_args().out)
