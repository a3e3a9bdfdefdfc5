"""Sensing: noise statistics, latencies, the estimator's errors, profiles and their
validation, seeds, the oracle, and gradients through a sensed loop."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import LONG_S, SHORT_S, stored_jit

import piwan_jax as pw
from piwan_jax.control import controllers, mpc_controller, types
from piwan_jax.loop import closed_loop as cl
from piwan_jax.loop import scenarios
from piwan_jax.model import vehicle
from piwan_jax.sim import sensing, state_estimator

DT = 0.002  # the plant's physics step


def _still_samples(n, dtype=jnp.float32):
    """``n`` substeps of a vehicle hovering at the origin."""
    q = jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0], dtype), (n, 1))
    zeros = jnp.zeros((n, 3), dtype)
    return state_estimator.ImuSample(
        pos=zeros, quat=q,
        specific_force=jnp.tile(jnp.array([0.0, 0.0, 9.81], dtype), (n, 1)),
        omega=zeros,
    )  # fmt: skip


@pytest.mark.slow  # statistics of long noise draws (21 s cold); slow tier: the 6 minutes
def test_noise_statistics_match_their_parameters():
    """White noise, turn-on biases and the bias wander each within 5 % of their parameters
    over long samples."""
    prof = sensing.resolve("mocap")
    obs = state_estimator.SensedObservation(prof, DT, 10)
    n = 40_000
    x0 = jnp.concatenate([jnp.zeros(3), jnp.array([1.0, 0.0, 0.0, 0.0]), jnp.zeros(3)])
    carry = obs.init(x0, jax.random.PRNGKey(0))
    carry = carry.replace(accel_bias=jnp.zeros(3), gyro_bias=jnp.zeros(3))
    # Without wander, for the white parts.
    white = sensing.Sensing(**{**prof.__dict__, "accel_bias_rw": 0.0, "gyro_bias_rw": 0.0})
    imu, pose, _, _ = state_estimator.SensedObservation(white, DT, 10).measure(
        carry, _still_samples(n), jax.random.PRNGKey(1)
    )
    imu, pose = np.asarray(imu), np.asarray(pose)
    accel_sigma = math.sqrt(prof.accel_noise**2 / DT + prof.vibration**2)
    gyro_sigma = prof.gyro_noise / math.sqrt(DT)
    np.testing.assert_allclose(imu[:, :3].std(0), accel_sigma, rtol=0.05)
    np.testing.assert_allclose((imu[:, :3] - [0, 0, 9.81]).mean(0), 0.0, atol=0.05 * accel_sigma)
    np.testing.assert_allclose(imu[:, 3:].std(0), gyro_sigma, rtol=0.05)
    np.testing.assert_allclose(pose[:, :3].std(0), prof.pos_sigma, rtol=0.05)
    angle = 2.0 * pose[:, 4:7] / pose[:, 3:4]  # small rotations: 2 (x, y, z) / w
    np.testing.assert_allclose(angle.std(0), prof.att_sigma, rtol=0.05)
    # Pose samples at 100 Hz: every 5th physics step.
    np.testing.assert_allclose(pose[:, 7].mean(), 0.2, rtol=1e-3)

    keys = jax.random.split(jax.random.PRNGKey(2), 4000)
    turn_on = jax.vmap(lambda k: obs.init(x0, k).accel_bias)(keys)
    np.testing.assert_allclose(np.asarray(turn_on).std(0), prof.accel_turn_on, rtol=0.05)
    gyro_on = jax.vmap(lambda k: obs.init(x0, k).gyro_bias)(keys)
    np.testing.assert_allclose(np.asarray(gyro_on).std(0), prof.gyro_turn_on, rtol=0.05)

    # Gauss-Markov wander from zero over m steps: var = rw^2 tau / 2 (1 - phi^(2 m)).
    m = 500

    def wander(k):
        _, _, b_a, b_g = obs.measure(carry, _still_samples(m), k)
        return b_a, b_g

    b_a, b_g = (np.asarray(b) for b in jax.vmap(wander)(keys))
    for b, rw, tau in (
        (b_a, prof.accel_bias_rw, prof.accel_bias_tau),
        (b_g, prof.gyro_bias_rw, prof.gyro_bias_tau),
    ):
        expect = rw * math.sqrt(tau / 2.0 * (1.0 - math.exp(-2.0 * m * DT / tau)))
        np.testing.assert_allclose(b.std(0), expect, rtol=0.05)


def test_latencies_are_exactly_the_set_number_of_steps(twin_plant):
    """A command reaches the plant exactly ``actuation_delay`` physics steps late (inside
    the step and over whole periods), and a pose sample reaches the estimator exactly
    ``mocap_latency`` physics steps after it was taken."""
    for delay in (5, 10, 23):
        act = sensing.DelayedActuation(delay, 10)
        carry = act.init(jnp.zeros(4))
        applied = []
        for k in range(8):
            u, carry = act(carry, jnp.full(4, float(k + 1)))
            applied.append(np.broadcast_to(np.asarray(u), (10, 4))[:, 0])
        applied = np.concatenate(applied)  # per physics step: the command index, 0 = initial
        expect = np.maximum(0, (np.arange(80) - delay) // 10 + 1)
        np.testing.assert_array_equal(applied, expect)

    # The pose delay line: a sample tagged with its physics step reaches the estimator
    # (the oldest S entries of the buffer) exactly L steps later.
    latency = 14
    prof = sensing.resolve("mocap", {"mocap_latency": latency * DT})
    assert prof.steps(DT)["mocap_latency"] == latency
    buffer = np.zeros((latency, 1))
    for k in range(6):
        tags = np.arange(10 * k, 10 * k + 10, dtype=float)[:, None] + 1.0
        full = np.concatenate([buffer, tags])
        due, buffer = full[:10], full[10:]
        np.testing.assert_array_equal(due[:, 0], np.maximum(0.0, tags[:, 0] - latency))
    # ...and the hook's buffers have that length.
    obs = state_estimator.SensedObservation(prof, DT, 10)
    x0 = scenarios.start_state(scenarios.scenario("circle"))
    carry = obs.init(x0, jax.random.PRNGKey(0))
    assert carry.pose_buffer.shape == (latency, 8) and carry.imu_buffer.shape == (latency, 6)

    # End to end: 5 physics steps of delay, the plant's mean input over a step is half the
    # command before and half this one.
    delayed = sensing.resolve("mocap", {"actuation_delay": 0.01})
    onboard = sensing.onboard(delayed, twin_plant.params)
    assert onboard.delay == 5 and onboard.split == (0, 5) and onboard.lead == pytest.approx(0.01)
    ctrl = controllers.mpc_controller("nom", twin_plant).with_onboard(onboard)
    assert ctrl.onboard.delay == 5 and ctrl.lead == pytest.approx(0.01)
    hooks = sensing.hooks(sensing.resolve("ideal", {"actuation_delay": 0.01}), twin_plant.params)
    res = cl.run(
        twin_plant, ctrl, [scenarios.scenario("circle", (2.0, 0.0))], seconds=SHORT_S, hooks=hooks
    )
    u = np.asarray(res.inputs[0])
    assert np.isfinite(u).all() and np.abs(np.diff(u[:, 0])).max() > 0


def test_the_estimator_beats_finite_differences_within_the_stated_bounds(twin_plant):
    """Under ``mocap`` the estimate handed to the controller (training trajectory, training
    wind) meets the module's bounds, and its velocity error is far below differencing the
    mocap positions."""
    res = cl.track("nom", "lemniscate", (4.0, 0.0), plant=twin_plant, sensing="mocap", seconds=6)
    err = np.asarray(res.observed_states - res.states)[25:]  # after the first half second
    rms = lambda a: float(np.sqrt(np.mean(a**2)))  # noqa: E731
    assert rms(err[:, :3]) < 0.002
    vel_rms = rms(err[:, 7:])
    assert vel_rms < 0.03
    accel_err = np.asarray(res.observed_accel[1:] - res.accel[:-1])[25:]
    assert rms(accel_err) < 0.5
    # Differencing the mocap samples (100 Hz, 1 mm) with the same 20 ms latency.
    rng = np.random.default_rng(0)
    pos = np.asarray(res.states[:, :3]) + 0.001 * rng.standard_normal((len(res.states), 3))
    fd = (pos[2:] - pos[:-2]) / (2 * 0.02)  # the best centred difference at 50 Hz
    fd_err = fd[:-1] - np.asarray(res.states[1:-1, 7:])[1:]  # one step (20 ms) late
    assert vel_rms < 0.5 * rms(fd_err[25:])


def test_ideal_is_the_loop_without_sensing_bit_for_bit():
    """``sensing="ideal"`` flies exactly the loop with the default hooks, and the numbers
    of the loop before sensing existed (golden values of ``track``, this machine's float32)."""
    # The hand-set observer (N_T = 10), the paper's weights and the P rate loop the golden
    # values were flown with, not the tuned ones and the PID of today's default.
    twin_plant = pw.plant.make("jax", rate_loop="p")
    est = pw.estimators.disturbance.make("dob")
    ctrl = controllers.mpc_controller("dob", twin_plant, estimator=est, weights="paper")
    sc = [scenarios.scenario("warped_ellipse", (5.0, 0.0))]
    plain = cl.run(twin_plant, ctrl, sc, seconds=LONG_S)
    ideal = cl.run(twin_plant, ctrl, sc, seconds=LONG_S, sensing="ideal")
    via_track = cl.track(
        "dob",
        "warped_ellipse",
        (5.0, 0.0),
        plant=twin_plant,
        seconds=LONG_S,
        estimator=est,
        weights="paper",
    )
    np.testing.assert_array_equal(np.asarray(plain.states), np.asarray(ideal.states))
    np.testing.assert_array_equal(np.asarray(plain.states[0]), np.asarray(via_track.states))
    np.testing.assert_array_equal(np.asarray(ideal.observed_states), np.asarray(ideal.states))
    assert sensing.hooks(sensing.resolve("ideal"), twin_plant.params) == types.Hooks()
    assert sensing.onboard(sensing.resolve("ideal"), twin_plant.params) is None
    wired, hooks = sensing.with_sensing(twin_plant, ctrl, "ideal")
    assert wired is ctrl and hooks == types.Hooks()
    # Golden: the last state of this 1 s episode on the code before pw.sim.sensing existed.
    golden = [0.043041, 0.047862, 1.540120]
    np.testing.assert_allclose(np.asarray(via_track.states[-1, :3]), golden, atol=2e-4)


@pytest.mark.slow  # three batched sensing flights (29 s cold); slow tier: the 6 minutes
def test_sensing_seeds_reproduce_differ_and_vmap_like_winds(twin_plant):
    kw = dict(plant=twin_plant, sensing="mocap", seconds=LONG_S)
    a = cl.track("dob", "circle", (3.0, 1.0), sensing_seed=0, **kw)
    again = cl.track("dob", "circle", (3.0, 1.0), sensing_seed=0, **kw)
    other = cl.track("dob", "circle", (3.0, 1.0), sensing_seed=1, **kw)
    np.testing.assert_array_equal(np.asarray(a.states), np.asarray(again.states))
    assert not np.allclose(np.asarray(a.observed_states), np.asarray(other.observed_states))
    batch = cl.track_many("dob", ["circle", "circle"], [(3.0, 1.0)] * 2, sensing_seeds=[0, 1], **kw)
    np.testing.assert_allclose(batch.states[0], a.states, atol=1e-5)
    np.testing.assert_allclose(batch.states[1], other.states, atol=1e-5)


def test_profiles_record_rounding_and_refuse_bad_input():
    mocap = sensing.resolve("mocap")
    assert mocap.steps(DT) == {"mocap_period": 5, "mocap_latency": 10, "actuation_delay": 0}
    onboard = sensing.resolve("onboard")
    delay = onboard.steps(DT)["actuation_delay"]
    assert (onboard.mpc_every, onboard.estimator_every(0.02), delay) == (3, 10, 5)
    rounded = sensing.resolve("mocap", "mocap_latency=0.0213,pos_sigma=0.002")
    record = sensing.describe(rounded, DT, 0.02)
    assert rounded.pos_sigma == 0.002 and record["physics_steps"]["mocap_latency"] == 11
    assert any("0.0213 s rounded to 11 physics steps" in n for n in record["rounding"])
    assert sensing.resolve(dict(record)) == rounded  # a JSON record resolves back
    assert sensing.resolve("mocap", sensing.overrides_of(rounded)) == rounded
    for bad, what in (
        (("lab",), "unknown sensing profile"),
        (("mocap", "pos_sigma=-1"), "must be in"),
        (("mocap", "latency=0.1"), "bad sensing override"),
        (("mocap", "pos_sigma=abc"), "needs a number"),
        (("mocap", "mpc_every=2.5"), "whole number"),
        (("ideal", "pos_sigma=0.01"), "needs a pose source"),
    ):
        with pytest.raises(ValueError, match=what):
            sensing.resolve(*bad)


@pytest.mark.slow  # a check another default test flies past; slow tier: the 6 minutes
def test_onboard_rates_play_the_plan_out_and_hold_the_estimate(twin_plant):
    """``mpc_every=3``: between solves the commands are the last solution's next inputs;
    ``estimator_period=0.2``: the disturbance handed to the MPC changes every 10 steps."""
    prof = sensing.resolve("ideal", {"mpc_every": 3, "estimator_period": 0.2})
    ctrl = controllers.mpc_controller("dob", twin_plant).with_onboard(
        sensing.onboard(prof, twin_plant.params)
    )
    assert ctrl.onboard.solve_every == 3 and ctrl.estimator.every == 10
    sc = scenarios.scenario("circle", (4.0, 0.0))
    x0 = scenarios.start_state(sc)
    ref = types.reference_points(sc.trajectory, 0.02 * jnp.arange(ctrl.horizon + 1))
    state = ctrl.init(x0, ref)
    obs = types.Observation(x=x0, accel=jnp.zeros(3))
    step = jax.jit(ctrl.step)  # one compile; run eagerly, the MPC step is thousands of ops
    u0, state, _ = step(state, obs, ref)
    plan = np.asarray(state.mpc.inputs)
    u1, state, _ = step(state, obs, ref)
    u2, state, _ = step(state, obs, ref)
    np.testing.assert_array_equal(np.asarray([u0, u1, u2]), plan[:3])
    u3, state, _ = step(state, obs, ref)
    assert not np.allclose(np.asarray(u3), plan[3])  # re-solved from the shifted plan

    res = cl.run(twin_plant, ctrl, [sc], seconds=1.2, sensing=prof)
    d = np.asarray(res.disturbance[0])
    changes = np.flatnonzero(np.any(np.abs(np.diff(d, axis=0)) > 0, axis=1)) + 1
    assert len(changes) >= 4 and np.all(changes % 10 == 0)


def test_the_oracle_knows_the_plant_and_is_the_floor(twin_plant):
    """The oracle's model residual is the plant's own acceleration error (hover in wind,
    with a payload and extra drag), and it tracks better than the observer."""
    # the plain model's residual (the actuator model wraps it, tests/test_actuators.py)
    ctrl = controllers.mpc_controller("oracle", twin_plant, actuator_model="off")
    dyn = ctrl.mpc.dynamics
    x = pw.nominal.hover_state((0.0, 0.0, 1.0))
    for wind, mass, drag in (((5.0, 0.0, 0.0), 1.0, 1.0), ((2.0, -3.0, 0.0), 1.2, 1.3)):
        u = jnp.array([9.81 * mass, 0.0, 0.0, 0.0])
        truth = mpc_controller.OracleInput(
            truth=vehicle.Truth(
                wind=jnp.asarray(wind), mass_scale=jnp.asarray(mass), drag_scale=jnp.asarray(drag)
            ),
            correction=jnp.zeros(3),
        )
        ps = pw.plant.init(twin_plant, x, pw.wind.constant(*wind))
        ps = ps.replace(rotor=jnp.full(4, twin_plant.params.rotor_hover * mass))
        _, out = pw.plant.step(twin_plant, ps, u, pw.wind.constant(*wind), mass, drag)
        actual = np.asarray(out.accel - pw.nominal.accel(x, u))
        np.testing.assert_allclose(np.asarray(dyn.residual(x, u, truth)), actual, atol=0.05)
    kw = dict(plant=twin_plant, seconds=LONG_S)  # the suite's long shape
    oracle = cl.track("oracle", "warped_ellipse", (5.0, 0.0), **kw)
    dob = cl.track("dob", "warped_ellipse", (5.0, 0.0), **kw)
    assert float(oracle.rmse) < float(dob.rmse)


def test_collect_records_estimates_and_keeps_the_truth_apart(tmp_path):
    from piwan_jax.learn import collect, dataset

    cfg = collect.CollectConfig(
        wind_x=(4.0,), wind_y=(0.0,), trajectories=("circle",), seconds=LONG_S, backend="jax",
        sensing="mocap", chunk=1,
    )  # fmt: skip
    data = collect.collect(cfg, progress=False)
    assert data.states.shape == data.true_states.shape == (1, 50, 10)
    assert not np.allclose(data.states, data.true_states)
    noise = float(np.sqrt(np.mean((data.accel - data.true_accel) ** 2)))
    assert 0.05 < noise < 0.6  # the vibration, averaged over a step
    path = dataset.save(data, tmp_path / "d.npz")
    back = dataset.load(path)
    np.testing.assert_array_equal(back.true_accel, data.true_accel)
    # Table I's labels are the truth; training's the recorded ones.
    _, labels, _, _ = dataset.all_windows(back, 5)
    _, measured, _, _ = dataset.all_windows(back, 5, truth=False)
    np.testing.assert_array_equal(labels, back.true_accel[0, 4:])
    np.testing.assert_array_equal(measured, back.accel[0, 4:])


@pytest.mark.slow  # float64 finite differences: the slow tier
def test_closed_loop_gradients_with_sensing_match_finite_differences():
    """d(loss)/d(correction) through the sensed loop (IMU, estimator, delays) in float64."""
    from piwan_jax.learn import tuning

    with jax.enable_x64(True):
        plant = pw.plant.make("jax")
        mpc = mpc_controller.default_mpc(plant, horizon=6, step_lengths=(1.0,))
        est = pw.estimators.disturbance.make("dob", gain=0.8, n_t=3)
        prof = sensing.resolve("onboard")
        traj = pw.trajectories.anonymous(pw.trajectories.get("circle"))
        start = tuning.hand_set(est)
        params = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64) + 0.1, start)
        from jax.flatten_util import ravel_pytree

        flat, unravel = ravel_pytree(params)

        def loss(v):
            return tuning.episode_loss(
                unravel(v), plant, mpc, est, traj, pw.wind.constant(4.0, 1.0), 2.0, steps=10,
                burn_in=2, sensing=prof, sensing_seed=3,
            )  # fmt: skip

        value_and_grad = stored_jit(jax.value_and_grad(loss), "test-sensing-grad")
        grad = np.asarray(value_and_grad(flat)[1])
        eps = 1e-6
        for i in (0, 1, 7, 10, 13):  # Q and R (the 5 Hz estimator refreshes after the window)
            e = jnp.zeros_like(flat).at[i].set(eps)
            fd = (float(value_and_grad(flat + e)[0]) - float(value_and_grad(flat - e)[0])) / (
                2 * eps
            )
            assert abs(grad[i]) > 1e-9, i
            np.testing.assert_allclose(grad[i], fd, rtol=1e-3, atol=1e-3 * np.abs(grad).max())
