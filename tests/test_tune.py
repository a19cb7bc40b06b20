"""`ttlqg tune` and the controller kinds: the best tuned kind on held-back data, written as a controller file."""

from __future__ import annotations

import json
from typing import ClassVar

import numpy as np
import pytest

import ttlqg as tt
from ttlqg import controllers as registry
from ttlqg.controller_file import controller_kinds, load_controller, save_controller
from ttlqg.controllers import DesignInputs, controller_class
from ttlqg.tuning.evaluation import replay_experiment, tune_controllers

TUNED = controller_kinds(tuned=True)


def test_the_registry_lists_each_kind_once_with_the_workflows_it_joins():
    # Sets: the modules that hold kinds register them when first imported, in whatever order that is.
    kinds = {"openloop", "integrator", "lqg", "markov-lqg", "predictive", "adaptive-predictive"}
    assert len(controller_kinds()) == len(kinds) and set(controller_kinds()) == kinds
    assert set(controller_kinds(replayed=True)) == {"openloop", "integrator", "lqg", "predictive"}
    assert set(TUNED) == {"integrator", "lqg", "predictive"}
    # What `ttlqg run` builds by name.
    assert set(controller_kinds(trained=False)) == {"openloop", "integrator", "lqg", "markov-lqg"}
    for kind in controller_kinds():
        assert controller_class(kind).KIND == kind
    with pytest.raises(tt.ParameterError, match="kind must be one of"):
        controller_class("pid")


def test_tune_keeps_the_controller_best_on_the_held_back_part(broad_humps):
    data, fs = broad_humps
    tuned = tune_controllers(data, fs, 1)
    totals = {name: float(np.sum(np.square(tuned.replay.rms[name]))) for name in TUNED}
    assert tuned.winner == min(totals, key=totals.__getitem__)
    # The winner, replayed from what tune returns, scores what tune measured.
    again = replay_experiment(data, fs, 1, extra={"chosen": tuned.controller})
    np.testing.assert_allclose(again.rms["chosen"], tuned.replay.rms[tuned.winner], rtol=0.01)


def test_replay_hands_its_controllers_on_instead_of_designing_them_again(broad_humps, monkeypatch):
    data, fs = broad_humps
    solves = []
    original = tt.LQG.__init__

    def counting(self, *args, **kwargs):
        solves.append(1)
        original(self, *args, **kwargs)

    monkeypatch.setattr(tt.LQG, "__init__", counting)
    replayed = replay_experiment(data, fs, 1, refine=False)
    assert len(solves) == 1  # one design for the replay, the training comparison and the plot
    replayed.plot()
    assert len(solves) == 1 and replayed.controllers["lqg"].model is replayed.model
    tuned = tune_controllers(data, fs, 1, refine=False)
    if tuned.winner == "lqg":
        assert tuned.controller.model is tuned.model


@pytest.mark.parametrize("kind", controller_kinds())
def test_every_kind_of_controller_file_reads_back_to_the_same_commands(broad_humps, tmp_path, kind, rng):
    data, fs = broad_humps
    model = tt.identify(data[: data.shape[0] // 2], fs, refine=False).model
    chain = tt.MarkovDelay.two_modes((2.0, 3.0), 0.2, 0.5)
    inputs = DesignInputs(2, 2, fs, model=model, gain=[0.3, 0.4], leak=0.99, training=data, delay_chain=chain)
    controller = controller_class(kind).design(inputs)
    path = save_controller(tmp_path / f"{kind}.json", controller, delay=2, fs=fs)  # an LQG keeps its model
    loaded, document = load_controller(path)
    assert document["kind"] == kind and document["delay"] == 2 and type(loaded) is type(controller)
    for y in rng.standard_normal((200, 2)) * 0.01:
        np.testing.assert_allclose(loaded.step(y), controller.step(y), rtol=1e-12, atol=1e-15)


def test_an_lqg_built_from_a_plant_alone_needs_its_model_to_be_saved(broad_humps, tmp_path):
    data, fs = broad_humps
    model = tt.identify(data[: data.shape[0] // 2], fs, refine=False).model
    bare = tt.LQG(model.to_statespace(delay=1))
    with pytest.raises(tt.ParameterError, match="holds the model, not the gains"):
        save_controller(tmp_path / "c.json", bare, delay=1, fs=fs)
    loaded, _ = load_controller(save_controller(tmp_path / "c.json", bare, delay=1, fs=fs, model=model))
    np.testing.assert_allclose(loaded.L, bare.L)


def test_a_new_kind_is_one_class_found_by_files_replay_and_tune(broad_humps, tmp_path, monkeypatch):
    data, fs = broad_humps
    monkeypatch.setattr(registry, "_KINDS", {**registry._KINDS})  # the registration ends with the test

    @registry.register_controller
    class HalfIntegrator(tt.Integrator):
        """An integrator at half the tuned gain: a kind defined by the user, nowhere else."""

        KIND: ClassVar[str] = "half-integrator"
        TUNED: ClassVar[bool] = True

        @classmethod
        def design(cls, inputs):
            return cls(np.asarray(inputs.require("gain", cls.KIND)) / 2, n_inputs=inputs.n_axes)

        @classmethod
        def from_parameters(cls, parameters, *, delay, fs):
            registry.check_parameters(parameters, cls.KIND, ("gain",), ("leak",))
            return cls(parameters["gain"], parameters.get("leak", 1.0))

    replayed = replay_experiment(data, fs, 1, refine=False)
    assert "half-integrator" in replayed.rms
    np.testing.assert_allclose(replayed.controllers["half-integrator"].gain, replayed.integrator_gain / 2)
    assert "half-integrator" in tune_controllers(data, fs, 1, refine=False).scores()["rms"]
    loaded, _ = load_controller(save_controller(tmp_path / "h.json", HalfIntegrator(0.2), delay=1, fs=fs))
    assert type(loaded) is HalfIntegrator
    with pytest.raises(tt.ParameterError, match="is taken"):

        @registry.register_controller
        class Clash(tt.Integrator):
            KIND: ClassVar[str] = "integrator"


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda d: d.__setitem__("version", 2), r"version must be one of \[1\]"),
        (lambda d: d.__setitem__("kind", "pid"), "kind must be one of"),
        (lambda d: d.__setitem__("extra", 1), "unknown field"),
        (lambda d: d["parameters"].pop("gain"), "lack \\['gain'\\]"),
        (lambda d: d["parameters"].__setitem__("gian", 1), "unknown field"),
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
