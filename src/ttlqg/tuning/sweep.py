"""Many nights at once: a grid of replays over telemetry files, delays and identification options, on Dask.

Each **cell** of the grid is one file x one loop delay x one set of identification
options; it runs :func:`ttlqg.tuning.evaluation.replay_experiment` (identify and tune on the
first half, replay open loop, integrator and LQG on the second, against the held-out
prediction floor) and gives one row per axis and controller. A cell that fails is a
row with its error, and the sweep goes on.

The cells run on a ``dask.distributed`` cluster: a :class:`~distributed.LocalCluster` of
processes with one thread each, sized to the machine, by default, or an existing
scheduler (``scheduler="tcp://host:port"``). Each finished cell is written at once, by
the driver alone, as ``cells/<key>.json`` in the output folder (atomically: see
:mod:`ttlqg.outputs`); a sweep started again with the same output skips the cells
already there, so a killed sweep loses at most the cells that were running (and clears
the temporary a kill mid-write left in ``cells/``). At the end
the rows of every cell of the grid, in the grid's order, make one tidy table,
``sweep.parquet`` and ``sweep.csv``, and a self-contained HTML summary
(:mod:`ttlqg.tuning.sweep_report`).

A cell's key hashes what determines its result: the file's resolved path, size and
modification time, the delay, the options and the sampling frequency. Dask and pandas
are the optional ``sweep`` extra.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .. import _validation as check
from .._version import __version__
from ..controller_file import controller_kinds
from ..errors import ParameterError
from ..identification import IdentifyOptions
from ..outputs import atomic_path, remove_orphaned_temporaries, write_text
from ..persistence import Document
from ..telemetry.readers import read_telemetry_and_rate, resolve_rate
from .evaluation import replay_experiment
from .sweep_report import write_sweep_report

__all__ = ["SweepCell", "SweepResult", "plan_sweep", "run_cell", "run_sweep", "expand_paths", "SWEEP_FILES"]

SWEEP_FILES = ("sweep.parquet", "sweep.csv", "summary.html", "cells/")
"""What a sweep writes in its output folder: the table twice, the summary, and one file per cell in ``cells/``."""

TABLE_COLUMNS = (
    "file",
    "axis",
    "delay",
    "controller",
    "n_vibrations",
    "ar_order",
    "refine",
    "rms",
    "ratio_to_integrator",
    "ratio_to_floor",
    "floor",
    "lqg_worse_than_integrator",
    "model_vibrations",
    "model_ar_order",
    "model_adequacy",
    "decoupling_angle_degrees",
    "fs",
    "n_train",
    "n_test",
    "cell_seconds",
    "software_version",
    "warnings",
    "error",
    "cell",
)
"""The table's columns, one row per file x axis x delay x controller x options."""


@dataclass(frozen=True)
class SweepCell:
    """One replay of the grid.

    Attributes
    ----------
    path : str
        Telemetry file (any format :func:`ttlqg.read_telemetry_and_rate` reads).
    delay : int
        Loop delay in frames.
    options : dict
        Identification options (:class:`~ttlqg.identification.IdentifyOptions` fields):
        ``n_vibrations``, ``ar_order``, ``refine`` always, any other where it differs
        from its default.
    fs : float or None
        Sampling frequency in Hz; None for files that carry their own (AOT).
    key : str
        Hash of what determines the result (module docstring).
    """

    path: str
    delay: int
    options: dict[str, Any] = field(default_factory=dict)
    fs: float | None = None
    key: str = ""


@dataclass(frozen=True)
class SweepResult(Document):
    """What a sweep wrote and did.

    Attributes
    ----------
    table : pandas.DataFrame
        Every row of every cell of the grid (:data:`TABLE_COLUMNS`).
    folder : Path
        The output folder.
    computed, skipped, failed : int
        Cells run now, found already finished, and recorded with an error.
    seconds : float
        Wall time of the sweep.
    workers : int
        Dask workers that ran it.
    """

    SCHEMA = "ttlqg.sweep"
    WHAT = "sweep result"

    table: Any
    folder: Path
    computed: int
    skipped: int
    failed: int
    seconds: float
    workers: int

    def to_dict(self) -> dict[str, Any]:
        """Header, the table column by column, and the counts (the table is also ``sweep.parquet``)."""
        # Missing values (no error, a ratio not computed) as JSON null, not NaN.
        table = {name: [None if _missing(v) else v for v in self.table[name].tolist()] for name in self.table.columns}
        return {**self.header(), "columns": list(self.table.columns), "table": table, "folder": str(self.folder),
                "computed": self.computed, "skipped": self.skipped, "failed": self.failed,
                "seconds": self.seconds, "workers": self.workers}  # fmt: skip

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SweepResult:
        """Build from :meth:`to_dict` output (or a file's; needs pandas)."""
        import pandas as pd

        cls.check(data)
        table = pd.DataFrame({name: list(data["table"][name]) for name in data["columns"]}, columns=data["columns"])
        return cls(table, Path(data["folder"]), int(data["computed"]), int(data["skipped"]), int(data["failed"]),
                   float(data["seconds"]), int(data["workers"]))  # fmt: skip

    @property
    def files(self) -> dict[str, Path]:
        """The files written: table (Parquet, CSV) and summary (HTML)."""
        return {name: self.folder / name for name in SWEEP_FILES if not name.endswith("/")}


