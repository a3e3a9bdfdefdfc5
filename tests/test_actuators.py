"""The MPC's actuator model: the plant's rotor lag and rate loop in the prediction
(``dynamics.ActuatedDynamics``), its Jacobians, its limit and what the controller does with it."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import SHORT_S, stored_jit

import piwan_jax as pw
from piwan_jax.control import controllers, types
from piwan_jax.control import mpc as mpc_lib
from piwan_jax.control import mpc_controller as mc
from piwan_jax.loop import closed_loop as cl
from piwan_jax.loop import scenarios
from piwan_jax.model import dynamics, nominal

N_ACT = dynamics.ACTUATOR_DIM


def _actuated(plant, inner=None, loop_dt="plant"):
    prm = plant.params
    inner = dynamics.NominalDynamics(prm.control_dt) if inner is None else inner
    loop = prm.physics_dt if loop_dt == "plant" else loop_dt
    return dynamics.actuated(inner, prm.motor_tau, prm.rate_gain, loop)


def _state(rng, n: int = 1, n_act: int = N_ACT):
    """``n`` scattered states ``(10 + n_act, n)``: attitudes, velocities, actuators off
    hover."""
    x = np.tile(np.asarray(nominal.hover_state(jnp.zeros(3))), (n, 1))
    x[:, :3] += rng.uniform(-1, 1, (n, 3))
    q = np.array([1.0, 0.0, 0.0, 0.0]) + rng.uniform(-0.2, 0.2, (n, 4))
    x[:, 3:7] = q / np.linalg.norm(q, axis=1, keepdims=True)
    x[:, 7:] += rng.uniform(-2, 2, (n, 3))
    a = np.concatenate([rng.uniform(8, 11, (n, 1)), rng.uniform(-1, 1, (n, n_act - 1))], axis=1)
    u = np.concatenate([rng.uniform(8, 11, (n, 1)), rng.uniform(-1, 1, (n, 3))], axis=1)
    return jnp.asarray(np.concatenate([x, a], 1).T, jnp.float32), jnp.asarray(u.T, jnp.float32)


@pytest.mark.parametrize("rate_loop", ["p", "pid"])
def test_the_applied_thrust_and_rates_follow_the_twins_within_two_percent(twin_plant, rate_loop):
    """1 s of random unsaturated commands, one per control period: the model's applied
    thrust, body rates and their rates of change (under the PID also its integrator and
    last measured rates) against the twin's own (its rotors' collective thrust, its body
    rates, its rate loop's state), error within 2 % of each one's range, both rate loops."""
    twin_plant = pw.plant.make("jax", rate_loop=rate_loop)
    prm = twin_plant.params
    dyn = dynamics.for_vehicle(dynamics.NominalDynamics(prm.control_dt), prm)
    assert dyn.actuator_dim == (N_ACT if rate_loop == "p" else dynamics.PID_DIM)
    steps = int(round(1.0 / prm.control_dt))
    rng = np.random.default_rng(0)
    cmds = jnp.asarray(rng.uniform([8.0, -1, -1, -0.5], [11.5, 1, 1, 0.5], (steps, 4)), jnp.float32)
    wind = pw.wind.still()
    x0 = nominal.hover_state(jnp.zeros(3))
    a0 = dyn.steady(nominal.hover_input())

    @jax.jit
    def fly(cmds):
        def body(carry, u):
            ps, a = carry
            ps, _ = pw.plant.step(twin_plant, ps, u, wind)
            a, _ = dyn.lag(a, u, prm.control_dt)
            act = pw.plant.privileged(("actuators",), ps, wind, 1.0, 1.0, params=prm)["actuators"]
            return (ps, a), (a, dyn.from_actuators(act, a.dtype))

        _, out = jax.lax.scan(body, (pw.plant.init(twin_plant, x0, wind), a0), cmds)
        return out

    pred, true = (np.asarray(v) for v in fly(cmds))
    span = true.max(0) - true.min(0)
    assert np.all(span > 0.05 * np.abs(true).max(0))  # every channel moved
    np.testing.assert_array_less(np.abs(pred - true).max(0), 0.02 * span)


@pytest.mark.parametrize("inner", ["nominal", "horizon", "nominal-pid"])
def test_jacobians_equal_jacfwd_one_problem_and_batch_minor(twin_plant, inner):
    dt = twin_plant.params.control_dt
    prm = twin_plant.params
    if inner == "nominal-pid":
        prm = dataclasses.replace(prm, rate_loop="pid")
    n = nominal.STATE_DIM + dynamics.actuator_dim(prm.rate_law)
    rng = np.random.default_rng(1)
    x, u = _state(rng, 3, n - nominal.STATE_DIM)
    if inner == "horizon":
        model = dynamics.HorizonDynamics(dt)
        p = dynamics.HorizonInput(
            offsets=jnp.asarray(rng.uniform(-2, 2, (3, 3)), jnp.float32),
            thrust_gain=jnp.asarray(rng.uniform(-0.2, 0.2, 3), jnp.float32),
        )
    else:
        model = dynamics.NominalDynamics(dt)
        p = jnp.asarray(rng.uniform(-2, 2, (3, 3)), jnp.float32)
    dyn = dynamics.for_vehicle(model, prm)
    jx, ju = jax.jit(dyn.jacobians)(x, u, p)  # batch-minor: (n, n, 3), (n, 4, 3)
    assert jx.shape == (n, n, 3) and ju.shape == (n, 4, 3)
    for b in range(3):
        pb = jax.tree.map(lambda a, b=b: a[..., b], p)
        ax, au = jax.jacfwd(dyn, argnums=(0, 1))(x[:, b], u[:, b], pb)
        one_x, one_u = dyn.jacobians(x[:, b], u[:, b], pb)
        for got in ((jx[..., b], ju[..., b]), (one_x, one_u)):
            np.testing.assert_allclose(got[0], ax, atol=2e-5)
            np.testing.assert_allclose(got[1], au, atol=2e-5)
    # the declared pattern holds: the blocks it calls known are what the Jacobian holds
    sizes, blocks = dyn.jacobian_pattern
    edges = np.cumsum((0,) + sizes)
    for i, row in enumerate(blocks):
        for j, c in enumerate(row):
            if c is not None:
                block = np.asarray(jx[edges[i] : edges[i + 1], edges[j] : edges[j + 1], 0])
                np.testing.assert_allclose(block, c * np.eye(*block.shape), atol=1e-6)


def test_very_fast_actuators_give_the_nominal_model_back():
    """Time constants of 1e-6 s (the continuous loop): the [p, q, v] the model predicts
    over a 20-step rollout equal the nominal model's to 1e-5 m, 1e-5 and 1e-5 m/s, and the
    actuators equal the commands."""
    dt = pw.model.vehicle.QuadParams().control_dt
    fast = dynamics.actuated(dynamics.NominalDynamics(dt), 1e-6, (1e6, 1e6, 1e6), None)
    m_fast = mpc_lib.make(fast)
    m_nom = mpc_lib.make()
    rng = np.random.default_rng(2)
    x, _ = _state(rng, 1)
    u = jnp.asarray(
        rng.uniform([8.0, -1, -1, -0.5], [11.0, 1, 1, 0.5], (m_nom.horizon, 4)), jnp.float32
    )
    xs_fast = mpc_lib.rollout(m_fast, x[:, 0], u)
    xs_nom = mpc_lib.rollout(m_nom, x[:10, 0], u)
    np.testing.assert_allclose(xs_fast[:, :10], xs_nom, atol=1e-5)
    np.testing.assert_allclose(xs_fast[1:, 10:14], u, atol=1e-5)  # the actuators: the commands


def test_solver_with_the_model_keeps_its_cost_weights_and_solves_as_dense():
    """The actuator states carry no cost: the cost of a trajectory is the 10-state cost of
    its [p, q, v] part; and the block pattern changes no solution."""
    import dataclasses

    plant = pw.plant.make("jax")
    dyn = _actuated(plant)

    @dataclasses.dataclass(frozen=True)
    class Dense:
        inner: object
        dt: float = plant.params.control_dt
        batch_minor = True

        def __call__(self, x, u, p=None):
            return self.inner(x, u, p)

        @property
        def jacobians(self):
            return self.inner.jacobians

    m, dense, m10 = mpc_lib.make(dyn), mpc_lib.make(Dense(dyn)), mpc_lib.make()
    x0 = jnp.concatenate([nominal.hover_state(jnp.array([0.3, -0.2, 0.1])), jnp.zeros(7)])
    x0 = x0.at[10].set(9.0)
    x_ref = jnp.tile(jnp.concatenate([nominal.hover_state(jnp.zeros(3)), jnp.zeros(7)]), (21, 1))
    u_ref = jnp.tile(nominal.hover_input(), (20, 1))
    a, b = mpc_lib.solve(m, x0, x_ref, u_ref, u_ref), mpc_lib.solve(dense, x0, x_ref, u_ref, u_ref)
    np.testing.assert_allclose(a.inputs, b.inputs, atol=1e-5)
    c10 = mpc_lib.cost(m10, a.states[:, :10], a.inputs, x_ref[:, :10], u_ref)
    np.testing.assert_allclose(a.cost, c10, rtol=1e-6)
    assert float(a.cost) < float(
        mpc_lib.cost(m, mpc_lib.rollout(m, x0, u_ref), u_ref, x_ref, u_ref)
    )


@pytest.mark.slow  # float64 finite differences: the slow tier
def test_closed_loop_gradients_through_the_model_match_finite_differences():
    """d(tracking cost of 8 steps of MPC + actuated plant model)/d(Q, R), float64, against
    central differences: the solver's Riccati pass, its line search and the actuators'
    propagation are all differentiated."""
    with jax.enable_x64(True):
        prm = pw.model.vehicle.QuadParams()
        dyn = dynamics.actuated(
            dynamics.NominalDynamics(prm.control_dt), prm.motor_tau, prm.rate_gain, prm.physics_dt
        )
        base = mpc_lib.make(dyn, horizon=8, step_lengths=(1.0,))
        x_ref = jnp.tile(
            jnp.concatenate([nominal.hover_state(jnp.zeros(3)), jnp.zeros(7)]), (9, 1)
        ).astype(jnp.float64)
        u_ref = jnp.tile(nominal.hover_input(), (8, 1)).astype(jnp.float64)
        x0 = jnp.concatenate(
            [nominal.hover_state(jnp.array([0.4, -0.3, 0.2])), nominal.hover_input(), jnp.zeros(3)]
        ).astype(jnp.float64)

        def loss(log_w):
            w = mpc_lib.Weights(
                q=jnp.exp(log_w[:10]), r=jnp.exp(log_w[10:]), qf=jnp.exp(log_w[:10])
            )
            m = base.replace(weights=w)
            state = mpc_lib.init(m, x0, u_ref)

            def body(carry, _):
                x, s = carry
                u, s = mpc_lib.update(m, s, x, x_ref, u_ref)
                x = dyn(x, u)  # the plant: the model itself, actuators included
                return (x, s), jnp.sum((x[:3] - x_ref[0, :3]) ** 2)

            _, errs = jax.lax.scan(body, (x0, state), None, length=8)
            return jnp.sum(errs)

        rng = np.random.default_rng(3)
        log_w = jnp.log(
            jnp.concatenate([jnp.asarray(mpc_lib.PAPER_Q), jnp.asarray(mpc_lib.PAPER_R)])
        )
        log_w = log_w + 0.2 * jnp.asarray(rng.standard_normal(14))
        value_and_grad = stored_jit(jax.value_and_grad(loss), "test-actuators-grad")
        _, grad = value_and_grad(log_w)
        eps = 1e-6
        for i in (0, 2, 4, 7, 10, 11, 12):
            e = jnp.zeros(14).at[i].set(eps)
            up, down = (float(value_and_grad(log_w + s * e)[0]) for s in (1.0, -1.0))
            fd = (up - down) / (2 * eps)
            assert abs(float(grad[i])) > 1e-9, i
            np.testing.assert_allclose(grad[i], fd, rtol=1e-3, atol=1e-4 * np.abs(grad).max())


@pytest.mark.slow  # 22 s; the default tier flies the actuator model in the solver tests
def test_dob_flies_with_it_and_the_batch_minor_solve_agrees(twin_plant):
    """DOB-MPC with the model on flies SHORT_S of fast_circle in two winds without a
    fallback, and the batch solved batch-minor flies as the vmapped one."""
    traj = pw.trajectories.get("fast_circle")
    scs = [
        scenarios.scenario(traj, w) for w in (pw.wind.constant(4.0, 0.0), pw.wind.constant(0, 3))
    ]
    dob = controllers.mpc_controller("dob", twin_plant, actuator_model="on")
    vmapped = cl.run(twin_plant, dob, scs, seconds=SHORT_S)
    minor = cl.run(twin_plant, dob.replace(batch_minor_from=1), scs, seconds=SHORT_S)
    assert np.all(np.isfinite(np.asarray(vmapped.states))) and int(np.sum(vmapped.fallbacks)) == 0
    assert float(np.max(vmapped.rmse)) < 0.2
    np.testing.assert_allclose(minor.positions, vmapped.positions, atol=1e-4)


def test_the_controller_carries_the_actuators_through_the_delay_and_the_oracle_reads_them(
    twin_plant,
):
    """Under an actuation delay of 13 physics steps (one control period and 3 steps) the
    actuators are driven by the commands the plant received over the step just flown, and
    the state the solve starts from is carried over the delay through the full model; the
    oracle takes the plant's actuators instead of its own propagation (on the P loop: its
    seven actuator states; the PID's carry over the same way)."""
    twin_plant = pw.plant.make("jax", rate_loop="p")
    prm = twin_plant.params
    onboard = types.Onboard(control_dt=prm.control_dt, physics_dt=prm.physics_dt, delay=13)
    dob = controllers.mpc_controller("dob", twin_plant, actuator_model="on").with_onboard(onboard)
    dyn = dob.mpc.dynamics
    rng = np.random.default_rng(4)
    x, _ = _state(rng, 1)
    x = x[:, 0]
    ref = pw.trajectories.get("circle")
    reference = types.reference_points(ref, jnp.arange(dob.horizon + 1) * dob.preview_dt)
    state = dob.init(x[:10], reference)
    pipe = jnp.asarray(rng.uniform([8, -1, -1, -0.5], [11, 1, 1, 0.5], (3, 4)), jnp.float32)
    state = state.replace(pipe=pipe, applied=x[10:], started=jnp.ones((), bool))
    obs = types.Observation(x=x[:10], accel=jnp.zeros(3))
    now, mean, _ = dob._actuators(state, obs)
    head = 3 * prm.physics_dt
    a1, m1 = dyn.lag(x[10:], pipe[-3], head)
    a2, m2 = dyn.lag(a1, pipe[-2], prm.control_dt - head)
    np.testing.assert_allclose(now, a2, atol=1e-6)
    np.testing.assert_allclose(
        mean, (head * m1 + (prm.control_dt - head) * m2) / prm.control_dt, atol=1e-5
    )
    full = jnp.concatenate([x[:10], now])
    ahead = dob._predict(full, pipe, jnp.zeros(3))
    manual = dyn(dyn.with_dt(head)(full, pipe[-2], jnp.zeros(3)), pipe[-1], jnp.zeros(3))
    np.testing.assert_allclose(ahead[10:], manual[10:], atol=1e-5)
    np.testing.assert_allclose(ahead[:3], manual[:3], atol=1e-5)
    oracle = controllers.mpc_controller("oracle", twin_plant, actuator_model="on")
    assert oracle.extra_fields == ("truth", "actuators") and oracle.actuated
    plain = controllers.mpc_controller("oracle", twin_plant, actuator_model="off")
    assert plain.extra_fields == ("truth",)
    truth = pw.model.vehicle.Actuators(
        thrust=jnp.asarray(9.0), rates=jnp.array([0.1, -0.2, 0.3]), rate_accel=jnp.ones(3)
    )
    o_state = oracle.init(x[:10], reference).replace(started=jnp.ones((), bool))
    o_now, _, _ = oracle._actuators(o_state, obs.replace(actuators=truth))
    np.testing.assert_allclose(o_now, [9.0, 0.1, -0.2, 0.3, 1.0, 1.0, 1.0], atol=1e-6)


