"""The flatness baseline: the trajectory's differential-flatness feed-forward plus a
geometric position, velocity and attitude feedback (no model, no solver, no state).

It is the controller under every other one (``closed_loop.fly``), and the one that shows
how far wind pushes the vehicle off when nothing estimates it (``FeedbackGains(0, 0, 0)``
is pure feed-forward).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from piwan_jax.base import defaults
from piwan_jax.control import mpc as mpc_lib
from piwan_jax.control.types import ControlInfo, Observation, Onboard, Reference
from piwan_jax.model import nominal


@struct.dataclass
class FeedbackGains:
    """Gains of the flatness-based tracking controller (traced, so changing them never
    recompiles)."""

    pos: float = 4.0  # 1/s^2
    vel: float = 3.0  # 1/s
    att: float = 8.0  # 1/s, attitude error to body-rate command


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


@struct.dataclass
class Flatness:
    """Flatness feed-forward plus position, velocity and attitude feedback (no state)."""

    gains: FeedbackGains
    thrust_max: float = struct.field(pytree_node=False, default=defaults.THRUST_MAX)
    preview_dt: float = struct.field(pytree_node=False, default=defaults.CONTROL_DT)
    horizon: int = struct.field(pytree_node=False, default=0)  # previews only the present

    def init(self, x0, reference: Reference):
        return jnp.zeros((), x0.dtype)

    def step(self, state, obs: Observation, reference: Reference):
        u = flatness_control(
            obs.x, reference.states[0], reference.inputs[0], self.gains, self.thrust_max
        )
        return u, state, ControlInfo.none(u.dtype)

    def cost_weights(self) -> mpc_lib.Weights:
        return mpc_lib.Weights.paper()

    def with_onboard(self, onboard: Onboard) -> Flatness:
        """The law runs at every control period and has no estimator, so a solve or refresh
        period changes nothing; it does not compensate an actuation delay."""
        if onboard.delay:
            raise ValueError(
                "the flatness baseline does not compensate an actuation delay: fly it with "
                "actuation_delay=0 (or an MPC controller, which predicts over the delay)"
            )
        return self


def flatness_controller(plant, gains: FeedbackGains | None = None) -> Flatness:
    """The flatness + PD baseline for ``plant`` (a ``sim.plant.Plant``: only its vehicle's
    ``params`` are read, the thrust bound and the control period)."""
    return Flatness(
        gains=FeedbackGains() if gains is None else gains,
        thrust_max=float(plant.params.thrust_max),
        preview_dt=plant.params.control_dt,
    )
