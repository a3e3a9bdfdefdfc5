import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import piwan_jax as pw
from piwan_jax.model import nominal, physics
from piwan_jax.sim import plant as core

X0 = nominal.hover_state((0.0, 0.0, 1.5))


def _hover_controls(n):
    return jnp.tile(nominal.hover_input(), (n, 1))


@pytest.mark.parametrize("backend", ["mjx", "jax"])
def test_hover_holds_position_in_still_air(backend, mjx_plant, twin_plant):
    plant = mjx_plant if backend == "mjx" else twin_plant
    out = pw.plant.rollout(plant, X0, _hover_controls(100), pw.wind.still())
    drift = jnp.linalg.norm(out.states[:, :3] - X0[:3], axis=-1)
    assert float(drift.max()) < 0.01


def test_wind_pushes_downwind(mjx_plant):
    out = pw.plant.rollout(mjx_plant, X0, _hover_controls(100), pw.wind.constant(5.0, 0.0))
    dx = out.states[-1, :3] - X0[:3]
    assert float(dx[0]) > 0.5  # downwind
    assert abs(float(dx[1])) < 0.01 and abs(float(dx[2])) < 0.05


def test_nominal_error_in_5ms_wind_is_in_band(twin_plant):
    # Hover input in 5 m/s wind: what the nominal model misses of v' (1-3 m/s^2).
    out = pw.plant.rollout(twin_plant, X0, _hover_controls(5), pw.wind.constant(5.0, 0.0))
    a_nom = jax.vmap(nominal.accel)(out.states[:-1], _hover_controls(5))
    err = float(jnp.linalg.norm(out.accel[0] - a_nom[0]))
    assert 1.0 < err < 3.0, err


def test_heavier_vehicle_sinks(twin_plant):
    out = pw.plant.rollout(twin_plant, X0, _hover_controls(10), pw.wind.still(), mass_scale=1.25)
    # The controller maps thrust with the nominal mass: a = g / 1.25 - g.
    np.testing.assert_allclose(out.accel[0][2], 9.81 / 1.25 - 9.81, rtol=2e-3)


def _random_substep_inputs(params, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    q = q / np.linalg.norm(q)
    qpos = np.concatenate([rng.normal(size=3), q])
    qvel = np.concatenate([rng.normal(size=3), rng.normal(size=3)])
    act = rng.uniform(1.0, 6.0, size=4)
    ctrl = rng.uniform(0.0, params.rotor_max, size=4)
    f_ext = rng.normal(size=3)
    return qpos, qvel, act, ctrl, f_ext


def test_mjx_matches_mujoco_c_on_one_substep(mjx_plant):
    """Golden test: the MJX model and MuJoCo C agree on one physics step of the same MJCF."""
    params = mjx_plant.params
    model = pw.plant.mj_model(params)
    qpos, qvel, act, ctrl, f_ext = _random_substep_inputs(params)
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:], data.act[:], data.ctrl[:] = qpos, qvel, act, ctrl
    data.xfrc_applied[1, :3] = f_ext
    mujoco.mj_step(model, data)

    mjx = core._mjx()
    d = mjx.make_data(mjx_plant.model).replace(
        qpos=jnp.asarray(qpos, jnp.float32),
        qvel=jnp.asarray(qvel, jnp.float32),
        act=jnp.asarray(act, jnp.float32),
        ctrl=jnp.asarray(ctrl, jnp.float32),
        xfrc_applied=jnp.zeros((2, 6), jnp.float32).at[1, :3].set(jnp.asarray(f_ext)),
    )
    d = jax.jit(mjx.step)(mjx_plant.model, d)
    np.testing.assert_allclose(d.qpos, data.qpos, atol=1e-5)
    np.testing.assert_allclose(d.qvel, data.qvel, atol=1e-4)
    np.testing.assert_allclose(d.act, data.act, atol=1e-5)


def test_twin_substep_matches_mujoco_c(twin_plant):
    params = twin_plant.params
    model = pw.plant.mj_model(params)
    qpos, qvel, act, ctrl, f_ext = _random_substep_inputs(params, seed=3)
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:], data.act[:], data.ctrl[:] = qpos, qvel, act, ctrl
    data.xfrc_applied[1, :3] = f_ext
    mujoco.mj_step(model, data)
    with jax.enable_x64(True):
        qp, qv, rot = core._twin_substep(
            params, *(jnp.asarray(a) for a in (qpos, qvel, act, ctrl, f_ext)), 1.0
        )
        np.testing.assert_allclose(qp, data.qpos, atol=1e-10)
        np.testing.assert_allclose(qv, data.qvel, atol=1e-10)
        np.testing.assert_allclose(rot, data.act, atol=1e-10)


