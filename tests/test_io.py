"""Telemetry reading: every format and every kind of bad input, through the API and the CLI."""

from __future__ import annotations

import logging
import re

import numpy as np
import pytest
from click.testing import CliRunner

import ttlqg as tt
from ttlqg.cli import cli


@pytest.fixture
def series(rng) -> np.ndarray:
    return rng.standard_normal((1000, 2))


def test_npy_big_endian_float32_is_promoted(tmp_path, series):
    path = tmp_path / "tt.npy"
    np.save(path, series.astype(">f4"))
    data = tt.read_telemetry(path)
    assert data.dtype == np.float64 and data.dtype.byteorder in "=|"
    np.testing.assert_allclose(data, series.astype(np.float32), rtol=0)


def test_two_by_n_is_transposed_with_a_note(tmp_path, series, caplog):
    path = tmp_path / "tt.npy"
    np.save(path, series.T)
    with caplog.at_level(logging.INFO, logger="ttlqg.telemetry.readers"):
        data = tt.read_telemetry(path)
    assert data.shape == (1000, 2)
    assert "transposed" in caplog.text


def test_one_dimensional_series(tmp_path, series):
    path = tmp_path / "one.npy"
    np.save(path, series[:, 0])
    assert tt.read_telemetry(path).shape == (1000, 1)


@pytest.mark.parametrize("delimiter", [",", " ", "\t"])
def test_text_with_header_and_comments(tmp_path, series, delimiter):
    path = tmp_path / "tt.csv"
    body = "\n".join(delimiter.join(f"{v:.17g}" for v in row) for row in series)
    path.write_text(f"# exported by a lab\ntip{delimiter}tilt\n{body}\n")
    np.testing.assert_allclose(tt.read_telemetry(path), series, rtol=1e-15)


def test_fits_image_and_binary_table(tmp_path, series):
    fits = pytest.importorskip("astropy.io.fits")
    image = tmp_path / "image.fits"
    fits.PrimaryHDU(series.T.astype(">f8")).writeto(image)
    np.testing.assert_allclose(tt.read_telemetry(image), series)
    table = tmp_path / "table.fits"
    columns = [
        fits.Column(name="tip", format="D", array=series[:, 0]),
        fits.Column(name="tilt", format="E", array=series[:, 1]),
    ]
    fits.HDUList([fits.PrimaryHDU(), fits.BinTableHDU.from_columns(columns, name="TT")]).writeto(table)
    np.testing.assert_allclose(tt.read_telemetry(table), series, rtol=1e-6)
    np.testing.assert_allclose(tt.read_telemetry(table, dataset="TT"), series, rtol=1e-6)


def test_hdf5_named_dataset(tmp_path, series):
    h5py = pytest.importorskip("h5py")
    path = tmp_path / "run.h5"
    with h5py.File(path, "w") as handle:
        handle["telemetry/residual"] = series
        handle["telemetry/other"] = series * 2
    np.testing.assert_allclose(tt.read_telemetry(path, dataset="telemetry/residual"), series)
    with pytest.raises(tt.TelemetryFormatError, match="holds 2 datasets"):
        tt.read_telemetry(path)
    with pytest.raises(tt.TelemetryFormatError, match="no dataset 'nope'"):
        tt.read_telemetry(path, dataset="nope")


def _bad_files(tmp_path, series):
    """(file, error class, message fragment) for each kind of bad input."""
    cases = []
    text = tmp_path / "words.txt"
    text.write_text("tip tilt\nnot numbers\n")
    cases.append((text, tt.TelemetryFormatError, "no numeric data"))
    cube = tmp_path / "cube.npy"
    np.save(cube, np.zeros((10, 10, 10)))
    cases.append((cube, tt.ShapeError, "got 3-D shape"))
    short = tmp_path / "short.npy"
    np.save(short, series[:100])
    cases.append((short, tt.ShapeError, "at least 256 samples, got 100"))
    holes = series.copy()
    holes[[5, 17], 0] = np.nan
    holes[40, 1] = np.inf
    nonfinite = tmp_path / "holes.npy"
    np.save(nonfinite, holes)
    cases.append(
        (nonfinite, tt.NonFiniteError, r"3 non-finite value\(s\) in 3 sample\(s\), first at sample\(s\) \[5, 17, 40\]")
    )
    strings = tmp_path / "strings.npy"
    np.save(strings, np.array(["a", "b"] * 200))
    cases.append((strings, tt.TelemetryFormatError, "no numeric data"))
    unknown = tmp_path / "data.xyz"
    unknown.write_text("1 2\n")
    cases.append((unknown, tt.TelemetryFormatError, "unknown file type"))
    return cases


