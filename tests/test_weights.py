"""The MPC weights tuned per controller family (``checkpoints/weights.json``), the actuator
model's per-controller better setting, and how every flight reads them."""

import json

import numpy as np
import pytest

import piwan_jax as pw
from piwan_jax.control import controllers, mpc_controller
from piwan_jax.control import mpc as mpc_lib
from piwan_jax.learn import tuning
from piwan_jax.loop import closed_loop as cl
from piwan_jax.model import dynamics


def _root(tmp_path, q_off=2.0, q_on=3.0):
    """A checkpoint root whose weights.json tunes the held family only."""
    record = {
        "format": 1,
        "families": {
            "held": {
                "off": {"params": {"q_scale": [q_off] * 10, "r_scale": [0.5] * 4}},
                "on": {"params": {"q_scale": [q_on] * 10, "r_scale": [0.25] * 4}},
            }
        },
        "actuator_model": {
            "basic": {"dob": {"off": 0.05, "on": 0.04, "best": "on"},
                      "nom": {"off": 0.30, "on": 0.31, "best": "off"}},
            "full": {"nom": {"off": 0.50, "on": 0.40, "best": "on"}},
        },
    }  # fmt: skip
    (tmp_path / "weights.json").write_text(json.dumps(record))
    return tmp_path


def _scales(name, actuator_model, root):
    return controllers.resolve(name, models_dir=root, actuator_model=actuator_model).scales


def _best(name, root, aero="basic"):
    return controllers.resolve(name, aero=aero, models_dir=root, actuator_model="best")


def test_a_family_flies_its_tuned_weights_for_its_actuator_setting(tmp_path, twin_plant):
    root = _root(tmp_path)
    paper = mpc_lib.Weights.paper()
    assert _scales("dob", "off", root) == ((2.0,) * 10, (0.5,) * 4)
    # one set per family: every held-estimate controller reads the held family's
    assert _scales("nom", "on", root) == ((3.0,) * 10, (0.25,) * 4)
    assert _scales("physics-dob", "off", root) is None  # none tuned: the paper's
    assert _scales("dob", "off", tmp_path / "elsewhere") is None

    def weights(**kw):
        ctrl = controllers.mpc_controller("dob", twin_plant, models_dir=root, **kw)
        return ctrl.mpc.weights, ctrl.mpc.dynamics

    w, dyn = weights(actuator_model="off")
    np.testing.assert_allclose(w.q, 2.0 * np.asarray(paper.q))
    np.testing.assert_allclose(w.qf, 2.0 * np.asarray(paper.q))
    np.testing.assert_allclose(w.r, 0.5 * np.asarray(paper.r))
    w, dyn = weights(actuator_model="on")
    assert isinstance(dyn, dynamics.ActuatedDynamics)
    np.testing.assert_allclose(w.q, 3.0 * np.asarray(paper.q))
    np.testing.assert_allclose(weights(weights="paper")[0].q, paper.q)
    mine = mpc_lib.Weights.scaled(np.full(10, 4.0), np.ones(4))
    np.testing.assert_allclose(weights(weights=mine)[0].q, 4.0 * np.asarray(paper.q))
    # a given optimiser keeps its own weights
    given = mpc_controller.default_mpc(twin_plant)
    ctrl = controllers.mpc_controller("dob", twin_plant, mpc=given, models_dir=root)
    np.testing.assert_allclose(ctrl.mpc.weights.q, paper.q)
    # the traced form (tuning's) equals the host one
    traced = mpc_lib.Weights.scaled(pw.base.pytrees.array(np.full(10, 2.0)), np.full(4, 0.5))
    np.testing.assert_allclose(traced.q, weights(actuator_model="off")[0].q)


def test_a_controller_searched_alone_flies_its_own_weights_over_its_family_s(tmp_path):
    from piwan_jax.control import settings_files

    record = json.loads((_root(tmp_path) / "weights.json").read_text())
    own = {"on": {"params": {"q_scale": [5.0] * 10, "r_scale": [0.1] * 4}}}
    record["controllers"] = {"pi-wan-adaptive": own}

    def scales(name, on):
        return settings_files.family_scales(record, "held", on, "w.json", controller=name)

    assert scales("pi-wan-adaptive", True) == ((5.0,) * 10, (0.1,) * 4)
    # its other setting has none of its own: the family's; the family's members keep theirs
    assert scales("pi-wan-adaptive", False) == ((2.0,) * 10, (0.5,) * 4)
    assert scales("dob", True) == ((3.0,) * 10, (0.25,) * 4)
    own["on"]["params"]["r_scale"] = [0.1] * 3
    with pytest.raises(ValueError, match="the pi-wan-adaptive weights need 10 positive"):
        scales("pi-wan-adaptive", True)
    # resolve passes the controller's name: dob's spec reads no other controller's weights
    record["controllers"] = {"dob": {"off": {"params": {"q_scale": [7.0] * 10,
                                                        "r_scale": [1.0] * 4}}}}  # fmt: skip
    (tmp_path / "weights.json").write_text(json.dumps(record))
    assert _scales("dob", "off", tmp_path) == ((7.0,) * 10, (1.0,) * 4)
    assert _scales("nom", "off", tmp_path) == ((2.0,) * 10, (0.5,) * 4)


