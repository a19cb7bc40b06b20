"""A control law slower than a frame (issue 28): the worker's measured choice, and the slow law in real time.

Run: python benchmarks/bench_asynchronous.py [--seconds 20]   (or `make bench`)

1. **Thread or process.** A loop paced at 100 Hz in this process (sleep to 0.5 ms before
   each frame, then spin) steps ``tt.Asynchronous`` whose law takes 25 ms a step (2.5
   frames), in a thread and in a process, the law's 25 ms spent sleeping (releasing the
   interpreter, as numpy and BLAS do) or computing in pure Python (holding it). Per case:
   the loop's lateness after its wait (p50, p99, max) and its step cost, the same loop with
   no law as the baseline, in the same run. The worker kept as the default is the one whose
   loop stays closest to the baseline in the worst case.
2. **Real time on the simulated bench** (the demo's 160 x 160 bench at 100 Hz, its injected
   disturbance): a model identified from a 20 s open-loop acquisition and the delay from a
   real-time step run; then, on one disturbance realisation, in real time: the LQG every
   3 frames (``Asynchronous.for_model``: designed for 2.5 frames of compute) with its law slowed
   to 25 ms a step, computing in pure Python or sleeping, in a process worker and in a thread
   worker, and the same schedule computed inline before and after; and the process worker
   with a frame of margin (the design for 4 frames a step) (``MultiRateLaw``, no
   slowness), each against its exact prediction (``tt.multirate_variance`` on the model at
   the measured delay) with the prediction's standard error (the run's, from
   ``tt.multirate_standard_error``, and the model's own, from the acquisition's length).
   Drops by cause, and late commands. Targets: no loop-attributed drops; achieved within
   the prediction's standard error (3 sigma).
"""

from __future__ import annotations

import argparse
import logging
import time

import numpy as np

import ttlqg as tt
from ttlqg.multirate import multirate_standard_error, multirate_variance

PERIOD = 0.01


class SlowedLaw:
    """A law that takes ``seconds`` per step: sleeping (``busy=False``) or in a pure-Python loop."""

    def __init__(self, law, seconds: float, *, busy: bool = False):
        self.law, self.seconds, self.busy, self.name = law, seconds, busy, f"{law.name}, slowed"

    n_inputs = property(lambda self: self.law.n_inputs)
    n_measurements = property(lambda self: self.law.n_measurements)

    def reset(self):
        self.law.reset()

    def step(self, y):
        if self.busy:
            end = time.perf_counter() + self.seconds
            count = 0
            while time.perf_counter() < end:
                count += 1
        else:
            time.sleep(self.seconds)
        return self.law.step(y)

    __call__ = step

    def state_space(self):
        return self.law.state_space()


