"""The shooting MPC: convergence, bounds, warm start, optimality and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import stored_jit

import piwan_jax as pw
from piwan_jax.control import mpc as mpc_lib
from piwan_jax.model import dynamics, nominal

HOVER = (0.0, 0.0, 1.5)


def _hover_problem(m):
    x_ref = jnp.tile(nominal.hover_state(HOVER), (m.horizon + 1, 1))
    u_ref = jnp.tile(nominal.hover_input(), (m.horizon, 1))
    return x_ref, u_ref


def _hover_trajectory():
    return pw.trajectories.custom(lambda t: jnp.array(HOVER) + 0.0 * t, duration=4.0)


def _around_the_model(m, x0, seconds=None):
    """The MPC closed around its own model: the nominal plant backend, started at ``x0``."""
    traj = _hover_trajectory()
    offset = np.asarray(x0) - np.asarray(traj.reference(0.0)[0])
    return pw.closed_loop.track(
        "nom", traj, plant=pw.plant.make("nominal"), mpc=m, x0_offset=offset, seconds=seconds
    )


def test_hover_from_offset_converges_within_bounds():
    m = mpc_lib.make()
    x0 = nominal.hover_state((0.5, 0.0, 1.0))
    result = _around_the_model(m, x0)
    final = np.asarray(result.states[-1])
    assert np.linalg.norm(final[:3] - np.array(HOVER)) < 0.01
    assert np.linalg.norm(final[7:]) < 0.02
    assert np.all(np.asarray(result.inputs) >= np.asarray(m.bounds.lower))
    assert np.all(np.asarray(result.inputs) <= np.asarray(m.bounds.upper))
    err = np.linalg.norm(np.asarray(result.positions - result.references), axis=1)
    assert err[0] == pytest.approx(np.hypot(0.5, 0.5), rel=1e-5)
    assert err[50] < 0.5 * err[0]  # well on its way after 1 s
    assert int(result.fallbacks) == 0


def test_tight_bounds_are_respected_when_active():
    m = mpc_lib.make(thrust_max=11.0, rate_max=0.5)
    x0 = nominal.hover_state((1.0, -1.0, 0.5))
    result = _around_the_model(m, x0, seconds=2.0)
    u = np.asarray(result.inputs)
    assert np.all(u >= np.asarray(m.bounds.lower)) and np.all(u <= np.asarray(m.bounds.upper))
    # The bounds bite (otherwise this test would not test them): thrust and rates saturate.
    assert np.isclose(u[:, 0].max(), 11.0)
    assert np.isclose(np.abs(u[:, 1:]).max(), 0.5)


def test_iterations_never_raise_the_cost_and_reach_a_kkt_point():
    """Many iterations from hover inputs converge to a point satisfying the box-constrained
    first-order conditions of the single-shooting problem (checked with ``jax.grad``)."""
    with jax.enable_x64(True):
        _check_kkt()


def _check_kkt():
    m = mpc_lib.make(thrust_max=12.0, rate_max=1.0)
    x0 = nominal.hover_state((0.6, 0.3, 1.1))
    x_ref, u_ref = _hover_problem(m)
    start = mpc_lib.rollout(m, x0, u_ref)
    costs = [float(mpc_lib.cost(m, start, u_ref, x_ref, u_ref))]
    for iters in (1, 2, 4, 8, 30):
        sol = mpc_lib.solve(m.replace(iterations=iters), x0, x_ref, u_ref, u_ref)
        costs.append(float(sol.cost))
    assert all(b <= a + 1e-6 for a, b in zip(costs, costs[1:], strict=False))
    assert costs[-1] < costs[0] - 1.0
    assert costs[-2] - costs[-1] < 1e-3 * costs[-1]  # converged

    def objective(inputs):
        states = mpc_lib.rollout(m, x0, inputs)
        return mpc_lib.cost(m, states, inputs, x_ref, u_ref)

    u = sol.inputs
    g = np.asarray(jax.grad(objective)(u))
    lo, hi = np.asarray(m.bounds.lower), np.asarray(m.bounds.upper)
    at_lo = np.isclose(np.asarray(u), lo)
    at_hi = np.isclose(np.asarray(u), hi)
    free = ~(at_lo | at_hi)
    assert at_lo.any() or at_hi.any()  # the problem is constrained
    scale = np.abs(g).max()
    assert np.abs(g[free]).max() < 1e-4 * scale
    assert np.all(g[at_lo] > -1e-4 * scale)  # pushing further down would not help
    assert np.all(g[at_hi] < 1e-4 * scale)
    assert objective(u) == pytest.approx(float(sol.cost), rel=1e-10)


def _horizon_reference(trajectory, m, t):
    """Reference states ``(H + 1, 10)`` and inputs ``(H, 4)`` over the horizon from ``t``."""
    x_ref, u_ref = jax.vmap(trajectory.reference)(t + m.dt * jnp.arange(m.horizon + 1))
    return x_ref, u_ref[:-1]


def test_warm_start_beats_cold_start_at_equal_iterations():
    m = mpc_lib.make()
    traj = pw.trajectories.anonymous(pw.trajectories.get("lemniscate"))
    hover = jnp.tile(nominal.hover_input(), (m.horizon, 1))

    @jax.jit
    def compare(k, x, state):
        """One closed-loop step at step k: the warm and the cold solve of the same problem."""
        x_ref, u_ref = _horizon_reference(traj, m, k * m.dt)
        warm = mpc_lib.solve(m, x, x_ref, u_ref, mpc_lib.shift(state.inputs))
        cold = mpc_lib.solve(m, x, x_ref, u_ref, hover)
        return nominal.step(x, warm.inputs[0], m.dt), warm, warm.cost, cold.cost

    x = traj.reference(0.0)[0]
    x_ref, u_ref = _horizon_reference(traj, m, 0.0)
    state = mpc_lib.solve(m, x, x_ref, u_ref, u_ref)
    x = nominal.step(x, state.inputs[0], m.dt)
    warm_costs, cold_costs = [], []
    for k in range(1, 150):
        x, state, warm, cold = compare(k, x, state)
        warm_costs.append(float(warm))
        cold_costs.append(float(cold))
    warm_costs, cold_costs = np.array(warm_costs), np.array(cold_costs)
    assert np.all(warm_costs <= cold_costs + 1e-4)
    assert np.mean(warm_costs) < 0.9 * np.mean(cold_costs)


def test_shift_interpolates_and_drops_the_first_input():
    u = jnp.arange(20.0)[:, None] * jnp.ones((1, 4))
    np.testing.assert_allclose(mpc_lib.shift(u)[:, 0], np.r_[np.arange(1.0, 20.0), 19.0])
    np.testing.assert_allclose(mpc_lib.shift(u, 0.4)[:3, 0], [0.4, 1.4, 2.4], rtol=1e-6)
    np.testing.assert_allclose(mpc_lib.shift(u, 0.4)[-1, 0], 19.0)


def test_non_finite_solution_falls_back_to_the_warm_start():
    m = mpc_lib.make()
    x_ref, u_ref = _hover_problem(m)
    x = nominal.hover_state(HOVER).at[7].set(jnp.nan)  # a diverged state estimate
    state = mpc_lib.init(m, nominal.hover_state(HOVER), u_ref)
    u, new = mpc_lib.update(m, state, x, x_ref, u_ref)
    assert np.all(np.isfinite(np.asarray(u)))
    assert int(new.fallbacks) == 1
    np.testing.assert_allclose(np.asarray(u), np.asarray(u_ref[0]))


def test_after_a_fallback_inputs_and_states_are_shifted_together():
    """A fallback keeps the last good solution, shifted: inputs *and* predicted states move
    on by the same step, and the cost says unknown (inf) instead of a stale number."""
    m = mpc_lib.make()
    x_ref, u_ref = _hover_problem(m)
    x0 = nominal.hover_state((0.3, -0.2, 1.2))
    _, good = mpc_lib.update(m, mpc_lib.init(m, x0, u_ref), x0, x_ref, u_ref)
    bad_x = x0.at[7].set(jnp.nan)
    for steps in (1.0, 0.5):
        _, after = mpc_lib.update(m, good, bad_x, x_ref, u_ref, steps=steps)
        assert int(after.fallbacks) == int(good.fallbacks) + 1
        np.testing.assert_allclose(after.inputs, mpc_lib.shift(good.inputs, steps), atol=1e-6)
        np.testing.assert_allclose(after.states, mpc_lib.shift(good.states, steps), atol=1e-6)
        assert np.isinf(float(after.cost)) and np.isfinite(float(good.cost))


def test_pluggable_dynamics_and_disturbance_term():
    """A constant disturbance acceleration given to the model is compensated: the solved
    thrust direction leans against it, as a user's own model function would."""
    m = mpc_lib.make(iterations=10)
    x0 = nominal.hover_state(HOVER)
    x_ref, u_ref = _hover_problem(m)
    push = jnp.array([2.0, 0.0, 0.0])
    sol = mpc_lib.solve(m, x0, x_ref, u_ref, u_ref, push)
    # Leaning against +x means a negative pitch-axis... the thrust vector must tilt to -x:
    # the first rates rotate about body y with a negative sign.
    assert float(sol.inputs[0, 2]) < -0.05
    # A user's model (linearised by jacfwd, where the nominal one uses its written-out
    # Jacobians): the nominal model written out by hand gives the same solution.
    mine = mpc_lib.make(
        lambda x, u, p: nominal.rk4(lambda x, u: nominal.xdot(x, u).at[nominal.VEL].add(p), m.dt)(
            x, u
        ),
        iterations=10,
    )
    sol_mine = mpc_lib.solve(mine, x0, x_ref, u_ref, u_ref, push)
    np.testing.assert_allclose(sol_mine.inputs, sol.inputs, atol=1e-5)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(horizon=0),
        dict(iterations=0),
        dict(dt=-0.1),
        dict(step_lengths=(2.0,)),
        dict(rate_max=0),
    ],
)
def test_bad_settings_are_refused(kwargs):
    with pytest.raises(ValueError):
        mpc_lib.make(**kwargs)


