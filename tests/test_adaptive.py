"""The learned residual along the horizon and online adaptation (issue 15): the horizon
residual against the model evaluated directly, convergence of both adaptations to injected
errors, bounded forgetting, the staged MPC model, gradients against finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import LONG_S, stored_jit

import piwan_jax as pw
from piwan_jax.control import controllers, layout, mpc_controller
from piwan_jax.control import mpc as mpc_lib
from piwan_jax.estimators import disturbance as E
from piwan_jax.learn import tuning
from piwan_jax.loop import closed_loop
from piwan_jax.model import checkpoint, dynamics, nominal
from piwan_jax.model import networks as models

SPEC = models.ModelSpec(kind="tcn", window=6, channels=8, dilations=(1, 2), head=(16,))


def _model(dtype=jnp.float32, spec=SPEC):
    params = models.init(spec, jax.random.key(0))
    params = jax.tree.map(lambda a: jnp.asarray(a, dtype)[None], params)  # one seed
    norm = jax.tree.map(lambda a: jnp.asarray(a, dtype), models.Normalizer.identity())
    return checkpoint.TrainedModel(params=params, norm=norm, spec=spec)


def _hover(dtype=jnp.float32):
    x = jnp.zeros(10, dtype).at[3].set(1.0).at[2].set(1.0)
    return x, nominal.hover_input().astype(dtype)


def _fly(est, state, xs, us, accel_of):
    """Observe the steps ``(xs[k], us[k])`` with measured accelerations ``accel_of``."""
    step = jax.jit(lambda st, x, u, a: E.observe(est, st, x, u, a))
    for x, u in zip(xs, us, strict=True):
        window = jnp.concatenate([state.history[1:], models.features(x, u)[None]])
        f_model = models.predict(est.spec, est.params, est.norm, window)
        state = step(state, x, u, accel_of(x, u, f_model))
    return state


def test_horizon_residual_equals_the_model_at_those_points():
    model = _model()
    est = E.make("model", model=model, horizon_points=(0, 2, 5, 9), horizon_gain=0.7)
    x0, u0 = _hover()
    rng = np.random.default_rng(0)
    state = E.init(est, x0, u0)
    xs = x0[None] + 0.05 * jnp.asarray(rng.standard_normal((8, 10)), jnp.float32)
    us = u0[None] + 0.3 * jnp.asarray(rng.standard_normal((8, 4)), jnp.float32)
    state = _fly(est, state, xs, us, lambda x, u, f: f)
    h = 10
    states = x0[None] + 0.1 * jnp.asarray(rng.standard_normal((h + 1, 10)), jnp.float32)
    inputs = u0[None] + 0.5 * jnp.asarray(rng.standard_normal((h, 4)), jnp.float32)
    got = np.asarray(E.horizon_residual(est, state, states, inputs))
    rows = np.asarray(models.features(states[:-1], inputs))
    hist = np.asarray(state.history)
    for i, j in enumerate(est.horizon_points):
        seq = np.concatenate([hist, rows[: j + 1]])[-SPEC.window :]  # history, then the plan
        direct = models.predict(SPEC, est.params, est.norm, jnp.asarray(seq))
        want = np.asarray(direct - nominal.accel(states[j], inputs[j]))
        np.testing.assert_allclose(got[i], want, rtol=1e-5, atol=1e-6)
    # Handed over: Λ (f_w + β (r_k - r_0)), linear between the points, exact at them.
    hz = E.along_horizon(est, state, states, inputs)
    beta = np.asarray(est.horizon_gain)
    at_points = np.asarray(state.estimate) + beta * (got - got[:1])
    np.testing.assert_allclose(np.asarray(hz.offsets)[[0, 2, 5, 9]], at_points, atol=1e-6)
    # stage 7 is halfway between the points 5 and 9
    np.testing.assert_allclose(
        np.asarray(hz.offsets)[7], at_points[2] + 0.5 * (at_points[3] - at_points[2]), atol=1e-6
    )


def test_lowpass_adaptation_converges_to_a_constant_error_and_tracks_a_step():
    """Noise-free: the model's error is a constant ``c``; the low-pass at ``ω`` rad/s is
    within 1 % of it after ``ln(100) / ω`` seconds (here 0.23 s, 12 steps), and follows a
    step change of ``c`` as fast."""
    bandwidth = 20.0
    est = E.make("model", model=_model(), adaptation="lowpass", adapt={"bandwidth": bandwidth})
    x0, u0 = _hover()
    state = E.init(est, x0, u0)
    c1, c2 = jnp.array([0.8, -0.5, 0.3]), jnp.array([-1.2, 0.4, 0.0])
    n = int(np.ceil(np.log(100.0) / bandwidth / est.dt)) + 1
    xs, us = jnp.tile(x0, (n, 1)), jnp.tile(u0, (n, 1))
    state = _fly(est, state, xs, us, lambda x, u, f: f + c1)
    np.testing.assert_allclose(state.correction, c1, atol=0.01 * float(jnp.linalg.norm(c1)))
    state = _fly(est, state, xs, us, lambda x, u, f: f + c2)
    np.testing.assert_allclose(state.correction, c2, atol=0.01 * float(jnp.linalg.norm(c2 - c1)))
    # What the MPC is handed: the model's residual plus the correction.
    np.testing.assert_allclose(
        E.disturbance(est, state), state.estimate + state.held_correction, atol=1e-6
    )


def _thrust_sweep(n, dtype=jnp.float32):
    """Hover with the thrust swept, so that an offset and a thrust gain are separable."""
    x0, u0 = _hover(dtype)
    t = jnp.arange(n) * 0.02
    thrust = nominal.GRAVITY * (1.0 + 0.3 * jnp.sin(2 * jnp.pi * 1.0 * t))
    us = jnp.tile(u0, (n, 1)).at[:, 0].set(thrust.astype(dtype))
    return jnp.tile(x0, (n, 1)), us


def test_rls_adaptation_identifies_an_offset_and_a_thrust_gain_and_tracks_a_step():
    """Noise-free, forgetting 0.95 (memory about 20 steps): an offset and a payload's
    thrust gain (20 % more mass: ``g = 1 / 1.2 - 1``) within 2 % after 2 s; a step of 1 m/s^2
    in the offset is followed to 0.02 m/s^2 within 2 s (about 5 memory lengths)."""
    est = E.make(
        "model", model=_model(), adaptation="rls", basis=("bias", "thrust"),
        adapt={"forgetting": 0.95, "prior": 1.0},
    )  # fmt: skip
    x0, u0 = _hover()
    state = E.init(est, x0, u0)
    g, c = 1.0 / 1.2 - 1.0, jnp.array([0.5, -0.3, 0.4])
    xs, us = _thrust_sweep(100)
    thrust_acc = lambda x, u: nominal.accel(x, u) - nominal.gravity()  # noqa: E731
    state = _fly(est, state, xs, us, lambda x, u, f: f + c + g * thrust_acc(x, u))
    offset, _, gain = E._split_theta(est, state.theta)
    np.testing.assert_allclose(gain, g, atol=0.02 * abs(g))
    np.testing.assert_allclose(offset, c, atol=0.02 * float(jnp.linalg.norm(c)))
    assert float(E.thrust_gain(est, state)) == pytest.approx(g, abs=0.02 * abs(g))
    c2 = jnp.array([-0.5, 0.2, 0.0])
    state = _fly(est, state, xs, us, lambda x, u, f: f + c2 + g * thrust_acc(x, u))
    offset, _, gain = E._split_theta(est, state.theta)
    np.testing.assert_allclose(offset, c2, atol=0.02)
    np.testing.assert_allclose(gain, g, atol=0.02 * abs(g))


def test_forgetting_stays_bounded_over_a_60_s_episode_without_excitation():
    """A constant regressor (hover, fixed thrust) leaves the thrust direction unexcited:
    plain forgetting would wind its covariance up by 0.95^-3000; it stays under the prior."""
    est = E.make(
        "model", model=_model(), adaptation="rls", basis=("bias", "model", "thrust"),
        adapt={"forgetting": 0.95, "prior": 2.0},
    )  # fmt: skip
    x0, u0 = _hover()
    state = E.init(est, x0, u0)
    c = jnp.array([0.2, 0.1, -0.3])

    def body(st, _):
        window = jnp.concatenate([st.history[1:], models.features(x0, u0)[None]])
        f = models.predict(est.spec, est.params, est.norm, window)
        st = E.observe(est, st, x0, u0, f + c)
        return st, jnp.trace(st.cov)

    state, traces = jax.lax.scan(body, state, None, length=3000)
    assert np.all(np.isfinite(np.asarray(state.theta)))
    assert float(np.max(traces)) <= 2.0 * est.n_theta * (1 + 1e-5)
    assert np.linalg.eigvalsh(np.asarray(state.cov)).min() > -1e-6
    # The flown step again: offset and model gain, plus the thrust gain's acceleration.
    acc, gain = E._corrected(est, state, state.residuals[-1])
    prediction = acc + gain * (nominal.accel(x0, u0) - nominal.gravity())
    np.testing.assert_allclose(prediction, state.residuals[-1] + c, atol=1e-3)


def test_horizon_dynamics_is_the_nominal_model_per_stage_with_exact_jacobians():
    x, u = _hover()
    x = (
        x.at[7:]
        .set(jnp.array([1.0, -0.5, 0.2]))
        .at[3:7]
        .set(nominal.quat_normalize(jnp.array([0.95, 0.1, -0.2, 0.05])))
    )
    d, g = jnp.array([0.3, -0.2, 0.5]), -0.15
    dyn = dynamics.HorizonDynamics(0.02)
    p = dynamics.HorizonInput(offsets=d, thrust_gain=jnp.asarray(g))
    want = dynamics.NominalDynamics(0.02)(x, u.at[0].multiply(1 + g), d)
    np.testing.assert_allclose(dyn(x, u, p), want, atol=1e-6)
    jx, ju = dyn.jacobians(x, u, p)
    fx, fu = jax.jacfwd(lambda x, u: dyn(x, u, p), argnums=(0, 1))(x, u)
    np.testing.assert_allclose(jx, fx, atol=2e-5)
    np.testing.assert_allclose(ju, fu, atol=2e-5)
    # A rollout reads stage k's row; constant rows are the held model.
    mpc = mpc_lib.make(dynamics.HorizonDynamics(0.02), horizon=5)
    inputs = jnp.tile(u, (5, 1))
    staged = dynamics.HorizonInput(offsets=jnp.tile(d, (5, 1)), thrust_gain=jnp.zeros(5))
    np.testing.assert_allclose(
        mpc_lib.rollout(mpc, x, inputs, staged),
        mpc_lib.rollout(mpc_lib.make(horizon=5), x, inputs, d),
        atol=1e-6,
    )
    changed = staged.replace(offsets=staged.offsets.at[3].add(1.0))
    a, b = mpc_lib.rollout(mpc, x, inputs, staged), mpc_lib.rollout(mpc, x, inputs, changed)
    np.testing.assert_allclose(a[:4], b[:4], atol=1e-7)  # stage 3 changes states 4.. only
    assert float(jnp.abs(a[4] - b[4]).max()) > 1e-4


def test_adaptive_controller_flies_and_a_staged_estimator_needs_the_staged_model():
    plant = pw.plant.make("jax")
    est = E.make(
        "model", model=_model(), horizon_points=(0, 4, 9), adaptation="lowpass",
        adapt={"bandwidth": 10.0},
    )  # fmt: skip
    mpc = mpc_controller.default_mpc(plant, horizon=10)
    res = closed_loop.track("pi-wan-adaptive", "circle", (3.0, 0.0), plant=plant, mpc=mpc,
                            estimator=est, seconds=LONG_S)  # fmt: skip
    assert np.all(np.isfinite(np.asarray(res.states))) and float(res.rmse) < 0.5
    bare = mpc_controller.MPCController(mpc=mpc, estimator=est, correction=jnp.zeros(3))
    with pytest.raises(ValueError, match="HorizonDynamics"):
        bare.init(_hover()[0], None)  # refused before the reference is read


def test_derived_controllers_read_their_sidecar(tmp_path):
    import json
    import shutil

    shutil.copytree(layout.shipped_root() / "pi-wan", tmp_path / "pi-wan")
    side = {
        "controllers": {
            "pi-wan-adaptive": {
                "params": {
                    "gain": [0.9, 0.8, 1.1],
                    "horizon_gain": [0.2, 0.3, 0.4],
                    "bandwidth": 7.5,
                }
            }
        }
    }
    (tmp_path / "pi-wan" / "adaptation.json").write_text(json.dumps(side))  # fmt: skip
    est = controllers.make_estimator("pi-wan-adaptive", models_dir=tmp_path)
    np.testing.assert_allclose(est.gain, [0.9, 0.8, 1.1], rtol=1e-6)
    np.testing.assert_allclose(est.horizon_gain, [0.2, 0.3, 0.4], rtol=1e-6)
    assert est.adapt.describe()["bandwidth"] == pytest.approx(7.5, rel=1e-5)
    plain = controllers.make_estimator("pi-wan-adaptive", models_dir=tmp_path, tuned={})
    assert plain.adapt.describe()["bandwidth"] == pytest.approx(20.0, rel=1e-5)
    assert controllers.make_estimator("pi-wan-horizon", models_dir=tmp_path).adaptation == "none"
    (tmp_path / "pi-wan" / "adaptation.json").write_text("{not json")
    with pytest.raises(ValueError, match="cannot read tuned parameters"):
        controllers.make_estimator("pi-wan-adaptive", models_dir=tmp_path)
    with pytest.raises(ValueError, match="horizon_points"):
        E.make("model", model=_model(), horizon_points=(3, 1))
    with pytest.raises(ValueError, match="learned model"):
        E.make("dob", adaptation="lowpass")


@pytest.mark.slow  # float64 finite differences: the slow tier
def test_gradients_through_the_adaptive_loop_match_finite_differences():
    """d(tracking error)/d(Λ, β, bandwidth) through the horizon residual, the low-pass
    adaptation, the staged MPC and the plant, against central differences (float64)."""
    with jax.enable_x64(True):
        plant = pw.plant.make("jax")
        mpc = mpc_controller.default_mpc(plant, horizon=4, step_lengths=(1.0,))
        small = models.ModelSpec(kind="tcn", window=3, channels=4, dilations=(1,), head=(8,))
        est = E.make(
            "model", model=_model(jnp.float64, small), horizon_points=(0, 3), adaptation="lowpass",
            adapt={"bandwidth": 8.0}, gain=0.8, horizon_gain=0.6,
        )  # fmt: skip
        est = est.replace(
            adapt=jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), est.adapt),
            gain=est.gain.astype(jnp.float64),
            horizon_gain=est.horizon_gain.astype(jnp.float64),
        )
        traj = pw.trajectories.anonymous(pw.trajectories.get("lemniscate"))
        start = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), tuning.hand_set(est))
        from jax.flatten_util import ravel_pytree

        flat, unravel = ravel_pytree(start)

        def loss(v):
            return tuning.episode_loss(
                unravel(v), plant, mpc, est, traj, pw.wind.constant(4.0, 1.0), 3.0,
                steps=8, burn_in=2,
            )  # fmt: skip

        value_and_grad = stored_jit(jax.value_and_grad(loss), "test-adaptive-grad")
        grad = np.asarray(value_and_grad(flat)[1])
        names = ravel_pytree(jax.tree.map(lambda a: np.full(a.shape, 0), start))[0]
        # indices: adapt (3: bandwidth, forgetting, prior), gain (3), horizon_gain (3), ...
        leaves = jax.tree_util.tree_flatten_with_path(start)[0]
        offsets, i = {}, 0
        for path, leaf in leaves:
            offsets[jax.tree_util.keystr(path)] = i
            i += leaf.size
        assert names.size == i
        checks = [offsets[".adapt.log_bandwidth"], offsets[".gain"], offsets[".gain"] + 2,
                  offsets[".horizon_gain"], offsets[".horizon_gain"] + 1]  # fmt: skip
        eps = 1e-6
        for k in checks:
            e = jnp.zeros_like(flat).at[k].set(eps)
            fd = (float(value_and_grad(flat + e)[0]) - float(value_and_grad(flat - e)[0])) / (
                2 * eps
            )
            assert abs(grad[k]) > 1e-10, k
            np.testing.assert_allclose(grad[k], fd, rtol=1e-3, atol=1e-3 * np.abs(grad).max())
