"""The rate loop's disturbance estimated online (``estimators.moment``): the observer on the
actuator model, the held moment in the prediction model, and a hover on the ``full`` plant,
whose aerodynamic moment the estimate must find before the rate loop itself has settled."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import piwan_jax as pw
from piwan_jax.control import controllers
from piwan_jax.estimators import moment as moment_lib
from piwan_jax.model import dynamics, nominal, physics, trajectories, vehicle

PARAMS = vehicle.QuadParams().validate()
DT = PARAMS.control_dt


def _actuated(inner=None):
    return dynamics.for_vehicle(inner or dynamics.nominal_dynamics(DT), PARAMS)


def _integrator_settles(dyn, m, within=0.1):
    """Seconds the plant's rate loop takes to absorb a step moment ``m`` in its integrator
    (``I`` within ``within`` of ``-m``), by the exact actuator system."""
    ad, bd, _, _ = dynamics.actuator_system(dyn.motor_tau, dyn.law, DT, dyn.loop_dt)
    a = np.asarray(dyn.steady(jnp.asarray([9.81, 0.0, 0.0, 0.0])))
    u = np.asarray([9.81, 0.0, 0.0, 0.0])
    for k in range(5000):
        a = ad @ a + bd @ np.concatenate([u, m])
        integral = a[dynamics._INT : dynamics._INT + 3]
        if np.max(np.abs(integral + m)) <= within * np.max(np.abs(m)):
            return (k + 1) * DT
    raise AssertionError("the rate loop never absorbed the moment")


def test_the_observer_finds_a_steady_moment_on_the_exact_actuator_system():
    dyn = _actuated()
    obs = moment_lib.MomentObserver()
    ad, bd, _, _ = dynamics.actuator_system(dyn.motor_tau, dyn.law, DT, dyn.loop_dt)
    m_true = np.asarray([3.0, -2.0, 0.5])  # rad/s^2
    u = np.asarray([9.81, 0.1, -0.05, 0.0])
    truth = np.asarray(dyn.steady(jnp.asarray(u)))
    a_hat, m_hat = jnp.asarray(truth), jnp.zeros(3)
    rng = np.random.default_rng(0)
    found = None
    for k in range(200):
        truth = ad @ truth + bd @ np.concatenate([u, m_true])
        a_pred, _ = dyn.lag(a_hat, jnp.asarray(u), DT, m_hat)
        rates = truth[1:4] + 0.0076 * rng.standard_normal(3)  # mocap's gyro, per control step
        integral = truth[dynamics._INT : dynamics._INT + 3]
        a_hat, m_hat = moment_lib.correct(obs, dyn, DT, a_pred, m_hat, rates, integral)
        if found is None and np.max(np.abs(np.asarray(m_hat) - m_true)) < 0.1 * 3.0:
            found = (k + 1) * DT
    np.testing.assert_allclose(m_hat, m_true, atol=0.15)
    # long before the loop's integrator has taken the moment over
    assert found is not None and found < 0.2 * _integrator_settles(dyn, m_true)
    assert 0 < moment_lib.settling_time(obs, dyn, DT) < 2.0
    with pytest.raises(ValueError, match="moment_sigma must be a positive number"):
        moment_lib.MomentObserver(moment_sigma=0.0)


def test_a_held_moment_turns_the_prediction_and_keeps_its_closed_form_jacobians():
    dyn = _actuated()
    x = jnp.concatenate([jnp.asarray(trajectories.get("circle").flat(0.3)[0]), dyn.steady(
        jnp.asarray([9.7, 0.2, -0.1, 0.05]))])  # fmt: skip
    u = jnp.asarray([10.0, 0.3, -0.2, 0.1])
    d = jnp.asarray([0.2, -0.1, 0.0])
    held = dynamics.MomentInput(inner=d, moment=jnp.asarray([4.0, -3.0, 1.0]))
    # the rates turn by the moment: the next body rates differ from the plain model's
    plain, turned = dyn(x, u, d), dyn(x, u, held)
    rates = slice(nominal.STATE_DIM + 1, nominal.STATE_DIM + 4)
    assert np.all(np.sign(np.asarray(turned[rates] - plain[rates])) == [1, -1, 1])
    # a zero moment is the plain model
    zero = dynamics.MomentInput(inner=d, moment=jnp.zeros(3))
    np.testing.assert_allclose(dyn(x, u, zero), plain, rtol=1e-6, atol=1e-7)
    jx, ju = dyn.jacobians(x, u, held)
    fx, fu = jax.jacfwd(dyn, argnums=(0, 1))(x, u, held)
    np.testing.assert_allclose(jx, fx, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ju, fu, rtol=1e-4, atol=1e-5)


def test_hovering_in_a_steady_wind_the_estimate_is_the_plant_s_aerodynamic_moment():
    plant = pw.plant.make("jax", aero="full")
    hover = trajectories.custom(lambda t: jnp.asarray([0.0, 0.0, 1.5]) + 0.0 * t, 4.0, "hover")
    wind = (5.0, 2.0)
    result = pw.closed_loop.track(
        "dob", hover, wind, plant=plant, seconds=3.0, actuator_model="on", weights="paper",
        moment_estimate="on",
    )  # fmt: skip
    assert result.spec.moment_estimate and result.spec.record()["moment_estimate"] is True
    x = np.asarray(result.states[-1])
    q, v = x[nominal.QUAT], x[nominal.VEL]
    rotor = np.full(4, PARAMS.rotor_hover)
    _, torque = physics.aero_wrench(
        plant.params, jnp.asarray(q), jnp.asarray(v), jnp.zeros(3), jnp.asarray([*wind, 0.0]),
        jnp.asarray(rotor), jnp.asarray(1.0),
    )  # fmt: skip
    m_true = np.asarray(nominal.rotate_inv(jnp.asarray(q), torque)) / np.asarray(PARAMS.inertia)
    assert np.linalg.norm(m_true) > 1.0  # a moment worth finding (rad/s^2)
    estimate = np.asarray(result.moment)  # (N, 3)
    np.testing.assert_allclose(estimate[-1], m_true, atol=0.1 * np.linalg.norm(m_true))
    # it is found before the rate loop's integrator has absorbed it
    close = np.linalg.norm(estimate - m_true, axis=1) <= 0.15 * np.linalg.norm(m_true)
    first = int(np.argmax(close)) * DT
    assert close[-1] and first < _integrator_settles(plant_dynamics(plant), m_true)
    # without the observer nothing is estimated
    off = pw.closed_loop.track(
        "dob", hover, wind, plant=plant, seconds=0.5, actuator_model="on", weights="paper",
        moment_estimate="off",
    )  # fmt: skip
    assert not off.spec.moment_estimate and np.all(np.asarray(off.moment) == 0.0)


def plant_dynamics(plant):
    return dynamics.for_vehicle(dynamics.nominal_dynamics(DT), plant.params)


def test_the_moment_estimate_is_refused_where_it_cannot_fly(twin_plant):
    with pytest.raises(ValueError, match="the oracle is told the plant's moment"):
        controllers.resolve("oracle", twin_plant, actuator_model="on", moment_estimate="on")
    with pytest.raises(ValueError, match="moment_estimate must be one of off, on, best"):
        controllers.resolve("dob", twin_plant, moment_estimate="yes")
    # asked for, without the actuator model: flown without, and said so
    with pytest.warns(UserWarning, match="without the moment estimate"):
        spec = controllers.resolve("dob", twin_plant, actuator_model="off", moment_estimate="on")
    assert spec.moment_estimate is False
    est = spec.estimator()
    mpc = pw.control.mpc_controller.default_mpc(twin_plant)
    ctrl = pw.control.mpc_controller.assemble(
        mpc, est, "held", twin_plant, moment=moment_lib.MomentObserver()
    )
    ref = pw.control.types.reference_points(trajectories.get("circle"), DT * jnp.arange(21))
    with pytest.raises(ValueError, match="a moment observer needs the actuator model"):
        ctrl.init(ref.states[0], ref)


def test_a_root_s_moment_design_is_flown_and_a_bad_one_refused(tmp_path, twin_plant):
    import json

    (tmp_path / "moment.json").write_text(
        json.dumps({"format": 1, "observer": {"moment_sigma": 3.0}})
    )
    spec = controllers.resolve(
        "dob", twin_plant, models_dir=tmp_path, actuator_model="on", moment_estimate="on"
    )
    assert spec.moment_observer == moment_lib.MomentObserver(moment_sigma=3.0)
    assert ("moment", str(tmp_path / "moment.json")) in spec.files
    ctrl = controllers.build(spec, twin_plant)
    assert ctrl.moment == spec.moment_observer
    # best: where the root's table says it flew the training cells better, on that law
    table = {"basic": {"dob": {"off": 0.02, "on": 0.01, "best": "on"},
                       "physics-dob": {"off": 0.01, "on": 0.02, "best": "off"}}}  # fmt: skip
    (tmp_path / "moment.json").write_text(
        json.dumps({"format": 1, "observer": {"moment_sigma": 3.0}, "controllers": table})
    )

    def best(name, **kw):
        return controllers.resolve(name, twin_plant, models_dir=tmp_path, **kw).moment_estimate

    from piwan_jax.control import settings_files

    reads, read = [], settings_files.read
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(
            settings_files, "read", lambda path, *a: reads.append(str(path)) or read(path, *a)
        )
        assert best("dob", actuator_model="on")
    assert reads.count(str(tmp_path / "moment.json")) == 1  # the file is read once
    assert not best("physics-dob", actuator_model="on")
    assert not best("dob", actuator_model="off")  # the estimate lives in the actuator model
    assert not best("dob", actuator_model="on", moment_estimate="off")
    assert not best("oracle", actuator_model="on")  # the oracle is told; never refused here
    (tmp_path / "moment.json").write_text(json.dumps({"observer": {"moment_sigma": -1}}))
    with pytest.raises(ValueError, match="moment_sigma must be positive"):
        controllers.resolve(
            "dob", twin_plant, models_dir=tmp_path, actuator_model="on", moment_estimate="on"
        )
    (tmp_path / "moment.json").write_text(json.dumps({"observer": {"bandwidth": 2.0}}))
    with pytest.raises(ValueError, match="not a moment observer's design"):
        controllers.resolve(
            "dob", twin_plant, models_dir=tmp_path, actuator_model="on", moment_estimate="on"
        )