def test_bad_actuator_parameters_are_refused():
    inner = dynamics.NominalDynamics(0.02)
    with pytest.raises(ValueError, match="motor_tau > 0"):
        dynamics.actuated(inner, 0.0, (20.0, 20.0, 8.0))
    with pytest.raises(ValueError, match="loop_dt"):
        dynamics.actuated(inner, 0.03, (20.0, 20.0, 8.0), -1.0)
    with pytest.raises(ValueError, match="whole number"):
        dynamics.actuator_matrices(0.03, (20.0, 20.0, 8.0), 0.02, 0.003)
    dyn = dynamics.actuated(inner, 0.03, (20.0, 20.0, 8.0))
    assert dynamics.actuated(dyn, 1.0, 1.0) is dyn and N_ACT == 7


# physics-dob on the P loop (19 s, most of it compiling) in the slow tier
@pytest.mark.parametrize(
    ("controller", "rate_loop"),
    [("nom", "pid"), pytest.param("physics-dob", "p", marks=pytest.mark.slow)],
)
def test_the_riccati_pass_on_the_actuators_structure_is_the_dense_one(controller, rate_loop):
    """Batch-minor, the Riccati pass reads the actuator model's Jacobians by their structure
    (the inner model's blocks and the actuators' constant matrices); a solve from perturbed
    states lands on the inputs and the cost of the pass on the dense Jacobians, under the P
    loop and the PID, with the nominal and the physics inner model."""
    plant = pw.plant.make("jax", aero="full", rate_loop=rate_loop)
    # a short horizon: the batch-minor rollouts are unrolled, and the pass is the same
    short = mc.default_mpc(plant, horizon=5)
    ctrl = controllers.mpc_controller(controller, plant, mpc=short, actuator_model="on")
    mpc = ctrl.mpc
    dense = mpc.replace(dynamics=dataclasses.replace(mpc.dynamics, structured=False))
    assert mpc.dynamics.structure is not None and dense.dynamics.structure is None
    h, n_act, b = mpc.horizon, mpc.dynamics.actuator_dim, 3
    rng = np.random.default_rng(3)
    u = jnp.tile(jnp.array([9.9, 0.1, -0.2, 0.05]), (b, h, 1))
    x0 = jnp.stack([nominal.hover_state().at[7:].set(jnp.asarray(rng.normal(size=3)))
                    for _ in range(b)])  # fmt: skip
    x0 = jnp.concatenate([x0, jax.vmap(mpc.dynamics.steady)(u[:, 0]) + 0.05], axis=1)
    x_ref = jnp.zeros((b, h + 1, 10 + n_act)).at[:, :, 3].set(1.0)
    x_ref = x_ref.at[:, :, 0].set(jnp.linspace(0.0, 0.1, h + 1)[None])
    one, p = None, None
    if controller != "nom":
        est0 = pw.estimators.disturbance.init(ctrl.estimator, x0[0, :10], u[0, 0])
        one = ctrl.term.initial_input(ctrl.estimator, est0, jnp.zeros(3), jnp.float32)
        one = one.replace(wind=jnp.array([3.0, 1.0, 0.0]))
        p = ctrl.term.batch_input(ctrl.estimator, jax.tree.map(lambda a: jnp.stack([a] * b), one))
    out = {}
    for name, m in (("structured", mpc), ("dense", dense)):
        state = jax.vmap(lambda x, uu, m=m: mpc_lib.init(m, x, uu, one))(x0, u)
        _, out[name] = jax.jit(lambda s, m=m: mpc_lib.update_batch(m, s, x0, x_ref, u, p))(state)
    np.testing.assert_allclose(out["structured"].inputs, out["dense"].inputs, atol=2e-5)
    np.testing.assert_allclose(out["structured"].cost, out["dense"].cost, rtol=1e-5)
    assert float(jnp.abs(out["structured"].inputs - u).max()) > 1e-2  # the solve moved them