def _batch_of_problems(m, n: int, seed: int = 0):
    """``n`` problems from scattered starts towards a moving hover point, batch-major."""
    rng = np.random.default_rng(seed)
    x0 = np.tile(np.asarray(nominal.hover_state(HOVER)), (n, 1))
    x0[:, :3] += rng.uniform(-1.5, 1.5, (n, 3))
    x0[:, 7:] += rng.uniform(-2.0, 2.0, (n, 3))
    q = np.array([1.0, 0.0, 0.0, 0.0]) + rng.uniform(-0.2, 0.2, (n, 4))
    x0[:, 3:7] = q / np.linalg.norm(q, axis=1, keepdims=True)
    x_ref, u_ref = _hover_problem(m)
    drift = np.linspace(0.0, 1.0, m.horizon + 1)[:, None] * rng.uniform(-1, 1, (n, 1, 3))
    x_ref = np.tile(np.asarray(x_ref), (n, 1, 1))
    x_ref[:, :, :3] += drift
    return jnp.asarray(x0), jnp.asarray(x_ref), jnp.tile(u_ref, (n, 1, 1))


def _closed_around(m, update, x0, x_ref, u_ref, p, steps=4):
    """A few control steps of ``update`` around the model: ``(inputs (B, steps, 4), state)``."""
    ((u, state),) = _step_by_step(m, (update,), x0, x_ref, u_ref, p, steps)
    return u, state


