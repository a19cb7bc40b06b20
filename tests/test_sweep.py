"""`ttlqg sweep`: a grid of replays on Dask, one tidy table, resumable, with its HTML summary."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from tests.adversarial import FAMILY
from tests.data_paths import SHARED_DATA

import ttlqg as tt
from ttlqg.tuning.sweep import TABLE_COLUMNS, expand_paths, plan_sweep, run_sweep

pytest.importorskip("distributed")
pytest.importorskip("pyarrow")
pd = pytest.importorskip("pandas")

REAL = {
    "keck_n0088_pseudo_open_loop.npy": 1000.0,
    "seal_lab_openloop_tt_13_07_2021_12.npy": 100.0,
    "seal_lab_openloop_tt_13_07_2021_14.npy": 100.0,
    "seal_lab_openloop_tt_14_07_2021_16.npy": 100.0,
}


def _synthetic(folder: Path, names=("broad_humps", "short_record"), seconds: float | None = 20.0) -> list[str]:
    paths = []
    for name in names:
        options = {} if name == "short_record" or seconds is None else {"seconds": seconds}
        data, fs = FAMILY[name](seed=5, **options)
        path = folder / f"{name}.npy"
        np.save(path, data)
        paths.append(f"{path}@{fs:g}")
    return paths


def _check_table(result, cells) -> None:
    table = result.table
    assert list(table.columns) == list(TABLE_COLUMNS)
    # Every cell exactly once: its rows, in the grid's order.
    assert list(dict.fromkeys(table["cell"])) == [cell.key for cell in cells]
    assert pd.read_parquet(result.files["sweep.parquet"]).shape == table.shape
    assert pd.read_csv(result.files["sweep.csv"]).shape == table.shape
    page = result.files["summary.html"].read_text()
    assert "data:image/png;base64," in page and "<table" in page


def test_a_sweep_over_the_shared_telemetry_on_two_local_workers(tmp_path):
    missing = [name for name in REAL if not (SHARED_DATA / name).exists()]
    if missing:
        pytest.skip(f"real telemetry {missing} not found in {SHARED_DATA}")
    paths = expand_paths([f"{SHARED_DATA / name}@{fs:g}" for name, fs in REAL.items()])
    cells = plan_sweep(paths, [1, 2])
    result = run_sweep(cells, tmp_path / "out", n_workers=2)
    assert result.workers == 2 and result.computed == 8 and result.failed == 0
    _check_table(result, cells)
    table = result.table
    assert len(table) == 4 * 2 * 2 * 4  # files x axes x delays x controllers
    lqg = table[table["controller"] == "lqg"]
    # The corpus targets, here per row of the table (as in tests/test_identify_generalises.py).
    assert (lqg["ratio_to_integrator"] <= 1.005).all(), lqg[["file", "axis", "delay", "ratio_to_integrator"]]
    assert (lqg["ratio_to_floor"] <= 1.05).all(), lqg[["file", "axis", "delay", "ratio_to_floor"]]
    integrator = table[table["controller"] == "integrator"]
    np.testing.assert_allclose(integrator["ratio_to_integrator"], 1.0)


def test_a_failing_cell_is_recorded_with_its_error_and_the_sweep_goes_on(tmp_path):
    paths = _synthetic(tmp_path)
    constant = tmp_path / "dead.npy"
    np.save(constant, np.ones((4000, 2)))
    cells = plan_sweep(expand_paths([*paths, f"{constant}@100"]), [1])
    result = run_sweep(cells, tmp_path / "out", n_workers=2)
    assert result.failed == 1
    _check_table(result, cells)
    dead = result.table[result.table["file"] == "dead.npy"]
    assert len(dead) == 1 and "constant" in dead["error"].iloc[0]
    good = result.table[result.table["file"] != "dead.npy"]
    assert good["error"].isna().all() and len(good) == 2 * 2 * 4


def test_a_killed_sweep_resumes_without_losing_or_repeating_a_cell(tmp_path):
    paths = _synthetic(tmp_path, names=("broad_humps", "one_over_f", "drifting_vibration"), seconds=40.0)
    cells = plan_sweep(expand_paths(paths), [1, 2])
    out = tmp_path / "out"
    command = [sys.executable, "-m", "ttlqg.cli", "sweep", *paths, "--delay", "1", "--delay", "2", "--workers", "1",
               "--out", str(out)]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    store = out / "cells"
    finished = [store / f"{cell.key}.json" for cell in cells]  # not the hidden temporary of a cell being written

    def done() -> dict[str, int]:
        return {path.name: path.stat().st_mtime_ns for path in finished if path.exists()}

    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline and process.poll() is None and not done():
            time.sleep(0.05)
    finally:
        os.killpg(process.pid, signal.SIGKILL)  # the sweep and its Dask workers, mid-way
        process.wait(timeout=60)
    before = done()
    assert 1 <= len(before) < 6, "the sweep should have been killed with some cells done and some not"
    # What a kill in the middle of a cell's write leaves: its temporary, which the resumed sweep clears.
    orphan = store / f".{cells[-1].key}.json.abcd_123.tmp.json"
    orphan.write_text('{"rows": [')
    os.utime(orphan, (time.time() - 3600, time.time() - 3600))
    result = run_sweep(cells, out, n_workers=1)
    assert result.skipped == len(before) and result.computed == 6 - len(before)
    _check_table(result, cells)
    assert {name: done()[name] for name in before} == before  # the finished cells were not written again
    assert sorted(path.name for path in store.iterdir()) == sorted(path.name for path in finished)
    assert result.table.groupby("cell").size().eq(2 * 4).all()  # axes x controllers, once each
    again = run_sweep(cells, out, n_workers=1)  # nothing left to do
    assert again.computed == 0 and again.skipped == 6 and again.workers == 0


@pytest.fixture
def scheduler(tmp_path):
    """A dask.distributed scheduler and one worker on localhost, as a cluster another team runs."""
    file = tmp_path / "scheduler.json"
    common = ["--no-dashboard"]
    started = [
        subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0",
             "--scheduler-file", str(file), *common],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
        )
    ]  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while not file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        address = json.loads(file.read_text())["address"]
        started.append(
            subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nworkers", "1", "--nthreads", "1",
                 *common],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
            )
        )  # fmt: skip
        from distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(1, timeout=60)
        yield address
    finally:
        for process in reversed(started):
            os.killpg(process.pid, signal.SIGTERM)
            process.wait(timeout=60)


def test_a_sweep_runs_on_an_existing_scheduler(tmp_path, scheduler):
    paths = _synthetic(tmp_path)
    cells = plan_sweep(expand_paths(paths), [1])
    result = run_sweep(cells, tmp_path / "out", scheduler=scheduler)
    assert result.workers == 1 and result.computed == 2 and result.failed == 0
    _check_table(result, cells)
    from click.testing import CliRunner

    from ttlqg.cli import cli

    run = CliRunner().invoke(
        cli, ["sweep", *paths, "--delay", "2", "--scheduler", scheduler, "--out", str(tmp_path / "c")]
    )
    assert run.exit_code == 0, run.output
    assert len(pd.read_csv(tmp_path / "c" / "sweep.csv")) == 2 * 2 * 4


def test_the_grid_is_every_file_delay_and_option_set_with_stable_keys(tmp_path):
    paths = _synthetic(tmp_path)
    options = [{"n_vibrations": 10, "ar_order": 2}, {"n_vibrations": "auto", "ar_order": "auto"}]
    cells = plan_sweep(expand_paths(paths), [1, 2], options)
    assert len(cells) == 2 * 2 * 2 and len({cell.key for cell in cells}) == 8
    assert [c.key for c in plan_sweep(expand_paths(paths), [1, 2], options)] == [c.key for c in cells]
    assert {cell.fs for cell in cells} == {1000.0, 917.0}
    with pytest.raises(tt.ParameterError, match="no telemetry file matches"):
        expand_paths([str(tmp_path / "*.nothing")])
    with pytest.raises(tt.ParameterError, match="unknown key"):
        plan_sweep(expand_paths(paths), [1], [{"gain": 0.3}])
    with pytest.raises(tt.ParameterError, match="same cell twice"):
        plan_sweep(expand_paths(paths) * 2, [1])
