"""Fetch the real telemetry
=========================

Fetch the real telemetry the README and the tests use, from the public repositories it comes from.

Run: python examples/fetch_telemetry.py [--out ../shared/data] [--from DIR]

Two public repositories hold the original files (their licences travel with the data; see
``../shared/data/README.md`` where it is checked out):

* **Keck II on sky**, the down-tip-tilt loop of night n0088, 1 kHz:
  ``aditya-sengupta/tip-tilt-control``, ``telemetry/keck_tt/Centroid_n0088.npy`` (the
  closed-loop residual) and ``telemetry/keck_tt/Commands_n0088.npy`` (the mirror's
  commands), MIT licence. The pseudo-open loop is rebuilt here as ``centroids[1:] +
  commands[:-1]`` (a one-frame delay).
* **The SEAL testbed** (UC Santa Cruz), open-loop tip/tilt at 100 Hz, July 2021:
  ``aditya-sengupta/seallqg`` at commit 095d2b9,
  ``data/data/tt_center_noise_nsteps_10000_delay_0.01_dt_<stamp>.npy`` for the stamps
  13_07_2021_12, 13_07_2021_14 and 14_07_2021_16, MIT licence at that commit.

Each is saved under the name the project uses (``keck_n0088_*.npy``,
``seal_lab_openloop_tt_<stamp>.npy``), written atomically; a file already there is kept.
``--from DIR`` takes the originals from local clones instead (``DIR/tip-tilt-control``
and ``DIR/seallqg``), for a machine without internet access.
"""

from __future__ import annotations

import argparse
import io
import sys
import urllib.request
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ttlqg.outputs import write_series

KECK = "aditya-sengupta/tip-tilt-control"
KECK_CENTROIDS = "6846e70b9415bef66a4465d1bc29a18abb715b4f"
"""The commit each Keck file is read at (one that holds it)."""
KECK_COMMANDS = "673a0b6a390092798375b75dddb1d4499614a8bb"
SEAL = ("aditya-sengupta/seallqg", "095d2b9b32bc64c34f164374ffbf920e234be300")
SEAL_STAMPS = ("13_07_2021_12", "13_07_2021_14", "14_07_2021_16")


def sources() -> dict[str, tuple[str, str, str]]:
    """Each original file by the name it gets here: (repository, revision, path in the repository)."""
    found = {
        "keck_n0088_dtt_centroids_residual.npy": (KECK, KECK_CENTROIDS, "telemetry/keck_tt/Centroid_n0088.npy"),
        "keck_n0088_dtt_commands.npy": (KECK, KECK_COMMANDS, "telemetry/keck_tt/Commands_n0088.npy"),
    }
    for stamp in SEAL_STAMPS:
        path = f"data/data/tt_center_noise_nsteps_10000_delay_0.01_dt_{stamp}.npy"
        found[f"seal_lab_openloop_tt_{stamp}.npy"] = (*SEAL, path)
    return found


def download(repository: str, revision: str, path: str) -> np.ndarray:
    """One ``.npy`` file from GitHub (raw content at ``revision``)."""
    url = f"https://raw.githubusercontent.com/{repository}/{revision}/{path}"
    with urllib.request.urlopen(url, timeout=60) as response:
        return np.load(io.BytesIO(response.read()), allow_pickle=False)


def from_clones(folder: Path) -> Callable[[str, str, str], np.ndarray]:
    """A reader of the originals from local clones under ``folder`` (named as the repositories)."""

    def read(repository: str, revision: str, path: str) -> np.ndarray:
        return np.load(folder / repository.split("/")[1] / path, allow_pickle=False)

    return read


def fetch(out: Path, read: Callable[[str, str, str], np.ndarray]) -> list[Path]:
    """Save every file (and the Keck pseudo-open loop) into ``out``; return the files written.

    Raises
    ------
    ValueError
        An original that is not a two-column series, or Keck files of different lengths.
    """
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, (repository, revision, path) in sources().items():
        target = out / name
        if target.exists():
            continue
        array = read(repository, revision, path)
        if array.ndim != 2 or 2 not in array.shape:
            raise ValueError(f"{repository}/{path}: expected a (N, 2) series, got shape {array.shape}")
        write_series(target, array)
        written.append(target)
    # The pseudo-open loop from the two Keck files as saved (the SEAL runs need no more work).
    centroids = np.load(out / "keck_n0088_dtt_centroids_residual.npy", allow_pickle=False)
    commands = np.load(out / "keck_n0088_dtt_commands.npy", allow_pickle=False)
    if centroids.shape != commands.shape:
        raise ValueError(f"Keck centroids {centroids.shape} and commands {commands.shape} differ in shape")
    target = out / "keck_n0088_pseudo_open_loop.npy"
    if not target.exists():  # the residual plus the command that was on the mirror a frame before
        pseudo = (centroids[1:].astype(np.float64) + commands[:-1].astype(np.float64)).astype(np.float32)
        write_series(target, pseudo)
        written.append(target)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[3])
    parser.add_argument("--out", type=Path, default=Path("../shared/data"), help="Folder for the files.")
    parser.add_argument("--from", dest="clones", type=Path, default=None,
                        help="Folder with local clones of the two repositories, instead of downloading.")  # fmt: skip
    args = parser.parse_args(argv)
    read = download if args.clones is None else from_clones(args.clones)
    try:
        written = fetch(args.out, read)
    except (OSError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    for path in written:
        print(f"written {path}")
    print(f"{len(sources()) + 1} files in {args.out}, {len(written)} of them new")
    return 0


if __name__ == "__main__":
    sys.exit(main())