def _step_by_step(m, updates, x0, x_ref, u_ref, p, steps=4):
    """A few control steps around the model, flown by the first of ``updates`` (vmapped or
    batch-minor); every update solves each step from the same warm start and state, so the
    layouts are compared step by step: ``[(inputs (B, steps, 4), last state)]`` per update.
    (Chained separately, two float32 roundings of one problem may take an active-set near-tie
    apart a few steps on; a legacy-emitter build of XLA did so at 6e-8 of state difference.)"""
    state = jax.vmap(lambda x, u, pk: mpc_lib.init(m, x, u, pk))(x0, u_ref, p)
    x, us, last = x0, [[] for _ in updates], [None] * len(updates)
    staged = mpc_lib.is_staged(m)
    for _ in range(steps):
        for i, update in enumerate(updates):
            u, last[i] = update(m, state, x, x_ref, u_ref, p)
            us[i].append(u)
        state = last[0]
        x = jax.vmap(
            lambda x, u, pk: m.dynamics(x, u, jax.tree.map(lambda a: a[0], pk) if staged else pk)
        )(x, us[0][-1], p)
    return [(jnp.stack(u, axis=1), s) for u, s in zip(us, last, strict=True)]


def _vmapped(m, state, x, x_ref, u_ref, p):
    return jax.vmap(lambda s, x, xr, ur, pk: mpc_lib.update(m, s, x, xr, ur, pk))(
        state, x, x_ref, u_ref, p
    )


def _user_model(dt):
    """A model without ``batch_minor`` or ``jacobians`` (a user's function with linear drag):
    the batch-minor solver maps it over the lanes and linearises it by ``jacfwd``."""

    def f(x, u, p):
        def xdot(x, u):
            return nominal.xdot(x, u).at[nominal.VEL].add(p - 0.3 * x[nominal.VEL])

        return nominal.rk4(xdot, dt)(x, u)

    return f


