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
