"""Run every benchmark: `make bench` (or python benchmarks/run_all.py from the repository root)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks import (
    bench_asynchronous,
    bench_cli_start,
    bench_contention,
    bench_continuous,
    bench_crowded,
    bench_dare,
    bench_fast,
    bench_floor_shipped,
    bench_identify,
    bench_lqg_step,
    bench_markov_delay,
    bench_predictive_step,
    bench_pyrtc,
    bench_realtime,
    bench_self_tuning,
    bench_self_tuning_floor,
    bench_sweep,
    loop_rates,
)

if __name__ == "__main__":
    print("== ttlqg command start-up ==")
    bench_cli_start.main()
    print("\n== LQG.step: fused product vs naive numpy ==")
    bench_lqg_step.main()
    print("\n== Predictive.step: 2 axes x 32 and 256 taps ==")
    bench_predictive_step.main()
    print("\n== solve_dare per method ==")
    bench_dare.main()
    print("\n== identification ==")
    bench_identify.main()
    print("\n== crowded short records: every controller against the honest floor (issue 26) ==")
    bench_crowded.main([])
    print("\n== the shared telemetry against the honest floor and the old one (issue 26) ==")
    bench_floor_shipped.main()
    print("\n== the continuous-time model: rate transfer, frame timing, the timed step (issue 27) ==")
    bench_continuous.main([])
    print("\n== a delay that jumps: fixed-delay and jump-aware LQGs, against the bound (issue 28) ==")
    bench_markov_delay.main([])
    print("\n== a control law slower than a frame: the worker, and the slow law in real time (issue 28) ==")
    bench_asynchronous.main([])
    print("\n== ttlqg sweep on Dask ==")
    bench_sweep.main()
    print("\n== self-tuning from closed loop ==")
    bench_self_tuning.main()
    print()
    bench_self_tuning_floor.main([])
    print("\n== FAST measurement and bench ==")
    bench_fast.main()
    print("\n== ttlqg inside pyRTC: its synthetic loop, per-frame and loop-step costs (issue 30) ==")
    bench_pyrtc.main([])
    print("\n== real time on the shared simulated bench (short runs; see bench_realtime.py --help) ==")
    bench_realtime.main()
    print("\n== real time on a shared machine: 0, 1 and 2 CPU-bound processes beside the run (issue 42) ==")
    bench_contention.main(["--seconds", "5"])
    print("\n== the loop's rate ladder, 0.5-16 kHz, on the bench and behind an external driver (issue 44) ==")
    loop_rates.main(["--seconds", "3"])