# the nominal model in the default tier; the horizon and user models (the same solver on
# other prediction models, 20 s of compiling) in the slow one
@pytest.mark.parametrize(
    "model",
    ["nominal", pytest.param("horizon", marks=pytest.mark.slow),
     pytest.param("user", marks=pytest.mark.slow)],
)  # fmt: skip
def test_batch_minor_solver_equals_the_vmapped_one_with_active_bounds(model):
    n = 12
    rng = np.random.default_rng(1)
    if model == "horizon":
        m = mpc_lib.make(
            dynamics.HorizonDynamics(0.02), thrust_max=12.0, rate_max=1.0, iterations=2
        )
        p = dynamics.HorizonInput(
            offsets=jnp.asarray(rng.uniform(-2, 2, (n, m.horizon, 3)), jnp.float32),
            thrust_gain=jnp.asarray(rng.uniform(-0.2, 0.2, (n, m.horizon)), jnp.float32),
        )
    else:
        dyn = None if model == "nominal" else _user_model(0.02)
        m = mpc_lib.make(dyn, horizon=8, thrust_max=12.0, rate_max=1.0, iterations=2)
        p = jnp.asarray(rng.uniform(-2, 2, (n, 3)), jnp.float32)
    x0, x_ref, u_ref = _batch_of_problems(m, n)
    (u_v, s_v), (u_b, s_b) = _step_by_step(
        m, (jax.jit(_vmapped), jax.jit(mpc_lib.update_batch)), x0, x_ref, u_ref, p
    )
    # The bounds bite in this batch: thrust and body rates saturate.
    u = np.asarray(u_v)
    assert np.isclose(u[..., 0].max(), 12.0) and np.isclose(np.abs(u[..., 1:]).max(), 1.0)
    np.testing.assert_allclose(u_b, u_v, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(s_b.states, s_v.states, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(s_b.cost, s_v.cost, rtol=1e-4)
    assert s_b.fallbacks.shape == (n,) and int(jnp.sum(s_b.fallbacks)) == 0


@pytest.mark.slow  # reverse-mode gradients through the solver, two graphs: the slow tier
def test_batch_minor_gradients_equal_the_vmapped_ones():
    """Reverse mode through the batch-minor solver (plain JAX, no custom batching rule):
    d(total cost)/d(weights, starts, disturbance) equal the vmapped solver's."""
    n = 6
    m = mpc_lib.make(horizon=6, thrust_max=14.0, rate_max=1.0, step_lengths=(1.0, 0.5))
    x0, x_ref, u_ref = _batch_of_problems(m, n, seed=2)
    p = jnp.asarray(np.random.default_rng(3).uniform(-2, 2, (n, 3)), jnp.float32)

    def loss(q, x0, p, update):
        mm = m.replace(weights=m.weights.replace(q=q))
        state = jax.vmap(lambda x, u: mpc_lib.init(mm, x, u))(x0, u_ref)
        u, state = update(mm, state, x0, x_ref, u_ref, p)
        return jnp.sum(state.cost) + jnp.sum(u**2)

    args = (m.weights.q, x0, p)
    g_v = stored_jit(jax.grad(lambda *a: loss(*a, _vmapped), argnums=(0, 1, 2)), "test-mpc-grad")(
        *args
    )
    g_b = stored_jit(
        jax.grad(lambda *a: loss(*a, mpc_lib.update_batch), argnums=(0, 1, 2)), "test-mpc-grad"
    )(*args)
    for a, b in zip(g_b, g_v, strict=True):
        assert np.all(np.isfinite(np.asarray(a))) and float(jnp.max(jnp.abs(b))) > 0
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-3 * float(jnp.max(jnp.abs(b))))


@pytest.mark.slow  # a check another default test flies past; slow tier: the 6 minutes
def test_the_jacobian_pattern_changes_no_solution():
    """The Riccati pass skips the state Jacobian's known blocks (``jacobian_pattern``); the
    same model without the declaration (every block read from the array) solves to the same
    inputs."""
    import dataclasses

    @dataclasses.dataclass(frozen=True)
    class Unpatterned:
        dt: float
        batch_minor = True

        def __call__(self, x, u, p=None):
            return dynamics.NominalDynamics(self.dt)(x, u, p)

        def jacobians(self, x, u, p=None):
            return dynamics.NominalDynamics(self.dt).jacobians(x, u, p)

    n = 8
    kw = dict(horizon=8, thrust_max=12.0, rate_max=1.0, iterations=2)
    m = mpc_lib.make(**kw)
    plain = mpc_lib.make(Unpatterned(0.02), **kw)
    x0, x_ref, u_ref = _batch_of_problems(m, n, seed=4)
    p = jnp.asarray(np.random.default_rng(6).uniform(-2, 2, (n, 3)), jnp.float32)
    # batch-minor (the one-problem layout runs the same code with no trailing axis)
    update = jax.jit(mpc_lib.update_batch)
    u_a, s_a = _closed_around(m, update, x0, x_ref, u_ref, p, steps=3)
    u_b, s_b = _closed_around(plain, update, x0, x_ref, u_ref, p, steps=3)
    np.testing.assert_allclose(u_a, u_b, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(s_a.cost, s_b.cost, rtol=1e-4)
