"""A name becomes a controller once: every registered controller resolves, builds, flies and
records its spec (as optax's tests run every optimiser); each settings file is read once."""

import json
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import SHORT_S

import piwan_jax as pw
from piwan_jax import cli
from piwan_jax.base.notices import Notice
from piwan_jax.control import controllers, registry, settings_files
from piwan_jax.control.config import ControllerSettings
from piwan_jax.loop import closed_loop


def _resolve(name, plant, **fields):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Notice)  # the shipped root's own fallbacks
        return controllers.resolve(name, plant, **fields)


@pytest.mark.parametrize("name", registry.names())
def test_every_registered_controller_resolves_builds_and_records(name, twin_plant):
    """Resolving reads what its entry says; building reads nothing and is pure (the same
    spec, the same controller); the record is JSON and names each file it read."""
    spec = _resolve(name, twin_plant, actuator_model="best")
    entry = registry.entry(name)
    assert spec.entry is entry and spec.term is pw.control.mpc_controller.TERMS[entry.term]
    assert (spec.model is not None) == entry.network
    assert (spec.physics is not None) == (entry.reads == "physics")
    record = json.loads(json.dumps(spec.record()))
    assert record["controller"] == name and record["term"] == entry.term
    assert record["actuator_model_asked"] == "best"
    assert isinstance(record["actuator_model"], bool)
    for key, path in record["reads"].items():
        if not key.endswith("_sha256"):
            assert Path(path).exists() and record["reads"][f"{key}_sha256"]
    if entry.network or entry.reads is not None:
        assert record["reads"], name  # a controller that reads something says what
    one, two = controllers.build(spec, twin_plant), controllers.build(spec, twin_plant)
    flat = [np.asarray(a) for a in jax.tree.leaves(one)]
    assert all(np.array_equal(a, b) for a, b in zip(flat, jax.tree.leaves(two), strict=True))
    assert one.term is spec.term and one.actuated == spec.actuator_model
    if spec.scales is not None:  # the family's tuned weights, on the paper's
        paper = pw.control.mpc.Weights.paper()
        np.testing.assert_allclose(
            np.asarray(one.mpc.weights.q), np.asarray(paper.q) * np.asarray(spec.scales[0]),
            rtol=1e-6,
        )  # fmt: skip


@pytest.mark.slow  # every estimator kind's own graph (nine of them, ~15 s each cold)
@pytest.mark.parametrize("name", registry.names())
def test_every_registered_controller_flies_a_short_episode_and_carries_its_spec(name, twin_plant):
    result = closed_loop.track(name, "circle", (3.0, 0.0), plant=twin_plant, seconds=SHORT_S)
    assert np.isfinite(float(result.rmse)) and float(result.rmse) < 0.5
    assert int(result.fallbacks) == 0
    assert result.spec.name == name and result.spec.record()["controller"] == name
    # the spec flies as resolved: built from it by hand, the same episode
    ctrl = controllers.build(result.spec, twin_plant)
    batch = closed_loop.run(
        twin_plant, ctrl, [pw.loop.scenarios.scenario("circle", (3.0, 0.0))], seconds=SHORT_S
    )
    np.testing.assert_array_equal(np.asarray(batch.states[0]), np.asarray(result.states))


def test_a_name_resolves_once_and_the_settings_are_validated_once(tmp_path):
    with pytest.raises(ValueError, match="unknown controller 'nope'"):
        controllers.resolve("nope")
    with pytest.raises(ValueError, match="give settings= or reference=, not both"):
        controllers.resolve("nom", settings=ControllerSettings(), reference="paper")
    with pytest.raises(ValueError, match="unknown reference 'ahead'"):
        closed_loop.FlightSettings(reference="ahead")
    with pytest.raises(ValueError, match="carries its settings"):
        controllers.mpc_controller(controllers.resolve("nom"), weights="paper")
    # the flight's settings are the controller's too: one object for both
    flight = closed_loop.FlightSettings(actuator_model="on", sensing="mocap", seconds=1.0)
    assert isinstance(flight, ControllerSettings) and flight.profile_name == "mocap"
    spec = controllers.resolve("nom", settings=flight)
    assert spec.actuator_model is True and spec.profile == "mocap"
    # a fallback is a Notice, said and recorded in the spec
    with pytest.warns(Notice, match="the observer flies the settings of"):
        spec = controllers.resolve("dob", models_dir=tmp_path)
    assert len(spec.fallbacks) == 1 and "the observer flies" in spec.fallbacks[0]
    assert spec.record()["fallbacks"] == list(spec.fallbacks)
    # a settings file is written with its format and read back
    path = settings_files.write_controller(tmp_path / "dob.json", "dob", {"params": {"n_t": 4}})
    assert json.loads(path.read_text())["format"] == settings_files.FORMAT
    assert controllers.resolve("dob", models_dir=tmp_path).estimator().n_t == 4


def test_the_track_command_reads_each_settings_file_once(monkeypatch, capsys):
    """``piwan track --controller pi-wan-adaptive --actuator-model best``: the adaptation
    file, weights.json and (flown with the actuator model, its moment estimate at "best")
    moment.json once each, the model once, the registry's check at the edge."""
    reads, loads = [], []
    read, load = settings_files.read, pw.model.checkpoint.load_model
    monkeypatch.setattr(settings_files, "read", lambda p, *a: reads.append(str(p)) or read(p, *a))
    monkeypatch.setattr(
        pw.model.checkpoint, "load_model", lambda d: loads.append(str(d)) or load(d)
    )
    argv = ["track", "--controller", "pi-wan-adaptive", "--trajectory", "circle", "--wind",
            "3,0", "--seconds", str(SHORT_S), "--backend", "jax", "--actuator-model", "best",
            "--json"]  # fmt: skip
    assert cli.main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert sorted(reads) == sorted(set(reads)), reads
    # moment.json only where best flies the actuator model (the estimate lives in it)
    wanted = {"adaptation.json", "weights.json"} | (
        {"moment.json"} if out["actuator_model"] else set()
    )
    assert {Path(p).name for p in reads} == wanted
    assert len(loads) == 1
    assert out["spec"]["controller"] == "pi-wan-adaptive"
    assert out["actuator_model"] == out["spec"]["actuator_model"]
    assert out["spec"]["reads"]["settings"].endswith("adaptation.json")
