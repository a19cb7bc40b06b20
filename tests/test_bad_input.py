"""The bad-input contract: nothing lost, nothing crashes, nothing silently wrong.

Every case here was seen by a hostile-but-fair user (issue 16) and failed before:
written over an input, left a truncated file, ended in a traceback, or fitted
degenerate data in silence. Each test asserts the contract itself: a typed error (in
the CLI one ``error:`` line and exit 2) or a valid result, never another exception,
and never an input changed.
"""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

import ttlqg as tt
from ttlqg.outputs import atomic_path, check_outputs, remove_orphaned_temporaries

FS = 100.0


# --------------------------------------------------------------------------- nothing lost


def test_outputs_into_a_missing_folder_or_onto_each_other_are_refused(tmp_path, telemetry):
    with pytest.raises(tt.ParameterError, match="does not exist"):
        check_outputs({"--output": tmp_path / "no" / "m.json"}, {"FILE": telemetry})
    with pytest.raises(tt.ParameterError, match="same file"):
        check_outputs({"--output": tmp_path / "a.png", "--plot": tmp_path / "a.png"}, {"FILE": telemetry})


def test_a_write_that_fails_part_way_leaves_the_previous_file_whole(tmp_path):
    path = tmp_path / "model.json"
    path.write_text('{"old": true}\n')
    with pytest.raises(OSError, match="disk full"), atomic_path(path) as temporary:
        temporary.write_text("{half a fi")
        raise OSError("disk full")
    assert path.read_text() == '{"old": true}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.json"]  # no temporary left behind


def test_the_temporary_of_a_writer_killed_mid_write_is_recognised_and_cleared(tmp_path):
    path = tmp_path / "cell.json"
    path.write_text('{"old": true}\n')
    killed = textwrap.dedent(
        f"""
        import os
        from ttlqg.outputs import atomic_path
        with atomic_path({str(path)!r}) as temporary:
            temporary.write_text('{{"half')
            os._exit(9)  # as SIGKILL: no clean-up runs
        """
    )
    assert subprocess.run([sys.executable, "-c", killed]).returncode == 9
    (orphan,) = (p for p in tmp_path.iterdir() if p.name != "cell.json")
    assert orphan.name.startswith(".cell.json.") and orphan.name.endswith(".tmp.json")
    for other in (".gitignore", ".cell.json.tmp", "cell.json.abcdefgh.tmp.json", ".x.ABCDEFGH.tmp.json"):
        (tmp_path / other).write_text("not a temporary of ours\n")
    assert remove_orphaned_temporaries(tmp_path) == []  # younger than a minute: a writer may still be at work
    assert remove_orphaned_temporaries(tmp_path, older_than_s=0) == [orphan]
    assert path.read_text() == '{"old": true}\n'
    assert len(list(tmp_path.iterdir())) == 5
    with pytest.raises(tt.ParameterError, match="older_than_s"):
        remove_orphaned_temporaries(tmp_path, older_than_s=float("nan"))


def test_readers_never_see_a_partial_model_while_two_processes_write_it(tmp_path):
    model = tt.identify(np.random.default_rng(1).standard_normal((3000, 2)), FS, refine=False).model
    path = tmp_path / "model.json"
    model.save(path)
    writer = textwrap.dedent(
        f"""
        import time, ttlqg as tt
        model = tt.DisturbanceModel.load({str(path)!r})
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            model.save({str(path)!r})
        """
    )
    writers = [subprocess.Popen([sys.executable, "-c", writer]) for _ in range(2)]
    reads = invalid = 0
    try:
        while any(w.poll() is None for w in writers):
            try:
                json.loads(path.read_text())
            except json.JSONDecodeError:
                invalid += 1
            reads += 1
    finally:
        for w in writers:
            w.wait(timeout=60)
    assert all(w.returncode == 0 for w in writers)
    assert reads > 50 and invalid == 0, (reads, invalid)


# --------------------------------------------------------------------------- one error boundary


