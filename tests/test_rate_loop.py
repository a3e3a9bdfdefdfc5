"""The plant's body-rate loops: the PID in PX4's form (the default since issue 46;
``physics.rate_controller``, ``vehicle.QuadParams.rate_law``), and the P loop every result
before it was flown with."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import LONG_S

import piwan_jax as pw
from piwan_jax.base.notices import Notice
from piwan_jax.control import controllers, layout, mpc_controller
from piwan_jax.loop import closed_loop as cl
from piwan_jax.model import nominal, physics
from piwan_jax.model.vehicle import QuadParams, closed_loop_bandwidth
from piwan_jax.sim import plant as plant_lib

PID = QuadParams(rate_loop="pid")
P = QuadParams(rate_loop="p")


def _hold_under_moment(params: QuadParams, moment, seconds: float) -> np.ndarray:
    """The twin's body rates ``(steps, 3)`` at hover, rate command zero, under a steady
    body moment ``moment`` ``(3,)`` N m (its physics substeps, the rate loop's own period)."""
    dtype = jnp.float32
    x0 = nominal.hover_state(jnp.zeros(3))
    wind = pw.wind.still()
    ps = plant_lib.init(plant_lib.make("jax", params), x0, wind)
    u = nominal.hover_input()
    t_ext = jnp.asarray(moment, dtype)

    @jax.jit
    def fly(start):
        def sub(c, _):
            qpos, qvel, rotor, loop = c
            ctrl, loop = physics.rate_controller(params, u[0], u[1:], qvel[3:], loop)
            world = nominal.rotate(qpos[nominal.QUAT], t_ext)
            new = plant_lib._twin_substep(
                params, qpos, qvel, rotor, ctrl, jnp.zeros(3, dtype), 1.0, world
            )
            return (*new, loop), new[1][3:]

        return jax.lax.scan(sub, start, None, length=int(round(seconds / params.physics_dt)))[1]

    return np.asarray(fly((ps.qpos, ps.qvel, ps.rotor, ps.rate_state)))


def test_the_pid_rejects_a_steady_moment_that_the_p_loop_leaves():
    """A steady moment about each axis (0.01 N m, the size of the ``full`` law's at 5 m/s):
    the P loop holds a steady rate error; the PID's falls below 2 % of it within 3 s about
    roll and pitch (the flapping moment's axes) and within 8 s about yaw, whose integrator
    at PX4's I/P ratio (0.5 1/s) is slower."""
    for axis, within in ((0, 3.0), (1, 3.0), (2, 8.0)):
        moment = np.zeros(3)
        moment[axis] = 0.01
        p_rates = _hold_under_moment(P, moment, within)[:, axis]
        pid_rates = _hold_under_moment(PID, moment, within)[:, axis]
        steady = p_rates[-1]
        assert steady > 0 and abs(p_rates[-50] - steady) < 1e-3 * steady  # the P loop settled
        # the P loop's steady error is the moment over its gain: k_p w = M / J
        assert steady == pytest.approx(0.01 / P.inertia[axis] / 20.0 * (
            1.0 if axis < 2 else 20.0 / 8.0), rel=2e-3)  # fmt: skip
        assert abs(pid_rates[-1]) < 0.02 * steady, (axis, pid_rates[-1] / steady)
    # and yaw at 3 s, what its slower integrator leaves: 24 %
    yaw = np.zeros(3)
    yaw[2] = 0.01
    ratio = _hold_under_moment(PID, yaw, 3.0)[-1, 2] / _hold_under_moment(P, yaw, 3.0)[-1, 2]
    assert 0.15 < ratio < 0.35


def _integrate(params, thrust, rate_cmd, steps: int):
    """``steps`` loop periods of the rate controller alone, the body held still: (the last
    rotor set-points, the loop's state, the largest and smallest set-point over them)."""

    @jax.jit
    def run(loop):
        def body(loop, _):
            rotor, loop = physics.rate_controller(
                params, jnp.asarray(thrust), jnp.asarray(rate_cmd), jnp.zeros(3), loop
            )
            return loop, rotor

        loop, rotors = jax.lax.scan(body, loop, None, length=steps)
        return rotors[-1], loop, rotors.max(), rotors.min()

    return run(physics.rate_loop_init(jnp.zeros(3)))


def test_the_integrator_stays_in_its_limit_and_does_not_wind_up_under_saturation():
    params = PID
    law = params.rate_law
    # A roll-rate command the rotors cannot give at 90 % collective thrust: the roll torque
    # saturates, so its integrator takes none of the (positive) error.
    rotor, loop, _, _ = _integrate(params, 0.9 * params.thrust_max, [30.0, 0.0, 0.0], 200)
    assert float(rotor.max()) >= 0.999 * params.rotor_max
    assert float(loop.integral[0]) == 0.0
    # Unsaturated, an error integrates at i (1 s of 0.5 rad/s: i / 2) ...
    cmd = [0.5, -0.5, 0.5]
    _, loop, high, low = _integrate(params, 9.81, cmd, 500)
    assert float(high) < params.rotor_max and float(low) > 0
    np.testing.assert_allclose(loop.integral, np.array(law.i) * np.array(cmd), rtol=2e-3)
    # ... and stops at its limit (here a twentieth of PX4's MC_*_INT_LIM)
    small = dataclasses.replace(params, px4_rate_int_lim=(0.015, 0.015, 0.015))
    _, loop, _, _ = _integrate(small, 9.81, cmd, 500)
    np.testing.assert_allclose(np.abs(loop.integral), small.rate_law.i_limit, rtol=1e-6)


def test_the_pid_keeps_the_p_loops_bandwidth_and_pxs_ratios():
    """PX4's gains (MC_*RATE_P/I/D, MC_*_INT_LIM) times the vehicle's torque authority, K
    chosen so the -3 dB bandwidth is the P loop's; the I/P and D/P ratios are PX4's."""
    law, tau = PID.rate_law, PID.motor_tau
    authority = PID.torque_authority
    assert authority[0] == pytest.approx(2 * 0.11 * PID.rotor_max / 0.0055)
    for ax, (p_gain, ratio_i, ratio_d) in enumerate(
        ((20.0, 0.2 / 0.15, 0.003 / 0.15), (20.0, 0.2 / 0.15, 0.003 / 0.15), (8.0, 0.5, 0.0))
    ):
        assert closed_loop_bandwidth(tau, law.p[ax], law.i[ax], law.d[ax]) == pytest.approx(
            closed_loop_bandwidth(tau, p_gain), rel=2e-3
        )
        assert law.i[ax] / law.p[ax] == pytest.approx(ratio_i)
        assert law.d[ax] / law.p[ax] == pytest.approx(ratio_d)
        assert law.i_limit[ax] == pytest.approx(0.3 * authority[ax])
    assert law.p[0] == pytest.approx(31.9, abs=0.1) and law.p[2] == pytest.approx(7.64, abs=0.01)
    assert P.rate_law.p == (20.0, 20.0, 8.0) and not P.rate_law.integrates
    assert QuadParams().rate_loop == "pid" and QuadParams().rate_law.integrates  # the default
    with pytest.raises(ValueError, match="rate loop"):
        QuadParams(rate_loop="pi").validate()
    with pytest.raises(ValueError, match="px4_rate_i"):
        QuadParams(px4_rate_i=(0.2, -1.0, 0.1)).validate()
    explicit = dataclasses.replace(PID, px4_rate_k=(1.0, 1.0, 1.0)).rate_law
    assert explicit.p[0] == pytest.approx(0.15 * authority[0])


def test_the_pid_loop_flies_its_golden_and_the_p_loop_keeps_its_own(twin_plant):
    """The 1 s DOB-MPC episode of test_sensing's golden (the hand-set observer, the paper's
    weights), on the P loop (its value kept: rate_loop="p" is the plant every result before
    the PID flew) and on the PID, the default plant's, beside it (this machine's float32)."""
    est = pw.estimators.disturbance.make("dob")
    kw = dict(seconds=LONG_S, estimator=est, weights="paper")
    p_plant = pw.plant.make("jax", rate_loop="p")
    p = cl.track("dob", "warped_ellipse", (5.0, 0.0), plant=p_plant, **kw)
    np.testing.assert_allclose(p.states[-1, :3], [0.043041, 0.047862, 1.540120], atol=2e-4)
    assert twin_plant.params.rate_loop == "pid"
    pid = cl.track("dob", "warped_ellipse", (5.0, 0.0), plant=twin_plant, **kw)
    np.testing.assert_allclose(pid.states[-1, :3], PID_GOLDEN, atol=2e-4)
    assert float(np.abs(np.asarray(pid.states) - np.asarray(p.states)).max()) > 1e-4


# Golden: the last state of that episode under the PID when it was written (this machine).
PID_GOLDEN = [0.042044, 0.048572, 1.540046]


def test_the_plant_keys_find_a_rate_loops_own_model_else_the_p_loops(tmp_path, capsys):
    """The lookup rule's rate-loop level: ``<root>[/<aero>][/pid][/<profile>]``; a PID
    request without a model of its own falls back to the P loop's with a notice."""
    assert layout.model_path(tmp_path, "pi-wan", "mocap", "full", "pid") == (
        tmp_path / "full" / "pid" / "mocap" / "pi-wan"
    )
    # the default loop is the PID; the P loop's level is the one not written
    assert layout.model_path(tmp_path, "pi-wan") == tmp_path / "pid" / "pi-wan"
    assert layout.model_path(tmp_path, "pi-wan", rate_loop="p") == tmp_path / "pi-wan"
    (tmp_path / "pi-wan").mkdir()
    assert controllers.model_directory("pi-wan", tmp_path) == tmp_path / "pi-wan"  # fallback
    (tmp_path / "pid" / "pi-wan").mkdir(parents=True)
    assert controllers.model_directory("pi-wan", tmp_path) == tmp_path / "pid" / "pi-wan"
    assert controllers.model_directory("pi-wan", tmp_path, rate_loop="p") == tmp_path / "pi-wan"
    with pytest.warns(Notice, match="mocap full-aero pid-rate-loop"):
        chosen = controllers.model_directory("pi-wan", tmp_path, "mocap", "full", "pid")
    assert chosen == tmp_path / "pid" / "pi-wan"
    keys = layout.plant_keys(pw.plant.make("jax", aero="full", rate_loop="pid").params)
    assert keys == {"aero": "full", "rate_loop": "pid"}


def test_the_command_line_flies_and_records_the_rate_loop():
    from piwan_jax.cli import build_parser
    from piwan_jax.cli.common import _aero_flag, _plant

    parser = build_parser()
    for command in ("demo", "track", "fly", "collect", "sweep", "evaluate", "reproduce"):
        args = parser.parse_args([command, "--rate-loop", "pid", "--backend", "jax"])
        assert args.rate_loop == "pid", command
    args = parser.parse_args(["track", "--rate-loop", "pid", "--aero", "full", "--backend", "jax"])
    assert _plant(args).params.rate_loop == "pid"
    assert _aero_flag(args) == " --aero full"  # the PID is the default
    default = parser.parse_args(["track", "--backend", "jax"])
    assert _aero_flag(default) == "" and _plant(default).params.rate_loop == "pid"
    p_loop = parser.parse_args(["track", "--rate-loop", "p", "--backend", "jax"])
    assert _aero_flag(p_loop) == " --rate-loop p" and _plant(p_loop).params.rate_loop == "p"
    with pytest.raises(SystemExit):
        parser.parse_args(["track", "--rate-loop", "pi"])


@pytest.mark.slow  # three controllers on the 23-state actuator model, MJX
def test_the_oracle_is_the_floor_under_full_with_the_actuator_model():
    """Under ``full`` with the PID and the actuator model the oracle's model holds the law's
    forces and moments: it tracks better than DOB-MPC and physics-dob (3 s, mocap)."""
    plant = pw.plant.make("jax", aero="full", rate_loop="pid")
    kw = dict(plant=plant, seconds=3.0, sensing="mocap", actuator_model="on")
    rmse = {
        name: float(cl.track(name, "fast_circle", (5.0, 0.0), **kw).rmse)
        for name in ("oracle", "dob", "physics-dob")
    }
    assert rmse["oracle"] < rmse["dob"] and rmse["oracle"] < rmse["physics-dob"], rmse
    ctrl = controllers.mpc_controller("oracle", plant, actuator_model="on")
    assert isinstance(ctrl.mpc.dynamics.inner, mpc_controller.OracleMomentDynamics)
    assert ctrl.mpc.dynamics.actuator_dim == 13 and math.isfinite(rmse["oracle"])


def test_mjx_and_twin_agree_under_the_pid_and_full(mjx_plant):
    """The PID's state rides both backends' substeps alike: test_aero's turbulence episode
    under ``full`` and the PID, within test_plant's tolerances."""
    traj = pw.trajectories.get("lemniscate")
    wind = pw.wind.dryden((5.0, 2.0, 0.0), sigma=1.0, seed=1)
    kw = dict(seconds=2.0, mass_scale=1.2, drag_scale=1.1)
    a = pw.closed_loop.fly(
        traj, wind, plant=pw.plant.make("mjx", aero="full", rate_loop="pid"), **kw
    )
    b = pw.closed_loop.fly(
        traj, wind, plant=pw.plant.make("jax", aero="full", rate_loop="pid"), **kw
    )
    assert float(jnp.abs(a.positions - b.positions).max()) < 1e-5
    assert float(jnp.abs(a.accel - b.accel).max()) < 1e-3
    p_plant = pw.plant.make("jax", aero="full", rate_loop="p")
    p_loop = pw.closed_loop.fly(traj, wind, plant=p_plant, **kw)
    assert float(jnp.abs(b.positions - p_loop.positions).max()) > 1e-3  # another loop


def test_train_writes_where_a_flight_of_the_datas_plant_looks():
    """``piwan train`` without ``--out``: the lookup rule's first level for the plant and
    sensing the data were flown under (the PID's data into ``pid/``; a log, which says
    neither, into the level-less place)."""
    import argparse
    import json

    from piwan_jax.cli.learn import _default_out
    from piwan_jax.learn import dataset

    def out(meta, given=None):
        ds = dataset.Dataset(
            states=jnp.zeros((1, 2, 10)), inputs=jnp.zeros((1, 2, 4)), accel=jnp.zeros((1, 2, 3)),
            nominal=jnp.zeros((1, 2, 3)), wind=jnp.zeros((1, 2, 3)),
            episode_wind=jnp.zeros((1, 3)), names=("circle",), meta=json.dumps(meta),
        )  # fmt: skip
        return _default_out(argparse.Namespace(out=given, variant="pi-wan"), ds)

    pid_mocap = {"rate_loop": "pid", "aero": "basic", "sensing": {"profile": "mocap"}}
    # the user's own root, never the shipped checkpoints/
    assert out(pid_mocap) == "runs/models/pid/mocap/pi-wan"
    assert out({"rate_loop": "pid", "aero": "full"}) == "runs/models/full/pid/pi-wan"
    assert out({}) == "runs/models/pi-wan"  # a log: the level-less place
    assert out(pid_mocap, given="mine") == "mine"