def paced_loop(controller, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """Lateness after each frame's wait and the step's cost (both in ms), at 100 Hz."""
    n = int(seconds / PERIOD)
    rng = np.random.default_rng(0)
    ys = rng.standard_normal((n, 2)) * 1e-3
    late, cost = np.empty(n), np.empty(n)
    if controller is not None:
        controller.reset()
    start = time.perf_counter() + 0.05
    for k in range(n):
        due = start + k * PERIOD
        while time.perf_counter() < due - 0.0005:
            time.sleep(0.0002)
        while time.perf_counter() < due:
            pass
        woke = time.perf_counter()
        late[k] = (woke - due) * 1e3
        if controller is not None:
            controller.step(ys[k])
        cost[k] = (time.perf_counter() - woke) * 1e3
    return late, cost


def worker_choice(seconds: float = 5.0) -> None:
    model = tt.DisturbanceModel((tt.AxisModel(tt.Atmosphere((0.9,), 0.01), (), 0.002),) * 2, fs=100.0)
    rows = [("no law (baseline)", None)]
    for busy in (False, True):
        for worker in ("thread", "process"):
            label = f"{worker}, law {'computing (holds the GIL)' if busy else 'sleeping'}"
            rows.append(
                (
                    label,
                    tt.Asynchronous.for_model(
                        model, 1.0, 0.025, worker=worker, slow_law=lambda law, b=busy: SlowedLaw(law, 0.025, busy=b)
                    ),
                )
            )
    for label, controller in rows:
        if controller is not None and not controller.wait_ready(60.0):
            print(f"   {label}: the worker did not start")
            continue
        late, cost = paced_loop(controller, seconds)
        extra = "" if controller is None else f"; late commands {controller.late}, outstanding {controller.outstanding}"
        print(
            f"   {label:42s} lateness p50/p99/max {np.median(late):.3f}/{np.percentile(late, 99):.3f}/"
            f"{late.max():.3f} ms, step p50/max {1e3 * np.median(cost):.0f}/{1e3 * cost.max():.0f} us{extra}"
        )
        if controller is not None:
            controller.close(wait=True)


def realtime_bench(seconds: float) -> None:
    from ttlqg import realtime as rt
    from ttlqg.demo.settings import injected_disturbance
    from ttlqg.optics import BenchConfig
    from ttlqg.optics.budget import BenchTooSlowError

    config = BenchConfig(pupil_pixels=30, detector_pixels=160)
    fs = config.frame_rate
    injected = injected_disturbance(fs)
    acquisition = rt.Experiment(rt.Stochastic(injected, seed=1), 20.0, config=config, offline=True)
    calibration = acquisition.prepare()
    open_loop = acquisition.run(tt.OpenLoop(2))
    data = open_loop.residuals - open_loop.residuals.mean(axis=0)
    model = tt.identify(data, fs).model
    steps_run = rt.Experiment(rt.NoDisturbance(), 5.0, config=config, calibration=calibration, offline=False,
                              verify_alignment=False)  # fmt: skip
    try:
        delay_run = steps_run.run(rt.StepSequence(steps_run.n_frames, amplitude=0.03, seed=1))
    except BenchTooSlowError as error:
        print(f"   refused: {error}")
        return
    delay = max(1.0, round(rt.estimate_delay(delay_run).frames, 2))
    print(f"   model identified from 20 s of open loop; delay {delay:g} frames (real-time step run)")
    plant = model.to_statespace(delay)
    design = tt.Asynchronous.for_model(model, delay, 0.025, worker="thread")
    inline = tt.MultiRateLaw(design.law, design.frames_per_step, design.latency_frames, name="inline")
    design.close()
    closed = rt.Experiment(rt.Stochastic(injected, seed=2), seconds, config=config, calibration=calibration,
                           offline=False, verify_alignment=False)  # fmt: skip
    settle = int(2.0 * fs)
    runs = [("the same schedule inline (no worker)", inline)]
    for busy in (True, False):
        for worker in ("process", "thread"):
            label = f"law {'computing in Python' if busy else 'sleeping'} 25 ms, {worker} worker"
            slow = tt.Asynchronous(SlowedLaw(design.law, 0.025, busy=busy), design.frames_per_step,
                                   design.latency_frames, worker=worker)  # fmt: skip
            runs.append((label, slow))
    # The same law, with a frame of margin in the design (4 frames a step for 2.5 of compute).
    roomy = tt.Asynchronous.for_model(model, delay, 0.035, slow_law=lambda law: SlowedLaw(law, 0.025, busy=True))
    runs.append(("law computing in Python 25 ms, process worker, designed for 4 frames", roomy))
    runs.append(("the same schedule inline, again", inline))
    for label, controller in runs:
        result = closed.run(controller)  # a real-time run waits for the worker to answer before frame 0
        kept = result.kept[settle:]
        achieved = np.mean(result.residuals[settle:][kept] ** 2, axis=0)
        predicted = multirate_variance(plant, controller)
        stderr = np.hypot(multirate_standard_error(plant, controller, int(kept.sum())),
                          multirate_standard_error(plant, controller, data.shape[0]))  # fmt: skip
        causes = ", ".join(f"{k} {v}" for k, v in result.drops_by_cause().items() if v) or "none"
        late = getattr(controller, "late", 0)
        z = (achieved - predicted) / stderr
        print(f"   {label}: achieved / predicted tip {achieved[0] / predicted[0]:.3f}, tilt "
              f"{achieved[1] / predicted[1]:.3f} ({z[0]:+.1f}, {z[1]:+.1f} standard errors); dropped "
              f"{result.n_dropped}/{result.arrays['frame'].size} ({causes}); late commands {late}")  # fmt: skip
        if isinstance(controller, tt.Asynchronous):
            if controller.compute_seconds:
                compute = 1e3 * np.array(controller.compute_seconds)
                print(f"     the law's step in the worker: p50 {np.median(compute):.1f} ms, max {compute.max():.1f} ms "
                      f"({compute.max() / (1e3 / fs):.2f} frames)")  # fmt: skip
            controller.close(wait=True)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=20.0, help="seconds of each real-time closed-loop run")
    parser.add_argument("--pacing-seconds", type=float, default=5.0, help="seconds of each paced-loop case")
    arguments = parser.parse_args(argv)
    logging.getLogger("ttlqg").setLevel(logging.ERROR)
    print("1. the worker: a loop paced at 100 Hz beside a law of 25 ms a step")
    worker_choice(arguments.pacing_seconds)
    print("2. real time on the simulated bench, 100 Hz: the LQG every 3 frames, its law slowed to 25 ms a step")
    realtime_bench(arguments.seconds)


if __name__ == "__main__":
    main()
