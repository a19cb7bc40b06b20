"""How fast the ``ttlqg`` command answers ``--help`` and an argument error, against ``python -c pass``.

Run: python benchmarks/bench_cli_start.py   (or `make bench`)

Each is a fresh process (what a user waits for), best of seven, timed in the same run
as the bare interpreter's start, so the ratio is what to read. Aim: both under 0.5 s
on a 2-core machine (the package and the CLI import the numerical stack only where a
command uses it).
"""

from __future__ import annotations

import subprocess
import sys
import time

TARGET_SECONDS = 0.5
COMMANDS = {
    "python -c pass": [sys.executable, "-c", "pass"],
    "ttlqg --help": [sys.executable, "-m", "ttlqg.cli", "--help"],
    "ttlqg replay (bad --delay)": [sys.executable, "-m", "ttlqg.cli", "replay", "x.npy", "--fs", "100", "--delay", "x"],
    "python -c 'import ttlqg'": [sys.executable, "-c", "import ttlqg"],
}


def best_of(command: list[str], repeats: int = 7) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run(command, capture_output=True, check=False)
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    timings = {name: best_of(command) for name, command in COMMANDS.items()}
    bare = timings["python -c pass"]
    for name, seconds in timings.items():
        print(f"{name:30s} {seconds * 1e3:7.0f} ms  ({seconds / bare:5.1f} x python -c pass)")
    worst = max(timings["ttlqg --help"], timings["ttlqg replay (bad --delay)"])
    print(f"{'meets' if worst < TARGET_SECONDS else 'MISSES'} the aim of {TARGET_SECONDS:.1f} s")


if __name__ == "__main__":
    main()
