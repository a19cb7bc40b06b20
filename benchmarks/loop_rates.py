"""The loop's rate ladder: 0.5 to 16 kHz, on the simulated bench and behind an external camera driver.

Run: python benchmarks/loop_rates.py [--seconds 10] [--rates 500,1000,2000,4000,8000,16000]
[--paths compiled,python] [--busy 0,1,2] (``make bench`` runs it with 3 s runs, idle).

For each rate and each loop path (the compiled one, :mod:`ttlqg.realtime.compiled`, and the
Python reference as the baseline measured in the same run), two real-time runs of an
integrator at ``SCHED_FIFO`` 50 (where permitted), unpinned, on an otherwise idle machine
(or with ``--busy`` CPU-bound processes at normal priority beside it):

* **bench**: the 32 x 32 quadratic simulated bench in its own process (exposure 0.8 of the
  frame, read-out 0.05, a mirror lag of a tenth of the frame), its frame one compiled call
  (:mod:`ttlqg.optics.frame_kernel`; ``benchmarks/bench_fast.py`` times it against its
  numpy path), judged by its own paced cost before frame 0: a bench that cannot keep up is
  printed as refused, with why;
* **driver**: no bench at all. A free-running camera driver in its own process, at the
  same priority, publishes a fixed 32 x 32 image through the shared-memory layout at each
  read-out time (the path a lab's own camera takes), so the row measures the loop and the
  layout alone; the disturbance goes on the driver's channel from a writer process. The
  driver stands for a camera's hardware clock: compiled, and spinning the last 60% of each
  period, so that its own wake-ups do not make the camera late.

Printed per run: dropped frames (percent, and by cause), image ready to command written
(p50, p99, p99.9, us); per path, the highest rate sustained (at most 0.1% of the frames
dropped, issue 44's criterion); and whether the compiled loop meets issue 44's targets
(4 kHz: at most 0.1% dropped, p99 at most 30 us; 1 kHz: p99 at most 20 us). pyRTC
publishes 281-349 us p99 hard real time and 560 us soft at 1 kHz, sensor to corrector.
Figures are this machine's in this run.
"""

from __future__ import annotations

import argparse
import multiprocessing
import sys
import time
import uuid

import numba
import numpy as np

import ttlqg as tt
from ttlqg import realtime as rt
from ttlqg._native import compiler_barrier, monotonic_ns
from ttlqg.optics import BenchConfig, SharedMemoryOptics, SimulatedBench, bring_up
from ttlqg.optics.budget import BenchTooSlowError
from ttlqg.optics.shared_layout import DriverState, Word
from ttlqg.realtime._kernels import _wait_until

try:
    from benchmarks.bench_contention import competitors
except ImportError:  # run as a script from benchmarks/
    from bench_contention import competitors

SUSTAINED = 0.001
"""Largest dropped fraction at which a rate counts as sustained."""


def bench_at(rate: float) -> BenchConfig:
    """The ladder's bench at ``rate`` Hz: 32 x 32 quadratic, exposure 0.8 and read-out 0.05 of the frame."""
    period = 1.0 / rate
    return BenchConfig(pupil_pixels=16, detector_pixels=32, fidelity="quadratic", frame_rate=rate,
                       exposure=0.8 * period, readout_time=0.05 * period, dm_time_constant=0.1 * period,
                       source_flux=1e10)  # fmt: skip