def _missing(value: Any) -> bool:
    return value is None or (isinstance(value, float) and value != value)


def expand_paths(patterns: Iterable[str]) -> list[tuple[str, float | None]]:
    """Files named or matched by glob patterns, each once, in order, with the rate a pattern gives them.

    ``PATTERN@HZ`` gives the files it matches their sampling frequency (files of
    different rates in one sweep: ``keck*.npy@1000 seal*.npy@100``); a pattern matching
    nothing is an error.

    Parameters
    ----------
    patterns : iterable of str
        File names or glob patterns, each optionally ``@HZ``.
    """
    found: list[tuple[str, float | None]] = []
    seen: set[str] = set()
    for pattern in patterns:
        rate: float | None = None
        head, at, tail = pattern.rpartition("@")
        if at and not Path(pattern).exists():
            try:
                rate = float(tail)
            except ValueError:
                raise ParameterError(f"{pattern!r}: the rate after '@' must be a number in Hz") from None
            pattern = head
        matches = [pattern] if Path(pattern).is_file() else sorted(glob.glob(pattern, recursive=True))
        matches = [m for m in matches if Path(m).is_file()]
        if not matches:
            raise ParameterError(f"no telemetry file matches {pattern!r}")
        for match in matches:
            if match not in seen:
                seen.add(match)
                found.append((match, rate))
    return found


def plan_sweep(
    paths: Sequence[str | tuple[str, float | None]],
    delays: Sequence[int],
    options: Sequence[dict[str, Any] | IdentifyOptions] = ({},),
    *,
    fs: float | None = None,
) -> list[SweepCell]:
    """The grid of cells: every file x delay x option set, each with its key.

    Parameters
    ----------
    paths : sequence of str or (str, float or None)
        Telemetry files, each with its sampling frequency if it has its own (see
        :func:`expand_paths` for globs and ``@HZ``).
    delays : sequence of int
        Loop delays in frames.
    options : sequence of dict or IdentifyOptions, optional
        Identification option sets (any fields of
        :class:`~ttlqg.identification.IdentifyOptions`, checked here); the defaults of
        :func:`ttlqg.identify` when empty.
    fs : float, optional
        Sampling frequency for files given none and carrying none.

    Returns
    -------
    list of SweepCell
    """
    if not paths:
        raise ParameterError("paths must name at least one telemetry file")
    if not delays:
        raise ParameterError("delays must hold at least one delay")
    known = set(IdentifyOptions().kwargs())
    cells = []
    for entry in paths:
        path, rate = (entry, None) if isinstance(entry, str | os.PathLike) else entry
        if rate is not None and fs is not None and not np.isclose(float(rate), float(fs)):
            raise ParameterError(f"{path}: its @{float(rate):g} contradicts fs={float(fs):g} Hz; give the rate once")
        rate = fs if rate is None else check.positive(rate, "fs")
        resolved = Path(path).resolve()
        try:
            stat = resolved.stat()
        except OSError as error:
            raise ParameterError(f"telemetry file {path}: {error.strerror or error}") from error
        for delay in delays:
            d = check.frame_count(delay, "delays", minimum=1)
            for given in options:
                if isinstance(given, IdentifyOptions):
                    given = given.kwargs()
                unknown = sorted(set(given) - known)
                if unknown:
                    raise ParameterError(f"options has unknown key(s) {unknown}; known: {sorted(known)}")
                option = _canonical(given)
                IdentifyOptions(**option)  # a bad option is refused now, not in every cell
                identity = {
                    "path": str(resolved),
                    "size": stat.st_size,
                    "mtime_ns": stat.st_mtime_ns,
                    "delay": d,
                    "options": option,
                    "fs": rate,
                }
                key = hashlib.sha256(json.dumps(identity, sort_keys=True, default=str).encode()).hexdigest()[:20]
                cells.append(SweepCell(str(resolved), d, dict(option), rate, key))
    keys = [cell.key for cell in cells]
    if len(set(keys)) != len(keys):
        raise ParameterError("the grid names the same cell twice (a file, delay or option set repeated)")
    return cells