def test_along_a_horizon_the_actuator_model_predicts_the_plant_closer_than_the_plain_model(
    twin_plant,
):
    """One MPC horizon of varied commands from hover (still air, the shipped PID rate
    loop): the positions and velocities the actuator model predicts, against the twin's,
    are at most a fifth as far off at every stage as those of the plain model, which takes
    each command as applied at once (issue 61: why the model can afford a smaller input
    weight)."""
    prm = twin_plant.params
    horizon = pw.control.mpc_controller.default_mpc(twin_plant).horizon
    plain = dynamics.NominalDynamics(prm.control_dt)
    dyn = dynamics.for_vehicle(plain, prm)
    rng = np.random.default_rng(3)
    cmds = jnp.asarray(
        rng.uniform([8.5, -1.5, -1.5, -0.5], [11.0, 1.5, 1.5, 0.5], (horizon, 4)), jnp.float32
    )
    wind, x0 = pw.wind.still(), nominal.hover_state(jnp.zeros(3))
    zero = jnp.zeros(3, jnp.float32)

    @jax.jit
    def fly(cmds):
        def body(carry, u):
            ps, xa, xp = carry
            ps, _ = pw.plant.step(twin_plant, ps, u, wind)
            xa, xp = dyn(xa, u, zero), plain(xp, u, zero)
            return (ps, xa, xp), (ps.x, xa[: nominal.STATE_DIM], xp)

        start = (
            pw.plant.init(twin_plant, x0, wind),
            jnp.concatenate([x0, dyn.steady(nominal.hover_input())]),
            x0,
        )
        return jax.lax.scan(body, start, cmds)[1]

    true, act, flat = (np.asarray(v) for v in fly(cmds))
    part = np.r_[nominal.POS, nominal.VEL]
    err_act = np.linalg.norm((act - true)[:, part], axis=1)
    err_plain = np.linalg.norm((flat - true)[:, part], axis=1)
    assert err_plain[-1] > 0.05  # the lag moved the plant off the plain prediction
    np.testing.assert_array_less(err_act, 0.2 * err_plain)  # measured: 0.01-0.1x