def _driver_main(name: str, image: np.ndarray, config_dict: dict, ready: object) -> None:
    """A free-running camera driver that publishes ``image`` each period through the layout (module docstring).

    It stands for a camera's hardware clock: compiled (numba), at ``SCHED_FIFO`` 50, and
    spinning the last 60% of each period (at least ``spin_margin_ns``) so that a sleep's
    late wake-up on a VM (90-100 us at its p99.9) does not make the camera late: the row
    measures the loop, not a Python camera.
    """
    from multiprocessing import shared_memory

    from ttlqg._deadline import spin_margin_ns
    from ttlqg._lifetime import die_with_parent
    from ttlqg._priority import request_realtime
    from ttlqg.optics.shared_layout import HEADER_WORDS, LAYOUT_VERSION, MAGIC, layout

    die_with_parent()
    config = BenchConfig.from_dict(config_dict)
    ny, nx = image.shape
    _, frame_at, size = layout(ny, nx, len(config.modes), 4)
    block = shared_memory.SharedMemory(name=name, create=True, size=size)
    header = np.ndarray((HEADER_WORDS,), dtype="<i8", buffer=block.buf)
    frame = np.ndarray((ny * nx,), dtype="<f4", buffer=block.buf, offset=frame_at)
    header[:] = 0
    header[Word.NY], header[Word.NX], header[Word.N_MODES], header[Word.N_CHANNELS] = ny, nx, len(config.modes), 4
    header[Word.FRAME_COUNTER] = -1
    header[Word.VERSION] = LAYOUT_VERSION
    header[Word.MAGIC] = MAGIC
    period = round(1e9 / config.frame_rate)
    readout = round(1e9 * (config.exposure + config.readout_time))
    margin = max(spin_margin_ns(period), round(0.6 * period))
    flat = np.ascontiguousarray(image, dtype=np.float32).reshape(-1)
    _publish(header, frame, flat, 0, period, readout, margin, 0, 0)  # compiled (or loaded) before READY
    request_realtime(50)
    start = time.monotonic_ns() + 10 * period
    header[Word.STATE] = DriverState.READY
    ready.set()
    k = 0
    try:
        while k >= 0:  # back to Python every 20 ms (a heartbeat), until the stop request
            k = _publish(header, frame, flat, start, period, readout, margin, k, time.monotonic_ns() + 20_000_000)
            header[Word.HEARTBEAT] = time.monotonic_ns()
    finally:
        del header, frame
        block.close()
        block.unlink()


_STOP, _SEQUENCE, _COUNTER, _STARTED = int(Word.STOP), int(Word.FRAME_SEQUENCE), int(Word.FRAME_COUNTER), \
    int(Word.EXPOSURE_START)  # fmt: skip
_READY, _STATE, _RUNNING = int(Word.FRAME_READY), int(Word.STATE), int(DriverState.RUNNING)


@numba.njit(cache=True)
def _publish(header, frame, image, start, period, readout, margin, k, until):  # pragma: no cover - compiled
    """The driver's compiled frame loop: frame ``k`` on, until the stop word (returns -1) or ``until`` (returns k)."""
    while header[_STOP] == 0:
        if monotonic_ns() > until:
            return k
        exposure = start + k * period
        _wait_until(exposure + readout, False, margin)
        header[_SEQUENCE] += 1
        compiler_barrier()
        for i in range(image.size):
            frame[i] = image[i]
        header[_COUNTER], header[_STARTED] = k, exposure
        header[_READY] = monotonic_ns()
        compiler_barrier()
        header[_SEQUENCE] += 1
        header[_STATE] = _RUNNING
        k += 1
        now = monotonic_ns()
        if now > start + k * period + readout:  # a late camera skips to its next frame
            k = (now - start) // period + 1
    return -1


def run_bench(rate: float, seconds: float, loop_path: str = "auto") -> rt.ExperimentResult | str:
    """One run on the simulated bench at ``rate``; the result, or why the bench was refused."""
    config = bench_at(rate)
    calibration = rt.Experiment(rt.NoDisturbance(), 0.1, config=config).prepare()
    experiment = rt.Experiment(rt.Sine(0.02, 3.0), seconds, config=config, calibration=calibration, offline=False,
                               verify_alignment=False, loop_path=loop_path)  # fmt: skip
    try:
        return experiment.run(tt.Integrator(0.3))
    except BenchTooSlowError as error:
        return "refused: " + " ".join(str(error).split())[:110]


def run_driver(rate: float, seconds: float, loop_path: str = "auto") -> rt.ExperimentResult | str:
    """One run behind the external driver at ``rate``; the result, or why it did not run."""
    config = bench_at(rate)
    bench = SimulatedBench(config)
    calibration = bring_up(bench, config, through="calibrate").calibration
    bench.set_dm("flat", calibration.best_flat)
    image = bench.get_frame().image.astype(np.float32)
    name = f"ttlqg_rates_{uuid.uuid4().hex[:8]}"
    context = multiprocessing.get_context("spawn")
    ready = context.Event()
    driver = context.Process(target=_driver_main, args=(name, image, config.to_dict(), ready), daemon=True)
    driver.start()
    try:
        if not ready.wait(60.0):
            return "the driver did not start"
        optics = SharedMemoryOptics(name, config.modes, config.max_command, timeout=5.0)
        experiment = rt.Experiment(rt.Sine(0.02, 3.0), seconds, config=config, optics=optics,
                                   calibration=calibration, offline=False, verify_alignment=False,
                                   loop_path=loop_path)  # fmt: skip
        result = experiment.run(tt.Integrator(0.3))
        optics.header[Word.STOP] = 1  # the driver's stop request
        optics.close()
        return result
    finally:
        driver.join(timeout=5.0)
        if driver.is_alive():
            driver.terminate()


