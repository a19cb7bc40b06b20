"""Property-based fuzzing of every boundary that takes a user's input.

Each property is the bad-input contract: for any input, the call returns a valid
result or raises a ttlqg error (``TtlqgError``; ``OSError`` for files that cannot be
read at all), never another exception, and never changes its input. The examples are
derandomised (``conftest.py``), so every run tries the same ones.
"""

from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import ttlqg as tt
from ttlqg.optics import BenchConfig

FS = 100.0
CONTRACT = (tt.TtlqgError, OSError)
FUZZ = settings(max_examples=30, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

json_leaf = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.lists(st.integers(-3, 3), max_size=3),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
)


def _leaves(data, path=()):
    """Every (path, value) of a JSON document."""
    yield path, data
    if isinstance(data, dict):
        for key, value in data.items():
            yield from _leaves(value, (*path, key))
    elif isinstance(data, list):
        for index, value in enumerate(data):
            yield from _leaves(value, (*path, index))


def _mutate(document, choice: int, replacement, action: str):
    """A copy of ``document`` with one node replaced, deleted, or given an extra key."""
    mutated = copy.deepcopy(document)
    paths = [path for path, _ in _leaves(mutated) if path]
    path = paths[choice % len(paths)]
    parent = mutated
    for key in path[:-1]:
        parent = parent[key]
    if action == "replace":
        parent[path[-1]] = replacement
    elif action == "delete":
        del parent[path[-1]]
    elif isinstance(parent, dict):
        parent["unexpected_" + str(choice)] = replacement
    return mutated


@pytest.fixture(scope="module")
def model_document() -> dict:
    model = tt.identify(np.random.default_rng(3).standard_normal((4000, 2)), FS, refine=False).model
    return json.loads(model.to_json())


@FUZZ
@given(
    choice=st.integers(0, 10**6),
    replacement=json_leaf,
    action=st.sampled_from(["replace", "delete", "extra"]),
)
def test_any_mutated_model_file_is_refused_or_read(model_document, choice, replacement, action):
    document = _mutate(model_document, choice, replacement, action)
    frozen = json.dumps(document, sort_keys=True)
    try:
        model = tt.DisturbanceModel.from_dict(document)
    except CONTRACT:
        pass
    else:  # a model read is a model that works
        tt.DisturbanceModel.from_json(model.to_json())
        try:
            model.to_statespace(delay=1)
        except CONTRACT:
            pass
    assert json.dumps(document, sort_keys=True) == frozen


@FUZZ
@given(
    choice=st.integers(0, 10**6),
    replacement=json_leaf,
    action=st.sampled_from(["replace", "delete", "extra"]),
)
def test_any_mutated_bench_configuration_is_refused_or_read(choice, replacement, action):
    document = _mutate(BenchConfig().to_dict(), choice, replacement, action)
    try:
        config = BenchConfig.from_dict(document)
    except CONTRACT:
        return
    assert BenchConfig.from_dict(config.to_dict()) == config


def _read_or_refused(path: Path) -> None:
    """The reader's contract on one file: a typed error or a finite float64 series, the file unchanged."""
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    try:
        data = tt.read_telemetry(path, min_samples=1)
    except CONTRACT:
        pass
    else:
        assert data.dtype == np.float64 and data.ndim == 2 and np.all(np.isfinite(data))
    assert hashlib.sha256(path.read_bytes()).hexdigest() == digest


@FUZZ
@given(
    content=st.binary(max_size=2000),
    suffix=st.sampled_from([".npy", ".csv", ".txt", ".fits", ".h5"]),
)
def test_any_file_content_is_refused_or_read_as_a_finite_series(tmp_path_factory, content, suffix):
    path = Path(tmp_path_factory.mktemp("fuzz")) / f"data{suffix}"
    path.write_bytes(content)
    _read_or_refused(path)


@FUZZ
@given(
    array=hnp.arrays(
        dtype=st.sampled_from([np.float64, np.float32, np.int16, np.uint8, np.bool_, np.complex64, ">f8"]),
        shape=hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=40),
    )
)
def test_any_npy_array_is_refused_or_read(tmp_path_factory, array):
    path = Path(tmp_path_factory.mktemp("npy")) / "data.npy"
    np.save(path, array)
    _read_or_refused(path)


def _series(draw) -> np.ndarray:
    n = draw(st.sampled_from([1200, 300, 255, 10, 0]))  # the first is what hypothesis starts from
    axes = draw(st.integers(1, 3))
    rng = np.random.default_rng(draw(st.integers(0, 2**16)))
    data = rng.standard_normal((n, axes)) * 10.0 ** draw(st.sampled_from([0, -3, 5, -200, 200, -320]))
    if n and draw(st.booleans()):
        data[:, draw(st.integers(0, axes - 1))] = draw(st.sampled_from([0.0, 3.0, np.nan, np.inf]))
    if n and draw(st.booleans()):
        data[draw(st.integers(0, n - 1)), 0] = draw(st.sampled_from([np.nan, -np.inf, 1e308]))
    return data


@settings(max_examples=25, deadline=None)
@given(st.data())
def test_any_series_is_refused_or_identified(data):
    series = _series(data.draw)
    frozen = series.copy()
    fs = data.draw(st.sampled_from([100.0, 917.0, 1e-3, 1e-300, 1e12]))
    try:
        model = tt.identify(series, fs, refine=False, adequacy_delays=()).model
    except CONTRACT:
        pass
    else:
        model.to_statespace(delay=1)
    np.testing.assert_array_equal(series, frozen)




def test_a_bench_configuration_with_a_null_list_is_refused_by_name():
    """Found by the fuzz above: ``modes`` or ``misalignment`` set to null was a TypeError."""
    for key in ("modes", "misalignment"):
        document = BenchConfig().to_dict()
        document[key] = None
        with pytest.raises(tt.ParameterError, match=key):
            BenchConfig.from_dict(document)
