"""The plant's ``full`` aerodynamics: each term where its physics puts it, ``basic`` as it
was, both backends alike, bad names refused."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import piwan_jax as pw
from piwan_jax import cli
from piwan_jax.model import physics

BASIC = pw.model.vehicle.QuadParams()
FULL = pw.model.vehicle.QuadParams(aero="full")
LEVEL = jnp.array([1.0, 0.0, 0.0, 0.0])
HOVER = jnp.full(4, BASIC.rotor_hover)


def _wrench(params, v_air=(0.0, 0.0, 0.0), omega=(0.0, 0.0, 0.0), rotor=HOVER, drag_scale=1.0):
    """Force and torque in the body frame of a level vehicle flying ``v_air`` in still air."""
    f, t = physics.aero_wrench(
        params, LEVEL, jnp.asarray(v_air), jnp.asarray(omega), jnp.zeros(3), rotor,
        jnp.asarray(drag_scale),
    )  # fmt: skip
    return np.asarray(f), np.asarray(t)


def test_every_full_term_vanishes_at_hover_in_still_air_and_gradients_stay_finite():
    f, t = _wrench(FULL)
    np.testing.assert_array_equal(f, 0.0)
    np.testing.assert_array_equal(t, 0.0)
    # smooth at zero airspeed and at a stopped rotor: finite gradients
    grad = jax.jacfwd(lambda v: physics.aero_wrench(
        FULL, LEVEL, v, jnp.zeros(3), jnp.zeros(3), jnp.zeros(4), jnp.asarray(1.0)
    )[0])(jnp.zeros(3))  # fmt: skip
    assert np.all(np.isfinite(np.asarray(grad)))


def test_each_term_has_its_sign_and_scaling_law():
    m = FULL.mass
    # Straight forward flight: the planar drag is basic's, the new terms are lift and moment.
    for speed in (2.0, 4.0, 8.0):
        fb, tb = _wrench(BASIC, (speed, 0.0, 0.0))
        ff, tf = _wrench(FULL, (speed, 0.0, 0.0))
        np.testing.assert_allclose(ff[:2], fb[:2], rtol=1e-4)
        np.testing.assert_array_equal(tb, 0.0)
        # translational lift: up, 4 k_h v^2 (RotorPy's law, per rotor)
        np.testing.assert_allclose(ff[2], 4 * FULL.lift_coeff * speed**2, rtol=1e-5)
        # the rotors' drag at the hub height pitches the nose up (negative about body y),
        # h times that drag (the parasitic drag acts at the centre of mass: no moment)
        rotor_drag = -m * FULL.rotor_drag * speed
        np.testing.assert_allclose(tf[1], FULL.hub_height * rotor_drag, rtol=1e-4)
        assert tf[1] < 0 and abs(tf[0]) < 1e-7 and abs(tf[2]) < 1e-7
    ratio = _wrench(FULL, (8.0, 0.0, 0.0))[0][2] / _wrench(FULL, (4.0, 0.0, 0.0))[0][2]
    np.testing.assert_allclose(ratio, 4.0, rtol=1e-5)  # quadratic in the planar airspeed
    # Induced inflow: climbing loses thrust, descending gains it, linearly, and the loss
    # grows with rotor speed (sqrt of thrust), inflow_ratio times the planar coefficient.
    up, down = _wrench(FULL, (0, 0, 1.0))[0][2], _wrench(FULL, (0, 0, -1.0))[0][2]
    parasitic = 0.5 * FULL.air_density * FULL.cda[2]
    np.testing.assert_allclose(up + parasitic, -FULL.inflow_ratio * m * FULL.rotor_drag, rtol=1e-4)
    np.testing.assert_allclose(down, -up, rtol=1e-6)
    fast = _wrench(FULL, (0, 0, 1.0), rotor=4 * HOVER)[0][2] + parasitic
    np.testing.assert_allclose(fast / (up + parasitic), 2.0, rtol=1e-4)
    # A rotating vehicle: each rotor at its own airspeed, so a roll rate makes the rotors
    # on one side climb and the other descend; the inflow drag damps the roll.
    _, t = _wrench(FULL, omega=(2.0, 0.0, 0.0))
    assert t[0] < 0 and abs(t[1]) < 1e-7
    # drag_scale scales drag and moments, not the lift
    f1, t1 = _wrench(FULL, (6.0, 0.0, 0.0))
    f2, t2 = _wrench(FULL, (6.0, 0.0, 0.0), drag_scale=2.0)
    np.testing.assert_allclose(f2[0], 2 * f1[0], rtol=1e-6)
    np.testing.assert_allclose(f2[2], f1[2], rtol=1e-6)
    np.testing.assert_allclose(t2, 2 * t1, rtol=1e-6)


def test_basic_is_the_law_it_was(twin_plant):
    for v_air in ((3.0, -1.0, 0.5), (0.0, 0.0, 0.0), (-7.0, 2.0, -1.0)):
        f, t = physics.aero_wrench(
            BASIC, LEVEL, jnp.asarray(v_air), jnp.ones(3), jnp.zeros(3), HOVER, jnp.asarray(1.3)
        )
        old = physics.aero_force(BASIC, LEVEL, jnp.asarray(v_air), jnp.zeros(3), HOVER, 1.3)
        np.testing.assert_array_equal(f, old)
        np.testing.assert_array_equal(t, 0.0)
    assert pw.plant.make("jax", aero="basic").params == twin_plant.params
    assert pw.plant.make("jax").params.aero == "basic"


def test_full_flies_otherwise_than_basic(twin_plant):
    """``full`` is another plant than ``basic`` in the turbulence episode of test_plant.py
    (whose twin flight this shares); that MJX and the twin agree under ``full``, the default
    PID loop's, is test_rate_loop.py's test of the same episode."""
    traj = pw.trajectories.get("lemniscate")
    wind = pw.wind.dryden((5.0, 2.0, 0.0), sigma=1.0, seed=1)
    kw = dict(seconds=2.0, mass_scale=1.2, drag_scale=1.1)
    full = pw.closed_loop.fly(traj, wind, plant=pw.plant.make("jax", aero="full"), **kw)
    basic = pw.closed_loop.fly(traj, wind, plant=twin_plant, **kw)
    assert np.isfinite(np.asarray(full.positions)).all()
    assert float(jnp.abs(full.positions - basic.positions).max()) > 1e-3  # a different plant


def test_bad_aerodynamics_are_refused_with_one_line(capsys):
    with pytest.raises(ValueError, match="unknown aerodynamics 'nope'"):
        pw.plant.make("jax", aero="nope")
    with pytest.raises(ValueError, match="nominal backend has no aerodynamics"):
        pw.plant.make("nominal", aero="full")
    with pytest.raises(ValueError, match="hub_height must be non-negative"):
        pw.model.vehicle.QuadParams(aero="full", hub_height=-1.0).validate()
    assert cli.main(["track", "--backend", "nominal", "--aero", "full"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "needs the mjx or jax plant" in err[0]
    with pytest.raises(SystemExit):
        cli.main(["sweep", "--aero", "nope"])
    assert "invalid choice: 'nope'" in capsys.readouterr().err


def test_datasets_without_an_aero_key_read_as_basic():
    from piwan_jax.learn import collect
    from piwan_jax.learn import dataset as data

    old = data.Dataset(
        states=jnp.zeros((1, 2, 10)), inputs=jnp.zeros((1, 2, 4)), accel=jnp.zeros((1, 2, 3)),
        nominal=jnp.zeros((1, 2, 3)), wind=jnp.zeros((1, 2, 3)), episode_wind=jnp.zeros((1, 3)),
    )  # fmt: skip
    assert old.aero == "basic"
    from piwan_jax.model import checkpoint

    assert checkpoint.TrainedModel(params={}, norm=None, spec=None, meta="{}").aero == "basic"
    made = checkpoint.TrainedModel(params={}, norm=None, spec=None, meta='{"aero": "full"}')
    assert made.aero == "full"
    assert "aero" not in collect.CollectConfig().to_dict()  # old sidecars stay as they were
    assert collect.CollectConfig(aero="full", backend="jax").to_dict()["aero"] == "full"
    with pytest.raises(ValueError, match="aero must be one of"):
        collect.CollectConfig(aero="nope")