def test_ttlqg_names_resolve_to_the_functions_not_to_their_modules():
    # Binding the modules (as any import of them does) must not hide the functions.
    importlib.import_module("ttlqg.identification")
    importlib.import_module("ttlqg.simulate")

    assert callable(tt.identify) and callable(tt.simulate)
    assert set(tt.__all__) <= set(dir(tt))


# --------------------------------------------------------------------------- degenerate data


@pytest.mark.parametrize(
    ("column", "match"),
    [
        (np.zeros(3000), "constant"),
        (np.full(3000, 7.0), "constant"),
        (1e6 + 1e-9 * np.random.default_rng(0).standard_normal(3000), "rounding level"),
        (1e-200 * np.random.default_rng(0).standard_normal(3000), "rescale"),
    ],
)
def test_a_dead_or_unresolvable_axis_is_refused_by_name_beside_a_good_one(column, match):
    data = np.column_stack([np.random.default_rng(1).standard_normal(3000), column])
    with pytest.raises(tt.ParameterError, match=f"'tilt' \\(column 1\\).*{match}"):
        tt.identify(data, FS)


@pytest.mark.parametrize("fs", [1e-300, 1e300, 0.0, -5.0])
def test_absurd_sampling_rates_are_refused(fs):
    with pytest.raises(tt.ParameterError, match="fs must"):
        tt.identify(np.random.default_rng(0).standard_normal((3000, 2)), fs)


def test_a_sharp_line_keeps_its_variance_and_is_flagged():
    """``sin(2 pi 30 t) + 0.01 N(0, 1)``, 60 s at 1 kHz: the model had 0.013 of the data's 0.50."""
    fs = 1000.0
    t = np.arange(60_000) / fs
    rng = np.random.default_rng(0)
    data = np.column_stack(
        [np.sin(2 * np.pi * 30 * t), 0.3 * np.sin(2 * np.pi * 47.3 * t + 1)]
    ) + 0.01 * rng.standard_normal((t.size, 2))
    model = tt.identify(data, fs).model
    plant = model.to_statespace()
    variance = plant.output_variance() + np.diag(plant.V)
    np.testing.assert_allclose(variance, data.var(axis=0), rtol=0.1)
    assert all(any("sharp line" in flag for flag in axis.fit.flags) for axis in model.axes)


# --------------------------------------------------------------------------- files that lie


def test_decimal_comma_files_are_read_as_numbers(tmp_path):
    values = np.random.default_rng(0).standard_normal((400, 2))
    path = tmp_path / "comma.csv"
    path.write_text("tip;tilt\n" + "\n".join(f"{a:.6f};{b:.6f}".replace(".", ",") for a, b in values) + "\n")
    np.testing.assert_allclose(tt.read_telemetry(path), values, atol=1e-6)
    mixed = tmp_path / "mixed.csv"
    mixed.write_text("\n".join(["0,5;1,5"] * 200 + ["0.5;1.5"] * 200) + "\n")
    with pytest.raises(tt.TelemetryFormatError, match="decimal"):
        tt.read_telemetry(mixed)


def test_size_claims_in_headers_are_checked_before_any_allocation(tmp_path):
    header = np.lib.format.header_data_from_array_1_0(np.zeros((2, 2)))
    header["shape"] = (4_000_000_000, 2)
    huge = tmp_path / "huge.npy"
    with open(huge, "wb") as handle:
        np.lib.format.write_array_header_1_0(handle, header)
        handle.write(b"\0" * 64)
    with pytest.raises(tt.TelemetryFormatError, match="header declares shape"):
        tt.read_telemetry(huge)
    from astropy.io import fits

    good = tmp_path / "good.fits"
    fits.PrimaryHDU(np.zeros((300, 2))).writeto(good)
    raw = good.read_bytes().replace(b"NAXIS2  =                  300", b"NAXIS2  =         100000000000")
    (tmp_path / "huge.fits").write_bytes(raw)
    with pytest.raises(tt.TelemetryFormatError, match="header declares shape"):
        tt.read_telemetry(tmp_path / "huge.fits")
    written = good.read_bytes().replace(b"NAXIS2  =                  300", b"NAXIS2  =                 1E11")
    (tmp_path / "float.fits").write_bytes(written)  # astropy itself fails on a non-integer NAXIS
    with pytest.raises(tt.TelemetryFormatError, match=r"float\.fits: not a readable FITS file"):
        tt.read_telemetry(tmp_path / "float.fits")
    import h5py

    with h5py.File(tmp_path / "huge.h5", "w") as handle:  # declared, never written: the file stays small
        handle.create_dataset("tt", shape=(10**12, 2), dtype="f8", chunks=(1024, 2))
    with pytest.raises(tt.TelemetryFormatError, match="GiB"):
        tt.read_telemetry(tmp_path / "huge.h5")
    with pytest.raises(tt.ParameterError, match="pupil_pixels"):
        tt.optics.BenchConfig(pupil_pixels=100_000)