def test_bad_input_through_the_api(tmp_path, series):
    for path, error, message in _bad_files(tmp_path, series):
        with pytest.raises(error, match=message):
            tt.read_telemetry(path)
    with pytest.raises(FileNotFoundError):
        tt.read_telemetry(tmp_path / "missing.npy")


def test_bad_input_through_the_cli(tmp_path, series):
    runner = CliRunner()
    for path, _, message in _bad_files(tmp_path, series):
        result = runner.invoke(cli, ["identify", str(path), "--fs", "1000"])
        assert result.exit_code == 2, (path, result.output)
        lines = [line for line in result.output.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error: "), result.output
        assert re.search(message, lines[0]), (message, lines[0])
        assert "Traceback" not in result.output
        assert result.exception is None or isinstance(result.exception, SystemExit)
    debug = runner.invoke(cli, ["--debug", "identify", str(tmp_path / "short.npy"), "--fs", "1000"])
    # --debug shows the traceback and still exits 2, with the error line last.
    assert debug.exit_code == 2 and "Traceback" in debug.output and "ShapeError" in debug.output
    assert debug.output.strip().splitlines()[-1].startswith("error: ")


def test_drop_nonfinite(tmp_path, series, caplog):
    holes = series.copy()
    holes[[3, 9], 1] = np.nan
    path = tmp_path / "holes.npy"
    np.save(path, holes)
    with caplog.at_level(logging.WARNING, logger="ttlqg.telemetry.readers"):
        data = tt.read_telemetry(path, drop_nonfinite=True)
    assert data.shape == (998, 2) and "dropped 2 sample(s)" in caplog.text
    result = CliRunner().invoke(cli, ["identify", str(path), "--fs", "1000", "--drop-nonfinite", "--n-vibrations", "0"])
    assert result.exit_code == 0, result.output


def test_a_new_output_folder_ignores_itself_and_an_existing_one_is_left_alone(tmp_path):
    """``make demo DEMO_OUT=elsewhere`` in a clone: the folder stays out of git status (a .gitignore of ``*``)."""
    import subprocess

    from ttlqg.outputs import output_folder

    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    made = output_folder(tmp_path / "elsewhere" / "demo")
    (made / "report.html").write_text("<html></html>")
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("kept")
    assert output_folder(mine) == mine and not (mine / ".gitignore").exists()
    status = subprocess.run(["git", "-C", str(tmp_path), "status", "--porcelain", "--untracked-files=all"],
                            capture_output=True, text=True, check=True).stdout  # fmt: skip
    assert "elsewhere" not in status and "mine/notes.txt" in status


def test_the_telemetry_fetcher_rebuilds_the_shared_files_from_the_originals(tmp_path):
    """examples/fetch_telemetry.py --from DIR: the originals in clone layout become the project's files."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "fetch_telemetry", Path(__file__).parents[1] / "examples" / "fetch_telemetry.py"
    )
    fetcher = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fetcher)
    rng = np.random.default_rng(3)
    originals = {}
    for name, (repository, _, path) in fetcher.sources().items():
        source = tmp_path / "clones" / repository.split("/")[1] / path
        source.parent.mkdir(parents=True, exist_ok=True)
        dtype = ">f4" if name.startswith("keck") else "<f8"  # as the originals are
        originals[name] = rng.standard_normal((500, 2)).astype(dtype)
        np.save(source, originals[name])
    out = tmp_path / "data"
    assert fetcher.main(["--out", str(out), "--from", str(tmp_path / "clones")]) == 0
    for name, array in originals.items():
        assert np.array_equal(np.load(out / name), array)
    centroids = originals["keck_n0088_dtt_centroids_residual.npy"]
    commands = originals["keck_n0088_dtt_commands.npy"]
    pseudo = np.load(out / "keck_n0088_pseudo_open_loop.npy")
    np.testing.assert_allclose(pseudo, centroids[1:] + commands[:-1], rtol=1e-6)
    assert fetcher.main(["--out", str(out), "--from", str(tmp_path / "missing")]) == 0  # all there: nothing read
    (out / "seal_lab_openloop_tt_13_07_2021_12.npy").unlink()
    assert fetcher.main(["--out", str(out), "--from", str(tmp_path / "missing")]) == 2  # one error line, exit 2
