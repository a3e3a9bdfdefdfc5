"""The registry of named controllers: one entry per controller, read by every caller."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import LONG_S

import piwan_jax as pw
from piwan_jax import cli
from piwan_jax.base import defaults
from piwan_jax.control import controllers, layout, mpc_controller, registry
from piwan_jax.estimators import disturbance
from piwan_jax.evaluation import tracking

NAME = "test-stiff-dob"  # a test-only variant: the observer at twice the paper's gain


def _stiff_observer(req: registry.Request):
    # its own code: everything else (lookup, term, sweeps, the command) is the registry's
    return disturbance.make("dob", gain=2.0 * jnp.asarray(req.gain), every=req.every)


@pytest.fixture
def stiff():
    entry = registry.register(registry.Entry(NAME, _stiff_observer))
    yield entry
    registry.unregister(NAME)


def test_the_shipped_entries_are_the_shipped_names_and_name_their_terms():
    assert registry.names() == defaults.CONTROLLERS
    assert set(registry.TERM_NAMES) == set(mpc_controller.TERMS)
    assert {n for n in registry.names() if registry.term_of(n) != "held"} == {
        "physics-dob", defaults.PHYSICS_VARIANT, "oracle",
    }  # fmt: skip
    assert [n for n in registry.names() if registry.entry(n).network] == [
        *defaults.VARIANTS, *defaults.DERIVED,
    ]  # fmt: skip
    assert registry.entry("pi-wan-adaptive").model == "pi-wan"
    oracle = controllers.mpc_controller("oracle", actuator_model="off")
    assert oracle.extra_fields == ("truth",) and controllers.mpc_controller().extra_fields == ()
    actuated = controllers.mpc_controller("oracle", actuator_model="on")
    assert actuated.extra_fields == ("truth", "actuators")


def test_bad_entries_are_refused_with_what_to_fix():
    with pytest.raises(ValueError, match="unknown term 'lidar'"):
        registry.Entry("x", _stiff_observer, term="lidar")
    with pytest.raises(ValueError, match="non-empty word"):
        registry.Entry("a/b", _stiff_observer)
    with pytest.raises(ValueError, match="registered already"):
        registry.register(registry.Entry("dob", _stiff_observer))
    with pytest.raises(ValueError, match="ships with the package"):
        registry.unregister("dob")
    with pytest.raises(ValueError, match="unknown controller 'test-stiff-dob'"):
        registry.check(NAME)


def test_a_registered_variant_flies_through_track_a_sweep_and_the_command(
    stiff, twin_plant, capsys
):
    # a name of the user's has no row in weights.json's actuator table, so the default
    # ("best") flies it without the actuator model, as the command below does; dob is
    # compared at the same setting
    kw = dict(plant=twin_plant, seconds=LONG_S, actuator_model="off")
    assert (
        not controllers.resolve(NAME).actuator_model and controllers.resolve("dob").actuator_model
    )
    mine = pw.closed_loop.track(NAME, "warped_ellipse", (5.0, 0.0), **kw)
    # the same episode as the observer given that estimator by hand
    by_hand = _stiff_observer(registry.Request(controllers.resolve("dob")))
    dob = pw.closed_loop.track("dob", "warped_ellipse", (5.0, 0.0), estimator=by_hand, **kw)
    np.testing.assert_array_equal(np.asarray(mine.states), np.asarray(dob.states))
    # the gain it was given counts (the paper's observer: test_sensing's graph, shared)
    plain = pw.closed_loop.track(
        "dob", "warped_ellipse", (5.0, 0.0), estimator=disturbance.make("dob"), **kw
    )
    assert float(mine.rmse) != float(plain.rmse)
    sweep = tracking.wind_sweep(
        (NAME,), trajectory_names=("warped_ellipse",), wind_x=(5.0,), wind_y=(0.0,),
        progress=False, **kw,
    )  # fmt: skip
    assert np.asarray(sweep["rmse"][NAME]).shape == (1, 1, 1)
    np.testing.assert_allclose(np.asarray(sweep["rmse"][NAME]).ravel(), float(mine.rmse), 1e-6)
    argv = ["track", "--controller", NAME, "--backend", "jax", "--trajectory", "warped_ellipse",
            "--wind", "5,0", "--seconds", str(LONG_S), "--json"]  # fmt: skip
    assert cli.main(argv) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["controller"] == NAME
    np.testing.assert_allclose(out["rmse"], float(mine.rmse), rtol=1e-6)


def test_sources_name_what_each_controller_reads_with_its_checksum(tmp_path):
    """``ControllerSpec.sources``: the model directory a learned name resolves to and its checksum,
    the coefficients file (and remainder) of the physics controllers, a settings file, and
    nothing for the controllers that read none; the checksum follows the files' bytes."""
    import shutil

    from piwan_jax.base import io

    def sources(name, root=None, profile="ideal", aero="basic", rate_loop=None):
        spec = controllers.resolve(
            name, aero=aero, rate_loop=rate_loop, models_dir=root, sensing=profile, weights="paper"
        )
        return spec.sources()

    root = layout.shipped_root()
    found = sources("pi-wan", root, "ideal", "basic", "pid")
    assert found["model"] == str(root / "pid" / "pi-wan")
    assert found["model_sha256"] == io.digest(root / "pid" / "pi-wan")
    assert sources("nom", root) == {} and sources("oracle", root) == {}
    assert sources("dob", root)["settings"] == str(root / "dob.json")
    pwp = sources("pi-wan-physics", root, "ideal", "basic", "pid")
    assert pwp["coefficients"] == str(root / "physics-dob.json")
    assert pwp["model"] == str(root / "pid" / "pi-wan-physics")
    mine = tmp_path / "pi-wan"
    shutil.copytree(root / "pid" / "pi-wan", mine)
    assert sources(str(mine))["model_sha256"] == found["model_sha256"]
    (mine / "model.json").write_text((mine / "model.json").read_text() + " ")
    assert sources(str(mine))["model_sha256"] != found["model_sha256"]
    with pytest.raises(ValueError, match="nothing at"):
        io.digest(tmp_path / "absent")