def row(label: str, result: rt.ExperimentResult | str) -> tuple[str, float | None, float | None]:
    """A printed line, the dropped fraction and the ready -> command p99 in us (None: the run did not happen)."""
    if isinstance(result, str):
        return f"{label:<24} {result}", None, None
    a = result.arrays
    n = a["frame"].size
    fraction = result.n_dropped / max(n, 1)
    kept = result.kept & (a["command_ns"] > 0)
    ready = (a["command_ns"] - a["image_ready_ns"])[kept] / 1e3
    percentiles = np.percentile(ready, (50, 99, 99.9)) if ready.size else None
    latency = "n/a" if percentiles is None else " ".join(f"{v:6.1f}" for v in percentiles)
    causes = " ".join(f"{k} {v}" for k, v in result.drops_by_cause().items())
    ended = "" if result.completed else f"  ENDED: {result.reason[:60]}"
    said = result.metadata["realtime"].get("priority", {})
    demoted = [who for who in ("loop", "bench") if said.get(f"{who}_demoted")]
    if demoted:  # the runaway guard put it back to normal scheduling: it ran without a sleep for 0.2 s
        ended += f"  (the runaway guard demoted the {' and the '.join(demoted)})"
    return (
        f"{label:<24} dropped {100 * fraction:6.3f}% ({result.n_dropped:5d}/{n:6d}: {causes})  "
        f"ready->command p50/p99/p99.9 {latency} us{ended}",
        fraction if result.completed else None,
        None if percentiles is None else float(percentiles[1]),
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="Seconds per run (default 10).")
    parser.add_argument("--rates", default="500,1000,2000,4000,8000,16000", help="Frame rates in Hz.")
    parser.add_argument("--busy", default="0",
                        help="CPU-bound processes beside each run, a list (bench_contention.competitors); default 0.")
    parser.add_argument("--paths", default="compiled,python",
                        help="Loop paths (Experiment(loop_path=...)); default both, Python's the baseline.")
    args = parser.parse_args(argv)
    rates = [float(r) for r in args.rates.split(",")]
    paths = args.paths.split(",")
    loads = [int(n) for n in args.busy.split(",")]
    sustained: dict[tuple[str, str], float | None] = {}
    figures: dict[tuple[str, str, float], tuple[float | None, float | None]] = {}
    for busy in loads:
        beside = "" if busy == 0 else f" +{busy} busy"
        for rate in rates:
            for where, runner in (("bench", run_bench), ("driver", run_driver)):
                for path in paths:
                    with competitors(busy):
                        result = runner(rate, args.seconds, path)
                    line, fraction, p99 = row(f"{rate / 1000:g} kHz {where} {path}{beside}", result)
                    print(line, flush=True)
                    key = (where + beside, path)
                    figures[(*key, rate)] = (fraction, p99)
                    sustained.setdefault(key, None)
                    if fraction is not None and fraction <= SUSTAINED:
                        sustained[key] = max(sustained[key] or 0.0, rate)
    for (where, path), rate in sustained.items():
        shown = "none" if rate is None else f"{rate / 1000:g} kHz"
        print(f"highest rate sustained ({where}, {path} loop, <= {100 * SUSTAINED:g}% dropped): {shown}")
    # Issue 44's targets on this machine (idle): 4 kHz <= 0.1% dropped with p99 <= 30 us, 1 kHz p99 <= 20 us.
    for where in ("bench", "driver"):
        for rate, most_dropped, most_p99 in ((4000.0, SUSTAINED, 30.0), (1000.0, None, 20.0)):
            fraction, p99 = figures.get((where, "compiled", rate), (None, None))
            if p99 is None:
                continue
            met = p99 <= most_p99 and (most_dropped is None or (fraction is not None and fraction <= most_dropped))
            print(f"{rate / 1000:g} kHz {where}, compiled loop: p99 {p99:.1f} us"
                  + ("" if fraction is None else f", {100 * fraction:.3f}% dropped")
                  + f" -> {'meets' if met else 'misses'} the target")  # fmt: skip


if __name__ == "__main__":
    main(sys.argv[1:])
