"""IdentifyOptions: every option of identify as one value, reaching every workflow that identifies."""

from __future__ import annotations

import inspect

import numpy as np
import pytest

import ttlqg as tt
from ttlqg.identification import IdentifyOptions
from ttlqg.tuning.evaluation import replay_experiment
from ttlqg.tuning.sweep import plan_sweep


def test_the_options_are_identifys_keywords_with_its_defaults():
    keywords = {
        name: parameter.default
        for name, parameter in inspect.signature(tt.identify).parameters.items()
        if name not in ("data", "fs")
    }
    assert IdentifyOptions().kwargs() == keywords  # one list of options, one set of defaults


def test_the_options_are_checked_when_made_and_read_back_strictly():
    options = IdentifyOptions(n_vibrations="auto", band=(1, 40), adequacy_delays=[1, 3], axis_names=["x", "y"])
    assert options.adequacy_delays == (1, 3) and options.band == (1.0, 40.0)
    assert IdentifyOptions.from_dict(options.to_dict()) == options
    for bad, match in (
        (dict(n_vibrations="many"), "n_vibrations must be a non-negative integer or 'auto'"),
        (dict(ar_order=-1), "ar_order"),
        (dict(holdout=0.9), r"holdout must be in \[0, 0.5\]"),
        (dict(band=(40, 1)), "band must be"),
        (dict(refine="yes"), "refine must be True or False"),
    ):
        with pytest.raises(tt.ParameterError, match=match):
            IdentifyOptions(**bad)
    with pytest.raises(tt.ParameterError, match=r"unknown identification option\(s\) \['n_vibration'\]"):
        IdentifyOptions.from_dict({"n_vibration": 3})


def test_replay_uses_every_option_it_is_given(broad_humps):
    data, fs = broad_humps
    options = IdentifyOptions(n_vibrations=1, refine=False, units="mas", axis_names=("x", "y"), decouple=False)
    replayed = replay_experiment(data, fs, 1, options=options)
    assert replayed.model.units == "mas" and replayed.axis_names == ["x", "y"]
    assert all(len(axis.vibrations) <= 1 for axis in replayed.model.axes)
    assert replayed.config.options == options
    # A shorthand replaces that option only.
    again = replay_experiment(data, fs, 1, options=options, n_vibrations=0)
    assert again.config.options == options.replace(n_vibrations=0)
    assert all(not axis.vibrations for axis in again.model.axes)
    with pytest.raises(tt.ParameterError, match="options must be an IdentifyOptions"):
        replay_experiment(data, fs, 1, options={"n_vibrations": 1})


def test_a_sweep_cell_carries_any_option_and_keeps_the_keys_of_the_defaults(tmp_path):
    path = tmp_path / "x.npy"
    np.save(path, np.random.default_rng(0).standard_normal((4096, 2)))
    plain, = plan_sweep([str(path)], [1], [{}], fs=100.0)
    same, = plan_sweep([str(path)], [1], [IdentifyOptions()], fs=100.0)
    assert plain.key == same.key and plain.options == {"n_vibrations": 10, "ar_order": 2, "refine": True}
    other, = plan_sweep([str(path)], [1], [IdentifyOptions(holdout=0.3)], fs=100.0)
    assert other.options["holdout"] == 0.3 and other.key != plain.key
    with pytest.raises(tt.ParameterError, match="holdout"):
        plan_sweep([str(path)], [1], [{"holdout": 2.0}], fs=100.0)