def _canonical(options: dict[str, Any]) -> dict[str, Any]:
    """The options with identify's defaults filled in and counts as integers: one key per configuration."""

    def count(value: Any) -> Any:
        return int(value) if isinstance(value, str) and value.isdigit() else value

    defaults = IdentifyOptions().kwargs()
    canonical = {
        "n_vibrations": count(options.get("n_vibrations", defaults["n_vibrations"])),
        "ar_order": count(options.get("ar_order", defaults["ar_order"])),
        "refine": bool(options.get("refine", defaults["refine"])),
    }
    # Any other option only where it differs from the default, so a cell's key (and a
    # resumed sweep's) does not change with options nobody set.
    others = {name: value for name, value in options.items() if name not in canonical}
    return canonical | {name: value for name, value in others.items() if value != defaults[name]}


def run_cell(cell: SweepCell) -> list[dict[str, Any]]:
    """Replay one cell; its rows (:data:`TABLE_COLUMNS`). Never raises: a failure is a row with its error.

    Runs with one BLAS thread (a Dask worker has one core; more threads would only
    compete with the other workers).

    Parameters
    ----------
    cell : SweepCell
        The cell.
    """
    from threadpoolctl import threadpool_limits

    start = time.perf_counter()
    base = {
        "file": Path(cell.path).name,
        "delay": cell.delay,
        "n_vibrations": str(cell.options.get("n_vibrations", 10)),
        "ar_order": str(cell.options.get("ar_order", 2)),
        "refine": bool(cell.options.get("refine", True)),
        "software_version": __version__,
        "cell": cell.key,
    }
    try:
        with threadpool_limits(1):
            rows = _replay_rows(cell, base)
    except Exception as error:  # recorded, never raised: one bad night must not stop a season
        message = " ".join(f"{type(error).__name__}: {error}".split())
        rows = [{**base, "axis": None, "controller": None, "error": message}]
    seconds = time.perf_counter() - start
    return [_complete({**row, "cell_seconds": seconds}) for row in rows]


def _replay_rows(cell: SweepCell, base: dict[str, Any]) -> list[dict[str, Any]]:
    data, own = read_telemetry_and_rate(cell.path)
    fs = resolve_rate(base["file"], cell.fs, own)
    replayed = replay_experiment(data, fs, cell.delay, options=IdentifyOptions(**cell.options))
    model = replayed.model
    integrator = replayed.rms["integrator"]
    worse = set(replayed.lqg_worse_than_integrator)
    rows = []
    for index, name in enumerate(replayed.axis_names):
        axis = model.axes[index]
        adequacy = axis.fit.adequacy if axis.fit is not None else {}
        for controller in controller_kinds(replayed=True):
            rms = float(replayed.rms[controller][index])
            rows.append(
                {
                    **base,
                    "axis": name,
                    "controller": controller,
                    "rms": rms,
                    "ratio_to_integrator": rms / integrator[index] if integrator[index] > 0 else float("nan"),
                    "ratio_to_floor": float(replayed.ratio_to_floor[controller][index]),
                    "floor": float(replayed.floor[index]),
                    "lqg_worse_than_integrator": name in worse,
                    "model_vibrations": len(axis.vibrations),
                    "model_ar_order": 0 if axis.atmosphere is None else len(axis.atmosphere.coefficients),
                    "model_adequacy": max(adequacy.values()) if adequacy else float("nan"),
                    "decoupling_angle_degrees": model.config.get("decoupling_angle_degrees", 0.0),
                    "fs": fs,
                    "n_train": replayed.config.n_train,
                    "n_test": replayed.config.n_test,
                    "warnings": " | ".join(replayed.warnings),
                    "error": None,
                }
            )
    return rows


def _complete(row: dict[str, Any]) -> dict[str, Any]:
    return {column: row.get(column) for column in TABLE_COLUMNS}


