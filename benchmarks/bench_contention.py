"""Real time on a shared machine: dropped frames by cause with 0, 1 and 2 CPU-bound processes beside the run.

Run: python benchmarks/bench_contention.py [--seconds 20] [--rates 100,1000] [--repeats 1]
(``make bench`` runs it with 5 s runs).

A lab's workstation runs other work beside the loop. For each frame rate (100 Hz on the
demo's 160 x 160 bench, 1 kHz on a 64 x 64 one) and each load (0, 1 and 2 unpinned
processes spinning at normal priority, started before the run, so the bench is chosen
under that load), one real-time run with ``fit_to_machine`` (the default of ``ttlqg run``
and ``ttlqg demo``): the bench timed where it runs, stepping down until one fits, then
the run. Printed per run: the bench chosen (and every step down), dropped frames in
percent and by cause (startup, bench, loop, host), the budget warning if the bench
process measured itself over budget, whether the run was refused, and the loop's image
ready to command p50/p99 (us). Unpinned and pinned placements
(``pin_cpus``: the loop on the first CPU, the bench on the last) are both run.

Then what the loop cannot beat on 2 cores, each measured the same way: a competitor
pinned to the loop's CPU, and another real-time (``SCHED_FIFO`` 50) process beside the
loop that computes 2 ms of every 5 ms.

Target (issue 42): with one or two unpinned CPU-bound processes, every run drops at most
0.5% of its frames and none is refused. Figures are this machine's in this run: read
them beside the idle rows printed in the same run.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import subprocess
import sys
from collections.abc import Iterator

import numpy as np

import ttlqg as tt
from ttlqg import realtime as rt
from ttlqg.optics import BenchConfig
from ttlqg.optics.budget import BenchTooSlowError

BENCHES = {
    100.0: BenchConfig(pupil_pixels=30, detector_pixels=160),  # what `ttlqg demo` runs
    1000.0: BenchConfig(pupil_pixels=16, detector_pixels=64, frame_rate=1000.0, exposure=5e-4, readout_time=3e-4),
}

_SPIN = "while True: pass"
# A real-time competitor: 2 ms of work in every 5 ms at SCHED_FIFO 50, as another RTC process would be.
_FIFO_BURSTS = """
import os, time
os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
while True:
    end = time.monotonic_ns() + 2_000_000
    while time.monotonic_ns() < end:
        pass
    time.sleep(0.003)
"""


@contextlib.contextmanager
def competitors(count: int, *, cpu: int | None = None, code: str = _SPIN) -> Iterator[None]:
    """``count`` processes running ``code`` (pinned to ``cpu`` if given) for the block's duration."""
    processes = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(count)]
    try:
        if cpu is not None:
            for process in processes:
                os.sched_setaffinity(process.pid, {cpu})
        yield
    finally:
        for process in processes:
            process.kill()
            process.wait()


def one_run(config: BenchConfig, seconds: float, *, pin: bool) -> tuple[str, rt.ExperimentResult | None]:
    """A real-time run fitted to the machine; the bench chosen (in words) and the result (None: refused)."""
    try:
        experiment = rt.Experiment(rt.Sine(0.02, 3.0), seconds, config=config, offline=False, pin_cpus=pin,
                                   fit_to_machine=True)  # fmt: skip
        chosen = experiment.bench_choice
        steps = len(chosen.tried) - 1 if chosen is not None else 0
        bench = f"{experiment.config.detector_pixels}px {experiment.config.fidelity}" + (
            f" ({steps} step{'s' if steps != 1 else ''} down)" if steps else ""
        )
        experiment.prepare()
        return bench, experiment.run(tt.Integrator(0.3))
    except BenchTooSlowError as error:
        return f"refused: {' '.join(str(error).split())[:120]}", None


def row(label: str, bench: str, result: rt.ExperimentResult | None) -> str:
    """One printed line: the bench, drops in percent and by cause, the warning, ready to command."""
    if result is None:
        return f"{label:<44} {bench}"
    n = result.arrays["frame"].size
    causes = " ".join(f"{name} {count}" for name, count in result.drops_by_cause().items())
    a = result.arrays
    kept = result.kept & (a["command_ns"] > 0)
    ready = (a["command_ns"] - a["image_ready_ns"])[kept] / 1e3
    latency = " ".join(f"{v:5.0f}" for v in np.percentile(ready, (50, 99))) if ready.size else "  n/a"
    warned = "budget warning" if (result.metadata.get("realtime") or {}).get("budget_warning") else ""
    ended = "" if result.completed else f" ENDED: {result.reason[:60]}"
    return (
        f"{label:<44} {bench:<26} dropped {100 * result.n_dropped / max(n, 1):5.2f}% ({result.n_dropped:4d}/{n}: "
        f"{causes})  ready->command p50/p99 {latency} us {warned}{ended}"
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0, help="Seconds per run (default 20).")
    parser.add_argument("--rates", default="100,1000", help="Frame rates in Hz, of 100 and 1000.")
    parser.add_argument("--repeats", type=int, default=1, help="Runs per row.")
    parser.add_argument("--no-limits", action="store_true", help="Skip the rows of what the loop cannot beat.")
    args = parser.parse_args(argv)
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else [0]
    print(f"{len(cpus)} CPUs; {args.seconds:g} s a run, {args.repeats} run(s) a row; fit_to_machine, SCHED_FIFO 50")
    for rate in (float(r) for r in args.rates.split(",")):
        config = BENCHES[rate]
        for pin in (False, True):
            for count in (0, 1, 2):
                for repeat in range(args.repeats):
                    label = f"{rate:g} Hz, {count} busy, {'pinned' if pin else 'unpinned'}"
                    with competitors(count):
                        bench, result = one_run(config, args.seconds, pin=pin)
                    print(row(label + (f" #{repeat + 1}" if args.repeats > 1 else ""), bench, result), flush=True)
        if args.no_limits or len(cpus) < 2:
            continue
        with competitors(1, cpu=cpus[0]):
            bench, result = one_run(config, args.seconds, pin=True)
        print(row(f"{rate:g} Hz, 1 busy pinned to the loop's CPU", bench, result), flush=True)
        with competitors(1, code=_FIFO_BURSTS):
            bench, result = one_run(config, args.seconds, pin=False)
        print(row(f"{rate:g} Hz, a FIFO 50 process 2 ms of 5", bench, result), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