# --------------------------------------------------------------------------- messages and misuse


def test_controllers_and_state_spaces_refuse_what_they_cannot_do(disturbance, tmp_path):
    data = np.random.default_rng(0).standard_normal((500, 2)) * 0.01
    with pytest.raises(tt.ParameterError, match="designed for a delay of 2"):
        tt.replay(data, {"lqg": tt.LQG(disturbance.with_delay(2))}, 1)
    A = np.eye(2) * (0.5 + 0.1j)
    with pytest.raises(tt.ParameterError, match="A must be real"):
        tt.StateSpace(A, np.zeros((2, 1)), np.eye(2), np.zeros((2, 1)), np.eye(2), np.eye(2))
    with pytest.raises(tt.ParameterError, match="ar_order must be an integer >= 0, got -1"):
        tt.identify(data, FS, ar_order=-1)


def test_a_schedule_option_that_is_not_a_number_is_named_with_its_value():
    from ttlqg.realtime import parse_schedule

    with pytest.raises(tt.ParameterError, match="amplitude must be a number, got 'abc'"):
        parse_schedule("sine:amplitude=abc")


@pytest.mark.parametrize("version", [True, 1.0, "1", 3, None])
def test_a_model_file_of_another_version_is_refused(version):
    model = tt.identify(np.random.default_rng(1).standard_normal((3000, 2)), FS, refine=False).model
    data = json.loads(model.to_json())
    data["version"] = version
    with pytest.raises(tt.ParameterError, match=r"version must be one of \[1, 2\]"):
        tt.DisturbanceModel.from_dict(data)


def test_unknown_fields_are_refused_at_every_level():
    model = tt.identify(np.random.default_rng(1).standard_normal((3000, 2)), FS, refine=False).model
    base = json.loads(model.to_json())
    for where in (base, base["axes"][0], base["axes"][0]["atmosphere"]):
        where["surprise"] = 1
        with pytest.raises(tt.ParameterError, match="unknown field"):
            tt.DisturbanceModel.from_dict(base)
        del where["surprise"]
    assert tt.DisturbanceModel.from_dict(base) == model


def test_a_noiseless_signal_is_refused_with_what_to_add():
    """A noiseless sine was fitted to 0.2% of its variance and replayed at 8e10 x a zero floor."""
    t = np.arange(60_000) / 1000.0
    data = np.column_stack([np.sin(2 * np.pi * 30 * t), np.random.default_rng(0).standard_normal(t.size)])
    with pytest.raises(tt.ParameterError, match="'tip' \\(column 0\\) is predictable to float64 rounding"):
        tt.identify(data, 1000.0)


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX modes")
def test_atomic_writes_give_the_modes_an_ordinary_write_would(tmp_path):
    from ttlqg.outputs import write_text

    (tmp_path / "plain.txt").write_text("x")
    write_text(tmp_path / "new.txt", "x")
    assert (tmp_path / "new.txt").stat().st_mode == (tmp_path / "plain.txt").stat().st_mode
    existing = tmp_path / "kept.txt"
    existing.write_text("old")
    existing.chmod(0o600)
    write_text(existing, "new")
    assert existing.read_text() == "new" and existing.stat().st_mode & 0o777 == 0o600