def test_mjx_and_twin_agree_over_2s_in_turbulence(mjx_plant, twin_plant):
    traj = pw.trajectories.get("lemniscate")
    wind = pw.wind.dryden((5.0, 2.0, 0.0), sigma=1.0, seed=1)
    kw = dict(seconds=2.0, mass_scale=1.2, drag_scale=1.1)
    a = pw.closed_loop.fly(traj, wind, plant=mjx_plant, **kw)
    b = pw.closed_loop.fly(traj, wind, plant=twin_plant, **kw)
    assert float(jnp.abs(a.positions - b.positions).max()) < 1e-5
    assert float(jnp.abs(a.accel - b.accel).max()) < 1e-3


def test_rotor_saturation_and_rate_loop_bounds():
    params = pw.model.vehicle.QuadParams(
        rate_loop="p"
    )  # the stateless loop (the PID's: test_rate_loop)
    rotor = physics.rate_controller(
        params, jnp.array(60.0), jnp.array([20.0, -20.0, 5.0]), jnp.zeros(3)
    )
    assert float(rotor.min()) >= 0.0 and float(rotor.max()) <= params.rotor_max * (1 + 1e-6)
    assert float(rotor.max()) > 0.99 * params.rotor_max  # this command saturates
    # The mixer inverts: hover thrust splits evenly.
    hover = physics.rate_controller(params, jnp.array(9.81), jnp.zeros(3), jnp.zeros(3))
    np.testing.assert_allclose(hover, params.rotor_hover, rtol=1e-5)


@pytest.mark.slow  # float64 finite differences: the slow tier
def test_grad_of_twin_rollout_wrt_wind_matches_finite_differences():
    with jax.enable_x64(True):
        plant = pw.plant.make("jax")
        controls = jnp.tile(jnp.array([10.2, 0.1, -0.05, 0.0]), (25, 1))
        x0 = nominal.hover_state((0.0, 0.0, 1.5))

        def loss(vx):
            wind = pw.wind.still().replace(mean=jnp.stack([vx, 1.0, 0.0]))
            out = core._rollout(plant, x0, controls, wind, 1.0, 1.0)
            return jnp.sum(out.states[-1, :3] ** 2) + jnp.sum(out.accel**2) * 1e-3

        vx = jnp.asarray(3.0)
        grad = jax.grad(loss)(vx)
        h = 1e-5
        fd = (loss(vx + h) - loss(vx - h)) / (2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-6)
    assert abs(float(grad)) > 1e-3


def test_second_call_does_not_recompile(twin_plant):
    controls = _hover_controls(20)
    pw.plant.rollout(twin_plant, X0, controls, pw.wind.constant(1.0, 0.0))
    before = core._rollout_jit._cache_size()
    pw.plant.rollout(twin_plant, X0 + 0.0, controls * 1.01, pw.wind.dryden((2.0, 0, 0), 0.5, 4))
    pw.plant.rollout(twin_plant, X0, controls, pw.wind.constant(3.0, 1.0), mass_scale=1.1)
    assert core._rollout_jit._cache_size() == before


def test_vmap_over_winds_and_scales(twin_plant):
    winds = pw.wind.stack([pw.wind.constant(v, 0.0) for v in (0.0, 2.0, 4.0)])
    scales = jnp.array([1.0, 1.1, 0.9])
    run = jax.vmap(lambda w, s: core._rollout(twin_plant, X0, _hover_controls(30), w, s, 1.0))
    batched = run(winds, scales)
    for i, v in enumerate((0.0, 2.0, 4.0)):
        one = pw.plant.rollout(
            twin_plant, X0, _hover_controls(30), pw.wind.constant(v, 0.0), float(scales[i])
        )
        np.testing.assert_allclose(batched.states[i], one.states, atol=1e-5)


def test_bad_plant_arguments(twin_plant):
    with pytest.raises(ValueError, match="backend"):
        pw.plant.make("bullet")
    with pytest.raises(ValueError, match=r"shape \(10,\)"):
        pw.plant.rollout(twin_plant, jnp.zeros(9), _hover_controls(3), pw.wind.still())
    with pytest.raises(ValueError, match="unit norm"):
        pw.plant.rollout(twin_plant, jnp.zeros(10), _hover_controls(3), pw.wind.still())
    with pytest.raises(ValueError, match="NaN"):
        pw.plant.rollout(twin_plant, X0.at[0].set(jnp.nan), _hover_controls(3), pw.wind.still())
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        pw.plant.rollout(twin_plant, X0, jnp.zeros((3, 3)), pw.wind.still())
    with pytest.raises(ValueError, match="mass_scale"):
        pw.plant.rollout(twin_plant, X0, _hover_controls(3), pw.wind.still(), mass_scale=10.0)
    with pytest.raises(ValueError, match="thrust_to_weight"):
        pw.plant.make("jax", pw.model.vehicle.QuadParams(thrust_to_weight=0.9))
