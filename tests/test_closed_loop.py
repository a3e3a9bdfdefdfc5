"""Closed loops: Nom-MPC on the plant, batching, recompilation and gradients."""

import numpy as np
import pytest

import piwan_jax as pw
from piwan_jax import closed_loop as cl


@pytest.mark.usefixtures("mjx_plant")
def test_nom_mpc_tracks_all_seven_in_still_air_and_wind_pushes_it_off(mjx_plant):
    names = pw.trajectories.names()
    trajs = [pw.trajectories.get(n) for n in names]
    winds = [pw.wind.still()] * len(names) + [pw.wind.constant(5.0, 0.0)] * len(names)
    # 10 s of each (half the episode, every shape already flown through): CI budget.
    result = cl.track_many("nom", trajs + trajs, winds, plant=mjx_plant, seconds=10.0)
    rmse = np.asarray(result.rmse)
    still, windy = rmse[: len(names)], rmse[len(names) :]
    # Still air: what is left is the rotor and parasitic drag the nominal model omits.
    assert np.all(still < 0.15), dict(zip(names, still.round(3), strict=True))
    assert np.all(windy > 2.0 * still)  # the paper's Nom-MPC row: wind pushes it off
    m = cl.default_mpc(mjx_plant)
    u = np.asarray(result.inputs)
    assert np.all(u >= np.asarray(m.bounds.lower)) and np.all(u <= np.asarray(m.bounds.upper))
    assert int(np.asarray(result.fallbacks).sum()) == 0


def test_nom_mpc_meets_five_cm_in_still_air_without_the_unmodelled_drag():
    """Issue 3's still-air bar (<= 5 cm on all seven), met once the plant's drag is removed:
    motor lag, the inner rate loop and the MPC's own approximation leave 0.4-1.7 cm (MJX,
    20 s), so the 10-14 cm with the design's drag are the drag the nominal model omits. The
    twin stands in for MJX here (they agree to 2e-7 m; see test_plant)."""
    import dataclasses

    params = dataclasses.replace(pw.plant.QuadParams(), rotor_drag=0.0, cda=(0.0, 0.0, 0.0))
    plant = pw.plant.make("jax", params)
    names = pw.trajectories.names()
    result = cl.track_many(
        "nom", [pw.trajectories.get(n) for n in names], [pw.wind.still()] * len(names), plant=plant
    )
    rmse = np.asarray(result.rmse)
    assert np.all(rmse <= 0.05), dict(zip(names, rmse.round(4), strict=True))
    assert int(np.asarray(result.fallbacks).sum()) == 0


def test_vmapped_closed_loops_equal_individual_runs(twin_plant):
    trajs = [pw.trajectories.get("circle"), pw.trajectories.get("lemniscate_e")]
    winds = [pw.wind.dryden((3.0, -1.0, 0.0), 0.8, seed=3), pw.wind.constant(0.0, 4.0)]
    batch = cl.track_many(
        "nom", trajs, winds, plant=twin_plant, mass_scales=[1.0, 1.2], seconds=1.0
    )
    for i, (traj, wind, mass) in enumerate(zip(trajs, winds, [1.0, 1.2], strict=True)):
        one = cl.track("nom", traj, wind, plant=twin_plant, mass_scale=mass, seconds=1.0)
        np.testing.assert_allclose(batch.states[i], one.states, atol=1e-5)
        np.testing.assert_allclose(batch.rmse[i], one.rmse, rtol=1e-5)


def test_second_call_with_new_data_does_not_recompile(twin_plant):
    kw = dict(plant=twin_plant, seconds=0.5)
    cl.track("nom", pw.trajectories.get("circle"), pw.wind.constant(1.0, 0.0), **kw)
    size = cl._track_jit._cache_size()
    cl.track(
        "nom",
        pw.trajectories.get("spiral"),
        pw.wind.dryden((2.0, 1.0, 0.0), 0.5, 7),
        mass_scale=1.1,
        drag_scale=0.8,
        mpc=cl.default_mpc(twin_plant),
        **kw,
    )
    assert cl._track_jit._cache_size() == size


# The closed-loop gradient against finite differences (MPC weights, Λ, window weights)
# lives in test_tuning.py.


def test_track_rejects_bad_arguments(twin_plant):
    traj = pw.trajectories.get("circle")
    with pytest.raises(ValueError, match="unknown controller"):
        cl.track("pid", traj, plant=twin_plant)
    with pytest.raises(ValueError, match="correction"):
        cl.track("nom", traj, plant=twin_plant, correction=[1.0, np.nan, 0.0])
    with pytest.raises(ValueError, match="trajectories and winds"):
        cl.track_many("nom", [traj], [], plant=twin_plant)


@pytest.mark.parametrize("mpc_dt", [0.02, 0.04, 0.05])
def test_reference_schedule_equals_the_horizon_reference(mpc_dt):
    """The closed loop's precomputed reference (MPC step a multiple of the control period)
    and its per-step fallback (0.05 s over 0.02 s) both give what each step's own horizon
    evaluation gives."""
    import jax
    import jax.numpy as jnp

    traj = pw.trajectories.anonymous(pw.trajectories.get("lemniscate_t"))
    m = pw.mpc.make(horizon=8, dt=mpc_dt)
    at = jax.jit(cl.reference_schedule(traj, m, 1.5, 0.02, 40))
    for k in (0, 7, 39):
        x_ref, u_ref = at(jnp.asarray(k))
        want_x, want_u = cl.horizon_reference(traj, m, 1.5 + 0.02 * k)
        assert x_ref.shape == (9, 10) and u_ref.shape == (8, 4)
        np.testing.assert_allclose(x_ref, want_x, atol=2e-5)
        np.testing.assert_allclose(u_ref, want_u, atol=2e-4)
