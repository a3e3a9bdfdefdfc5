"""Closed loops: a controller, the plant and the wind in one ``lax.scan`` per episode.

For now the controller is the baseline every later one is measured against: the
trajectory's differential-flatness feed-forward plus a simple geometric position feedback
(``fly``). The MPC-based controllers of the paper join here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from piwan_jax import nominal
from piwan_jax import plant as plant_lib
from piwan_jax import wind as wind_lib


@struct.dataclass
class FeedbackGains:
    """Gains of the flatness-based tracking controller (traced, so changing them never
    recompiles)."""

    pos: float = 4.0  # 1/s^2
    vel: float = 3.0  # 1/s
    att: float = 8.0  # 1/s, attitude error to body-rate command


@struct.dataclass
class FlightResult:
    """One episode: what flew, what was asked, and how far apart they were."""

    times: jax.Array  # (N,) s, at the start of each control step
    positions: jax.Array  # (N, 3) m, state at the start of each step
    references: jax.Array  # (N, 3) m
    states: jax.Array  # (N, 10)
    inputs: jax.Array  # (N, 4) applied u = [T, w]
    accel: jax.Array  # (N, 3) m/s^2, true mean acceleration of each step (the label)
    wind: jax.Array  # (N, 3) m/s
    rmse: jax.Array  # () m, position RMSE over the episode
    max_error: jax.Array  # () m, largest position error


def flatness_control(x, x_ref, u_ref, gains: FeedbackGains, thrust_max: float) -> jax.Array:
    """Feed-forward ``u_ref`` corrected by position, velocity and attitude feedback ``(4,)``."""
    g = nominal.gravity().astype(x.dtype)
    a_ref = nominal.accel(x_ref, u_ref)
    a_des = (
        a_ref
        + gains.pos * (x_ref[nominal.POS] - x[nominal.POS])
        + gains.vel * (x_ref[nominal.VEL] - x[nominal.VEL])
    )
    t_vec = a_des - g
    z_des = t_vec / jnp.linalg.norm(t_vec)
    y_des = jnp.cross(z_des, jnp.array([1.0, 0.0, 0.0], x.dtype))
    y_des = y_des / jnp.linalg.norm(y_des)
    q_des = nominal.rot_to_quat(jnp.stack([jnp.cross(y_des, z_des), y_des, z_des], axis=1))
    q = x[nominal.QUAT]
    q_err = nominal.quat_mul(nominal.quat_conj(q), q_des)
    omega = u_ref[1:] + gains.att * 2.0 * jnp.sign(q_err[0] + 1e-12) * q_err[1:]
    thrust = jnp.clip(
        t_vec @ nominal.rotate(q, jnp.array([0.0, 0.0, 1.0], x.dtype)), 0.0, thrust_max
    )
    return jnp.concatenate([thrust[None], omega])


def _fly(plant, trajectory, wind, mass_scale, drag_scale, gains, steps):
    dt = plant.params.control_dt
    x0, _ = trajectory.reference(0.0)
    ps = plant_lib.init(plant, x0, wind)

    def body(ps, k):
        t = k * dt
        x = plant_lib.state_of(ps)
        x_ref, u_ref = trajectory.reference(t)
        u = flatness_control(x, x_ref, u_ref, gains, plant.params.thrust_max)
        ps, out = plant_lib.step(plant, ps, u, wind, mass_scale, drag_scale)
        return ps, (t, x, x_ref[nominal.POS], u, out.accel, out.wind)

    _, (times, states, refs, inputs, accel, winds) = jax.lax.scan(body, ps, jnp.arange(steps))
    err = jnp.linalg.norm(states[:, nominal.POS] - refs, axis=-1)
    return FlightResult(
        times=times,
        positions=states[:, nominal.POS],
        references=refs,
        states=states,
        inputs=inputs,
        accel=accel,
        wind=winds,
        rmse=jnp.sqrt(jnp.mean(err**2)),
        max_error=err.max(),
    )


_fly_jit = jax.jit(_fly, static_argnames=("steps",))


def episode_steps(duration: float, control_dt: float, seconds: float | None = None) -> int:
    """Number of control steps of an episode (``seconds`` overrides the trajectory length)."""
    length = duration if seconds is None else seconds
    if not np.isfinite(length) or length <= 0:
        raise ValueError(f"seconds must be a positive duration, got {seconds}")
    return max(1, int(round(length / control_dt)))


def fly(
    trajectory,
    wind: wind_lib.Wind | None = None,
    *,
    plant: plant_lib.Plant | None = None,
    mass_scale=1.0,
    drag_scale=1.0,
    seconds: float | None = None,
    gains: FeedbackGains | None = None,
) -> FlightResult:
    """Fly ``trajectory`` on the plant with flatness feed-forward and position feedback.

    ``FeedbackGains(0, 0, 0)`` gives pure feed-forward, which shows how far wind pushes the
    vehicle off when nothing corrects it.
    """
    plant = plant or plant_lib.make()
    gains = FeedbackGains() if gains is None else gains
    wind = wind_lib.still() if wind is None else wind
    for name, value in (("mass_scale", mass_scale), ("drag_scale", drag_scale)):
        plant_lib.check_scale(name, value)
    steps = episode_steps(trajectory.duration, plant.params.control_dt, seconds)
    return _fly_jit(plant, trajectory, wind, mass_scale, drag_scale, gains, steps)