def test_bad_weights_and_actuator_settings_are_refused_at_the_boundary(tmp_path, twin_plant):
    with pytest.raises(ValueError, match="weights must be one of tuned, paper"):
        controllers.mpc_controller("nom", twin_plant, weights="tight")
    with pytest.raises(ValueError, match="weights must be one of"):
        cl.FlightSettings(weights="tight")
    with pytest.raises(ValueError, match="actuator_model must be one of off, on, best"):
        cl.FlightSettings(actuator_model="sometimes")
    bad = {"families": {"held": {"off": {"params": {"q_scale": [1.0] * 9, "r_scale": [1] * 4}}}}}
    (tmp_path / "weights.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="10 positive q_scale and 4 positive r_scale"):
        _scales("nom", "off", tmp_path)
    (tmp_path / "weights.json").write_text("{not json")
    with pytest.raises(ValueError, match="cannot read tuned MPC weights"):
        _scales("nom", "off", tmp_path)
    (tmp_path / "weights.json").write_text(json.dumps({"format": 2}))
    with pytest.raises(ValueError, match="has format 2; this piwan_jax reads format 1"):
        _scales("nom", "off", tmp_path)


def test_best_is_each_controllers_better_setting_on_the_training_cells(tmp_path):
    root = _root(tmp_path)
    assert _best("dob", root).actuator_model is True
    assert _best("nom", root).actuator_model is False
    assert _best("oracle", root).actuator_model is False  # no entry: off
    # one table per plant law, the basic plant's where a law has none
    assert _best("nom", root, aero="full").actuator_model is True
    assert _best("dob", root, aero="full").actuator_model is False
    assert _best("dob", root, aero="other").actuator_model is True
    # the one spelling; True/False kept one release, with a DeprecationWarning
    resolve = lambda v: controllers.resolve("dob", models_dir=root, actuator_model=v)  # noqa: E731
    assert [resolve(v).actuator_model for v in ("on", "off", "best")] == [True, False, True]
    for flag in (True, False):
        with pytest.warns(DeprecationWarning, match=f"actuator_model={flag} is deprecated"):
            assert resolve(flag).actuator_model is flag
    with pytest.raises(ValueError, match="one of off, on, best"):
        resolve("both")
    from piwan_jax.evaluation import tracking

    settings = cl.FlightSettings(actuator_model="best", models_dir=root)
    flown = {n: {"spec": _best(n, root)} for n in ("nom", "dob")}
    assert tracking.actuator_record(settings, flown) == {"nom": False, "dob": True}
    assert tracking.actuator_record(cl.FlightSettings(actuator_model="on"), flown) is True


def test_the_command_takes_on_off_best_and_the_weights():
    from piwan_jax.cli import build_parser
    from piwan_jax.cli.common import _actuator_flag

    parser = build_parser()
    parse = lambda *a: parser.parse_args(["track", "--backend", "jax", *a])  # noqa: E731
    assert parse().actuator_model == "best" and parse().weights == "tuned"
    assert parse("--actuator-model").actuator_model == "on"
    assert parse("--actuator-model", "on").actuator_model == "on"
    assert parse("--actuator-model", "off").actuator_model == "off"
    best = parse("--actuator-model", "best", "--weights", "paper")
    assert best.actuator_model == "best" and best.weights == "paper"
    assert _actuator_flag(best) == " --weights paper"  # best is the default: not repeated
    assert _actuator_flag(parse("--actuator-model")) == " --actuator-model"
    assert _actuator_flag(parse("--actuator-model", "off")) == " --actuator-model off"
    # the paper's setup flies without the actuator model unless asked
    assert parser.parse_args(["reproduce"]).actuator_model == "off"
    with pytest.raises(SystemExit):
        parse("--actuator-model", "sometimes")
    # the paper's reproduction flies the paper's weights: no --weights there
    with pytest.raises(SystemExit):
        parser.parse_args(["reproduce", "--weights", "tuned"])
    for command in ("demo", "sweep", "evaluate"):
        assert parser.parse_args([command]).weights == "tuned"


def test_tuning_flies_its_loss_through_the_actuator_model_when_asked(twin_plant):
    """``TuneConfig.actuator_model`` reaches the compiled step and the loss's controller."""
    cfg = tuning.TuneConfig(steps=1, learn_gain=False, actuator_model=True)
    assert tuning._Step.of(cfg, "dob").actuator_model is True
    est = controllers.make_estimator("dob")
    mpc = mpc_controller.default_mpc(twin_plant)
    params = tuning.hand_set(est)
    on = tuning.controller(params, twin_plant, mpc, est, name="dob", actuator_model=True)
    off = tuning.controller(params, twin_plant, mpc, est, name="dob")
    assert isinstance(on.mpc.dynamics, dynamics.ActuatedDynamics)
    assert not isinstance(off.mpc.dynamics, dynamics.ActuatedDynamics)
    np.testing.assert_allclose(on.mpc.weights.q, mpc.weights.q)  # log-scales of zero


def test_a_law_where_no_searched_weight_held_keeps_the_weights_of_before(tmp_path):
    root = _root(tmp_path)
    record = json.loads((root / "weights.json").read_text())
    before = {"params": {"q_scale": [1.5] * 10, "r_scale": [0.9] * 4}}
    record["laws"] = {"full": {"dob": {"off": before}}}
    (root / "weights.json").write_text(json.dumps(record))

    def scales(aero, setting, name="dob"):
        return controllers.resolve(name, aero=aero, models_dir=root, actuator_model=setting).scales

    assert scales("full", "off") == ((1.5,) * 10, (0.9,) * 4)
    assert scales("basic", "off") == ((2.0,) * 10, (0.5,) * 4)  # the basic plant's search
    assert scales("full", "on") == ((3.0,) * 10, (0.25,) * 4)  # the law keeps only its "off"
    assert scales("full", "off", "nom") == ((2.0,) * 10, (0.5,) * 4)  # and only for dob
