"""Learning through the closed loop: gradients against finite differences, batching, and a
tuning run that learns."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import stored_jit
from jax.flatten_util import ravel_pytree

import piwan_jax as pw
from piwan_jax.control import mpc_controller
from piwan_jax.learn import tuning
from piwan_jax.loop import scenarios


def _problem(dtype):
    plant = pw.plant.make("jax")
    # One step length in the MPC's line search: the same solver, a third of the graph to
    # compile (gradients through three trial rollouts compile for minutes on 2 cores).
    mpc = mpc_controller.default_mpc(plant, horizon=10, step_lengths=(1.0,))
    est = pw.estimators.disturbance.make("dob", gain=0.6, n_t=4)
    traj = pw.trajectories.anonymous(pw.trajectories.get("lemniscate"))
    start = tuning.hand_set(est)
    rng = np.random.default_rng(0)
    # A point off the defaults, so no gradient vanishes by symmetry.
    params = jax.tree.map(
        lambda a: jnp.asarray(np.asarray(a) + 0.2 * rng.standard_normal(a.shape), dtype), start
    )
    return plant, mpc, est, traj, params


@pytest.mark.slow  # float64 finite differences: the slow tier
def test_closed_loop_gradients_match_finite_differences_and_batch_by_vmap():
    """d(tracking error)/d(Q, R, Λ, window weights) through the plant, the DOB estimator,
    the MPC iteration and the scan, against central differences in float64; and the
    gradient of the vmapped batch loss is the mean of the per-episode gradients."""
    with jax.enable_x64(True):
        plant, mpc, est, traj, params = _problem(jnp.float64)
        kw = dict(steps=14, burn_in=2)
        winds = [pw.wind.constant(4.0, 1.0), pw.wind.constant(1.0, -2.0)]
        starts = (3.0, 7.5)
        flat, unravel = ravel_pytree(params)

        def pair(first, second):
            return scenarios.stack_scenarios(
                scenarios.scenario(traj, winds[i], t0=starts[i]) for i in (first, second)
            )

        # One compiled graph (a batch of two) for everything: an episode's own gradient is the
        # batch loss's over a batch holding that episode twice, the finite differences' values
        # come from the same graph, and the mixed batch is checked against the two.
        def loss(v, b):
            return tuning.batch_loss(unravel(v), plant, mpc, est, b, **kw)

        value_and_grad = stored_jit(jax.value_and_grad(loss), "test-tuning-grad")
        grads = [np.asarray(value_and_grad(flat, pair(i, i))[1]) for i in (0, 1)]
        eps = 1e-6
        # Position weights, a velocity weight, thrust and rate weights, each Λ, a window weight.
        for i in (0, 1, 7, 10, 11, 14, 15, 16, 18):
            e = jnp.zeros_like(flat).at[i].set(eps)
            up, down = (float(value_and_grad(v, pair(0, 0))[0]) for v in (flat + e, flat - e))
            fd = (up - down) / (2 * eps)
            assert abs(grads[0][i]) > 1e-9, i
            np.testing.assert_allclose(
                grads[0][i], fd, rtol=1e-3, atol=1e-3 * np.abs(grads[0]).max()
            )

        mixed = np.asarray(value_and_grad(flat, pair(0, 1))[1])
        np.testing.assert_allclose(mixed, (grads[0] + grads[1]) / 2, rtol=1e-9, atol=1e-14)


@pytest.mark.slow  # tuning to convergence: the slow tier
def test_tuning_learns_the_gain_a_weak_observer_needs():
    """DOB-MPC with Λ = 0.2 in steady 6 m/s wind under-corrects; tuning Λ alone raises it and
    lowers the closed-loop error on the training windows."""
    est = pw.estimators.disturbance.make("dob", gain=0.2)
    cfg = tuning.TuneConfig(
        steps=6,
        batch=2,
        window_seconds=1.5,
        burn_in_seconds=0.3,
        learning_rate=0.1,
        learn_weights=False,
        trajectories=("circle",),
        winds=((6.0, 0.0),),
    )
    plant = pw.plant.make("jax")
    mpc = mpc_controller.default_mpc(plant, horizon=10, step_lengths=(1.0,))
    params, history = tuning.tune("dob", cfg, plant=plant, mpc=mpc, estimator=est, progress=False)
    assert len(history) == 6 and all(np.isfinite(h["loss_m2"]) for h in history)
    assert float(params.gain[0]) > 0.3  # the wind is along x
    np.testing.assert_array_equal(params.log_q, np.zeros(10))  # not learned: untouched
    before, after = (
        tuning.flown_rmse(
            "dob", p, [("circle", (6.0, 0.0))], plant=plant, mpc=mpc, estimator=est, seconds=3.0
        )
        for p in (None, params)
    )
    assert after[0] < 0.9 * before[0]
