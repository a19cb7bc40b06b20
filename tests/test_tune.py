"""`ttlqg tune`: the best of integrator, LQG and predictive on held-back data, written as a controller file."""

from __future__ import annotations

import json

import numpy as np
import pytest

import ttlqg as tt
from ttlqg.controller_file import load_controller, save_controller
from ttlqg.tuning.evaluation import TUNED, replay_experiment, tune_controllers


def test_tune_keeps_the_controller_best_on_the_held_back_part(broad_humps):
    data, fs = broad_humps
    tuned = tune_controllers(data, fs, 1)
    totals = {name: float(np.sum(np.square(tuned.result["rms"][name]))) for name in TUNED}
    assert tuned.winner == min(totals, key=totals.__getitem__)
    # The winner, replayed from what tune returns, scores what tune measured.
    again = replay_experiment(data, fs, 1, extra={"chosen": tuned.controller}).scores
    np.testing.assert_allclose(again["rms"]["chosen"], tuned.result["rms"][tuned.winner], rtol=0.01)


@pytest.mark.parametrize("kind", TUNED)
def test_every_kind_of_controller_file_reads_back_to_the_same_commands(broad_humps, tmp_path, kind, rng):
    data, fs = broad_humps
    model = tt.identify(data[: data.shape[0] // 2], fs, refine=False).model
    controller = {
        "integrator": lambda: tt.Integrator([0.3, 0.4], 0.99),
        "lqg": lambda: tt.LQG(model.to_statespace(delay=2)),
        "predictive": lambda: tt.Predictive.from_training(data, 2),
    }[kind]()
    path = save_controller(tmp_path / f"{kind}.json", controller, delay=2, fs=fs, model=model)
    loaded, document = load_controller(path)
    assert document["kind"] == kind and document["delay"] == 2
    for y in rng.standard_normal((200, 2)) * 0.01:
        np.testing.assert_allclose(loaded.step(y), controller.step(y), rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda d: d.__setitem__("version", 2), "version must be the integer 1"),
        (lambda d: d.__setitem__("kind", "pid"), "kind must be one of"),
        (lambda d: d.__setitem__("extra", 1), "unknown field"),
        (lambda d: d["parameters"].pop("gain"), "lack 'gain'"),
        (lambda d: d.__setitem__("delay", 0), "delay must be"),
    ],
)
def test_a_malformed_controller_file_is_an_error_naming_it(tmp_path, change, match):
    path = save_controller(tmp_path / "c.json", tt.Integrator(0.3), delay=1, fs=100.0)
    document = json.loads(path.read_text())
    change(document)
    path.write_text(json.dumps(document))
    with pytest.raises(tt.ParameterError, match=match):
        load_controller(path)


