"""Disturbance-aware references: the MPC tracks the attitude, thrust and body rates that fly
the trajectory in the acceleration it is given."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import LONG_S

import piwan_jax as pw
from piwan_jax.control import mpc_controller, types
from piwan_jax.loop import closed_loop as cl
from piwan_jax.model import nominal


def _points(name="lemniscate", t0=4.0, n=6, dt=0.02):
    traj = pw.trajectories.get(name)
    return traj, types.reference_points(traj, t0 + dt * jnp.arange(n))


def test_aware_equals_paper_without_a_disturbance_and_flies_a_ref_with_one():
    """``d = 0`` gives the paper's reference back; with any ``d`` the nominal model plus
    ``d`` reproduces the trajectory's acceleration exactly (float64)."""
    with jax.enable_x64(True):
        _, ref = _points()
        same = mpc_controller.disturbance_aware(ref, jnp.zeros(3))
        np.testing.assert_allclose(same.states, ref.states, atol=1e-12)
        np.testing.assert_allclose(same.inputs, ref.inputs, atol=1e-10)
        for d in ([1.8, 0.0, 0.0], [-0.7, 1.2, 0.4], [0.0, 0.0, -3.0]):
            d = jnp.asarray(d)
            aware = mpc_controller.disturbance_aware(ref, d)
            flown = jax.vmap(nominal.accel)(aware.states, aware.inputs) + d[None]
            np.testing.assert_allclose(flown, ref.accel, atol=1e-10)
            # Positions and velocities stay the trajectory's; the attitude is a unit quaternion.
            np.testing.assert_array_equal(aware.states[:, :3], ref.states[:, :3])
            np.testing.assert_array_equal(aware.states[:, 7:], ref.states[:, 7:])
            norms = jnp.linalg.norm(aware.states[:, nominal.QUAT], axis=-1)
            np.testing.assert_allclose(norms, 1.0, atol=1e-12)
            assert float(jnp.abs(aware.inputs[:, 0] - ref.inputs[:, 0]).max()) > 1e-3


def test_aware_body_rates_are_the_derivative_of_its_attitude():
    """``w = 2 vec(q* ⊗ q')`` of the aware attitude, ``q'`` by central differences in time
    (``d`` held, as the MPC holds it over the horizon)."""
    with jax.enable_x64(True):
        traj = pw.trajectories.get("warped_ellipse")
        d = jnp.array([1.5, -0.6, 0.3])
        h = 1e-5

        def aware_at(times):
            return mpc_controller.disturbance_aware(types.reference_points(traj, times), d)

        times = jnp.array([3.5, 6.0, 11.2])
        mid, up, down = aware_at(times), aware_at(times + h), aware_at(times - h)
        qdot = (up.states[:, nominal.QUAT] - down.states[:, nominal.QUAT]) / (2 * h)
        q = mid.states[:, nominal.QUAT]
        rates = 2.0 * jax.vmap(lambda a, b: nominal.quat_mul(nominal.quat_conj(a), b))(q, qdot)
        np.testing.assert_allclose(rates[:, 1:], mid.inputs[:, 1:], atol=1e-7)


def test_nom_mpc_flies_the_same_under_both_references(twin_plant):
    """Nom-MPC is given no disturbance, so both references are the same reference."""
    kw = dict(plant=twin_plant, seconds=LONG_S)
    aware = cl.track("nom", "circle", (5.0, 0.0), reference="aware", **kw)
    paper = cl.track("nom", "circle", (5.0, 0.0), reference="paper", **kw)
    np.testing.assert_allclose(aware.positions, paper.positions, atol=1e-5)


@pytest.mark.slow  # a comparison of two references (13 s), not an invariant
def test_dob_with_aware_references_beats_paper_references(twin_plant):
    """The observer's estimate is no longer fought by the MPC's own cost: in steady 5 m/s
    wind DOB-MPC on the unseen lemniscate_e tracks better with aware references (the paper's
    weights, Table II's setup: the stiff searched weights with the actuator model leave the
    reference less to do, 0.90x)."""
    kw = dict(plant=twin_plant, seconds=6.0, weights="paper")
    aware = cl.track("dob", "lemniscate_e", (5.0, 0.0), reference="aware", **kw)
    paper = cl.track("dob", "lemniscate_e", (5.0, 0.0), reference="paper", **kw)
    assert float(aware.rmse) < 0.75 * float(paper.rmse), (float(aware.rmse), float(paper.rmse))
    with pytest.raises(ValueError, match="unknown reference"):
        cl.track("dob", "circle", reference="wind-free", **kw)