def run_sweep(
    cells: Sequence[SweepCell],
    output: str | Path,
    *,
    scheduler: str | None = None,
    n_workers: int | None = None,
    progress: Callable[[int, int, SweepCell, list[dict[str, Any]]], None] | None = None,
    report: bool = True,
) -> SweepResult:
    """Run a grid of cells on Dask, resumably, and write its table and summary (module docstring).

    Parameters
    ----------
    cells : sequence of SweepCell
        From :func:`plan_sweep`.
    output : str or Path
        Output folder (created); cells already in its ``cells/`` are skipped.
    scheduler : str, optional
        Address of a running ``dask.distributed`` scheduler (``tcp://host:port``);
        default: a local cluster of processes, one thread each.
    n_workers : int, optional
        Workers of the local cluster; default one per CPU, at most one per cell.
    progress : callable, optional
        Called after each cell as ``progress(done, total, cell, rows)``.
    report : bool, optional
        Write the HTML summary (default True).

    Returns
    -------
    SweepResult

    See Also
    --------
    plan_sweep : the grid of cells.
    ttlqg.replay_experiment : what each cell runs.

    Examples
    --------
    >>> import pathlib, tempfile
    >>> import numpy as np
    >>> from ttlqg.tuning.sweep import plan_sweep, run_sweep
    >>> tmp = pathlib.Path(tempfile.mkdtemp())
    >>> rng = np.random.default_rng(0)
    >>> night = np.cumsum(rng.standard_normal((4096, 2)), axis=0) * 0.01 + rng.standard_normal((4096, 2))
    >>> np.save(tmp / "night.npy", night)
    >>> cells = plan_sweep([str(tmp / "night.npy")], [1, 2], [{"n_vibrations": 0, "refine": False}], fs=100.0)
    >>> result = run_sweep(cells, tmp / "sweep", n_workers=1, report=False)
    >>> result.computed, sorted(set(result.table["controller"]))
    (2, ['integrator', 'lqg', 'openloop', 'predictive'])
    """
    if scheduler is not None:
        _check_scheduler_answers(scheduler)  # a wrong address is refused now, not after 30 s of retries
    try:
        import pandas as pd
        from distributed import Client, LocalCluster, as_completed
    except ImportError as error:
        raise ImportError("ttlqg sweep needs Dask and pandas: pip install 'ttlqg[sweep]'") from error
    if not cells:
        raise ParameterError("cells must hold at least one cell (plan_sweep)")
    folder = Path(output)
    store = folder / "cells"
    store.mkdir(parents=True, exist_ok=True)
    remove_orphaned_temporaries(store)  # a sweep killed while it wrote a cell (module docstring)
    start = time.perf_counter()
    pending = [cell for cell in cells if not (store / f"{cell.key}.json").exists()]
    skipped = len(cells) - len(pending)
    done = skipped
    workers = 0
    if pending:
        if scheduler is not None:
            cluster, client = None, Client(scheduler, timeout="30s")
        else:
            count = n_workers or max(1, min(os.cpu_count() or 1, len(pending)))
            cluster = LocalCluster(
                n_workers=count, threads_per_worker=1, processes=True, dashboard_address=None, silence_logs=40
            )
            client = Client(cluster)
        try:
            workers = len(client.scheduler_info().get("workers", {}))
            futures = client.map(run_cell, pending, key=[f"ttlqg-cell-{cell.key}" for cell in pending], pure=False)
            by_key = {future.key: cell for future, cell in zip(futures, pending, strict=True)}
            for future in as_completed(futures):
                cell = by_key[future.key]
                rows = future.result()
                write_text(store / f"{cell.key}.json", json.dumps({"cell": asdict(cell), "rows": rows}) + "\n")
                done += 1
                if progress is not None:
                    progress(done, len(cells), cell, rows)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    rows = []
    for cell in cells:
        rows += json.loads((store / f"{cell.key}.json").read_text(encoding="utf-8"))["rows"]
    table = pd.DataFrame(rows, columns=list(TABLE_COLUMNS))
    failed = int(table.groupby("cell")["error"].apply(lambda errors: errors.notna().any()).sum())
    _write_table(table, folder)
    result = SweepResult(table, folder, len(pending), skipped, failed, time.perf_counter() - start, workers)
    if report:
        write_sweep_report(result, folder / "summary.html")
    return result


def _check_scheduler_answers(address: str, *, timeout: float = 3.0) -> None:
    """Refuse a scheduler address that nothing answers at (a TCP connect, ``timeout`` seconds at most)."""
    import socket
    from urllib.parse import urlsplit

    parts = urlsplit(address if "://" in address else f"tcp://{address}")
    if parts.scheme not in ("tcp", "tls") or not parts.hostname or parts.port is None:
        raise ParameterError(f"--scheduler must be tcp://HOST:PORT (or tls://), got {address!r}")
    try:
        socket.create_connection((parts.hostname, parts.port), timeout=timeout).close()
    except OSError as error:
        raise ParameterError(
            f"no Dask scheduler answers at {address} ({error.strerror or error}): start one "
            "(dask scheduler) or leave --scheduler out for a local cluster"
        ) from error


def _write_table(table: Any, folder: Path) -> None:
    with atomic_path(folder / "sweep.parquet") as temporary:
        table.to_parquet(temporary, index=False)
    with atomic_path(folder / "sweep.csv") as temporary:
        table.to_csv(temporary, index=False)
