"""The nominal quadrotor model of the paper (eq. 1) and the quaternion algebra it needs.

Notation (shared by every module of piwan_jax):

* state ``x = [p(3), q(4), v(3)]`` in the world frame (z up); ``q = (w, x, y, z)`` is the
  body-to-world rotation, Hamilton product;
* input ``u = [T, wx, wy, wz]``: ``T`` the mass-normalised collective thrust along body z in
  m/s^2, ``w`` the body rates in rad/s;
* ``p' = v``, ``q' = 0.5 q ⊗ (0, w)``, ``v' = R(q) [0, 0, T] + g`` with ``g = [0, 0, -9.81]``.

Every function takes the component axis first: ``x`` ``(10,)``, ``u`` ``(4,)``. The model's
functions (``accel``, ``xdot``, ``step``, ``step_jacobians``) and the quaternion algebra also
take trailing batch axes, ``x`` ``(10, *batch)``, ``u`` ``(4, *batch)``, and return the same
layout (``(10, 10, *batch)`` for a Jacobian): the batch-minor layout of the batched MPC
(``mpc``), where the batch is the vector lanes. Batch-major arrays go through ``jax.vmap``.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from piwan_jax.base import defaults
from piwan_jax.base.linalg import lanes, small_matmul
from piwan_jax.base.linalg import small_matvec as _mv

GRAVITY = defaults.GRAVITY  # m/s^2
STATE_DIM = 10
INPUT_DIM = 4

# Slices into the state vector, so callers never hard-code offsets.
POS = slice(0, 3)
QUAT = slice(3, 7)
VEL = slice(7, 10)


def gravity() -> jax.Array:
    """World-frame gravity vector ``(3,)``."""
    return jnp.array([0.0, 0.0, -GRAVITY])


def quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    """Hamilton product ``a ⊗ b`` of two ``(4,)`` quaternions ``(w, x, y, z)``."""
    aw, ax, ay, az = a[0], a[1], a[2], a[3]
    bw, bx, by, bz = b[0], b[1], b[2], b[3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_conj(q: jax.Array) -> jax.Array:
    """Conjugate (the inverse of a unit quaternion)."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_normalize(q: jax.Array) -> jax.Array:
    """Unit quaternion in the direction of ``q`` ``(4, *batch)``."""
    return q / jnp.linalg.norm(q, axis=0, keepdims=True)


def quat_exp(r: jax.Array) -> jax.Array:
    """Unit quaternion ``(4,)`` of a rotation vector ``r (3,)`` (angle ``|r|`` about ``r``),
    with the series form near zero so that its value and gradient stay finite there."""
    half = 0.5 * r
    n2 = jnp.sum(half**2)
    small = n2 < 1e-12
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    sinc = jnp.where(small, 1.0 - n2 / 6.0, jnp.sin(n) / n)
    return jnp.concatenate([jnp.cos(jnp.where(small, 0.0, n))[None], sinc * half])


def quat_to_rot(q: jax.Array) -> jax.Array:
    """Rotation matrix ``(3, 3)`` of a unit quaternion (body-to-world)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)]),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)]),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]),
        ]
    )


def rot_to_quat(r: jax.Array) -> jax.Array:
    """Unit quaternion with ``w >= 0`` of a rotation matrix ``(3, 3)``.

    Uses the trace branch only: valid for rotations within 180 degrees of identity minus a
    margin, which covers every attitude a flying quadrotor reaches (tilt < 90 degrees, yaw
    near zero). Branch-free so that it stays smooth under ``jax.jvp``.
    """
    tr = r[0, 0] + r[1, 1] + r[2, 2]
    w = 0.5 * jnp.sqrt(jnp.maximum(1.0 + tr, 1e-12))
    s = 0.25 / w
    q = jnp.stack([w, (r[2, 1] - r[1, 2]) * s, (r[0, 2] - r[2, 0]) * s, (r[1, 0] - r[0, 1]) * s])
    return quat_normalize(q)


def rotate(q: jax.Array, v: jax.Array) -> jax.Array:
    """Rotate a body-frame vector ``(3,)`` into the world frame."""
    # A broadcast sum rather than ``@``: XLA fuses it, where a 3 x 3 ``dot`` is a separate
    # CPU kernel whose call overhead exceeds its arithmetic (it matters inside the MPC).
    return jnp.sum(quat_to_rot(q) * v[None, :], axis=1)


def rotate_inv(q: jax.Array, v: jax.Array) -> jax.Array:
    """Rotate a world-frame vector ``(3,)`` into the body frame."""
    return jnp.sum(quat_to_rot(q) * v[:, None], axis=0)


def hover_state(position=(0.0, 0.0, 0.0)) -> jax.Array:
    """Level, motionless state ``(10,)`` at ``position``."""
    p = jnp.asarray(position, dtype=float)
    return jnp.concatenate([p, jnp.array([1.0, 0.0, 0.0, 0.0]), jnp.zeros(3)])


def hover_input() -> jax.Array:
    """The input ``(4,)`` that holds the nominal model in hover."""
    return jnp.array([GRAVITY, 0.0, 0.0, 0.0])


def _check_shapes(x, u) -> None:
    # Shapes are static, so this costs nothing under jit; a wrong layout would otherwise
    # index silently into the wrong components. A batch-major pair (B, 10), (B, 4) can never
    # pass: it would need B = 10 and B = 4 at once.
    xs, us = jnp.shape(x), jnp.shape(u)
    if not xs or not us or xs[0] != STATE_DIM or us[0] != INPUT_DIM or xs[1:] != us[1:]:
        raise ValueError(
            f"x must have shape (10,) = [p, q, v] and u shape (4,) = [T, wx, wy, wz] (or "
            f"(10, *batch) and (4, *batch), batch-minor), got {xs} and {us}; batch a "
            "batch-major array with jax.vmap"
        )


def body_z(q: jax.Array) -> jax.Array:
    """The body z axis ``(3,)`` in the world frame (third column of ``R(q)``), written out: no
    scatter and no 3 x 3 product, which keeps batched Jacobians of the MPC model cheap."""
    w, qx, qy, qz = q[0], q[1], q[2], q[3]
    return jnp.stack(
        [2.0 * (qx * qz + w * qy), 2.0 * (qy * qz - w * qx), 1.0 - 2.0 * (qx * qx + qy * qy)]
    )


def accel(x: jax.Array, u: jax.Array) -> jax.Array:
    """Nominal linear acceleration ``v'`` ``(3,)``: thrust along body z plus gravity."""
    _check_shapes(x, u)
    return u[:1] * body_z(x[QUAT]) + lanes(gravity().astype(u.dtype), u.ndim - 1)


def xdot(x: jax.Array, u: jax.Array) -> jax.Array:
    """Time derivative ``(10,)`` of the state under the nominal model (paper eq. 1)."""
    _check_shapes(x, u)
    q = x[QUAT]
    omega = jnp.concatenate([jnp.zeros_like(u[:1]), u[1:4]])
    qdot = 0.5 * quat_mul(q, omega)
    return jnp.concatenate([x[VEL], qdot, accel(x, u)])


def rk4(f: Callable[[jax.Array, jax.Array], jax.Array], dt: float):
    """Discretise ``x' = f(x, u)`` with one classical Runge-Kutta step of length ``dt``.

    Returns ``step(x, u) -> x_next``; the quaternion is renormalised after the step, as the
    continuous model preserves its norm only exactly.
    """

    def step_fn(x: jax.Array, u: jax.Array) -> jax.Array:
        k1 = f(x, u)
        k2 = f(x + 0.5 * dt * k1, u)
        k3 = f(x + 0.5 * dt * k2, u)
        k4 = f(x + dt * k3, u)
        x_next = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return jnp.concatenate([x_next[POS], quat_normalize(x_next[QUAT]), x_next[VEL]])

    return step_fn


def step(x: jax.Array, u: jax.Array, dt: float) -> jax.Array:
    """One RK4 step ``(10,)`` of the nominal model (the paper's ``x_{k+1}``)."""
    return rk4(xdot, dt)(x, u)


def body_z_jacobian(q: jax.Array) -> jax.Array:
    """``d body_z / d q`` ``(3, 4)`` of the body z axis in the world frame (see ``accel``)."""
    w, qx, qy, qz = q[0], q[1], q[2], q[3]
    zero = jnp.zeros_like(w)
    return 2.0 * jnp.stack(
        [
            jnp.stack([qy, qz, w, qx]),
            jnp.stack([-qx, -w, qz, qy]),
            jnp.stack([zero, -2.0 * qx, -2.0 * qy, zero]),
        ]
    )


def _rate_jacobian(q: jax.Array) -> jax.Array:
    """``d (0.5 q ⊗ (0, w)) / d w`` ``(4, 3)``: it is linear in ``w``, so this is exact."""
    w, qx, qy, qz = q[0], q[1], q[2], q[3]
    return 0.5 * jnp.stack(
        [
            jnp.stack([-qx, -qy, -qz]),
            jnp.stack([w, -qz, qy]),
            jnp.stack([qz, w, -qx]),
            jnp.stack([-qy, qx, w]),
        ]
    )


def _rotation_partials(q: jax.Array) -> list[jax.Array]:
    """``d R(q) / d q_j`` ``(3, 3)`` for ``j = w, x, y, z`` (``quat_to_rot``'s entries are
    quadratic in ``q``, so each is linear in it)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    zero = jnp.zeros_like(w)

    def mat(rows):
        return 2.0 * jnp.stack([jnp.stack(r) for r in rows])

    return [
        mat([[zero, -z, y], [z, zero, -x], [-y, x, zero]]),
        mat([[zero, y, z], [y, -2.0 * x, -w], [z, w, -2.0 * x]]),
        mat([[-2.0 * y, x, w], [x, zero, z], [-w, z, -2.0 * y]]),
        mat([[-2.0 * z, -w, x], [w, -2.0 * z, y], [x, y, zero]]),
    ]


def rotate_jacobian(q: jax.Array, v: jax.Array) -> jax.Array:
    """``d rotate(q, v) / d q`` ``(3, 4)`` at a fixed body-frame ``v`` ``(3,)``."""
    return jnp.stack([_mv(d, v) for d in _rotation_partials(q)], axis=1)


def rotate_inv_jacobian(q: jax.Array, v: jax.Array) -> jax.Array:
    """``d rotate_inv(q, v) / d q`` ``(3, 4)`` at a fixed world-frame ``v`` ``(3,)``."""
    return jnp.stack([_mv(jnp.swapaxes(d, 0, 1), v) for d in _rotation_partials(q)], axis=1)


def jacobian_pattern(dt: float):
    """The block pattern (``linalg.BlockPattern``) of ``step_jacobians``' state Jacobian over
    ``[p, q, v]``: ``d p'/d p = I``, ``d p'/d v = dt I``, ``d v'/d v = I``, neither ``q'`` nor
    ``v'`` depends on ``p``, ``q'`` not on ``v``; only the quaternion columns are dense."""
    return (3, 4, 3), ((1.0, None, float(dt)), (0.0, None, 0.0), (0.0, None, 1.0))


def _rate_matrix(rates: jax.Array) -> jax.Array:
    """``M`` ``(4, 4)`` with ``M q = 0.5 q ⊗ (0, w)``: the quaternion ODE is ``q' = M q``."""
    wx, wy, wz = rates[0], rates[1], rates[2]
    zero = jnp.zeros_like(wx)
    return 0.5 * jnp.stack(
        [
            jnp.stack([zero, -wx, -wy, -wz]),
            jnp.stack([wx, zero, wz, -wy]),
            jnp.stack([wy, -wz, zero, wx]),
            jnp.stack([wz, wy, -wx, zero]),
        ]
    )


def quaternion_stages(q: jax.Array, rates: jax.Array, dt: float):
    """RK4's stage quaternions of ``q' = M(w) q`` over one step of ``dt`` with the rates
    ``w`` held, and the step's normalised quaternion, each with its Jacobians by ``q`` and
    ``w``, in closed form (see ``step_jacobians``): ``(stages, (quat_q (4, 4), quat_w (4,
    3)))``, ``stages`` four ``(q_i (4,), d q_i / d q (4, 4), d q_i / d w (4, 3))``;
    batch-minor too."""
    dtype = q.dtype
    batch = jnp.shape(q)[1:]
    nb = len(batch)
    m = _rate_matrix(rates)  # (4, 4)
    mq = _mv(m, q)  # (4,)
    mq_rates = _rate_jacobian(q)  # d (M q) / d w (4, 3)
    s = 0.25 * jnp.sum(rates * rates, axis=0)
    s_rates = 0.5 * rates  # d s / d w (3,)
    eye4 = jnp.broadcast_to(lanes(jnp.eye(4, dtype=dtype), nb), (4, 4) + batch)
    h2, h3, h4 = dt * dt, dt**3, dt**4

    def quaternion(alpha, beta, d_alpha, d_beta):
        """``alpha q + beta M q`` and its Jacobians w.r.t. ``q`` (4, 4) and ``w`` (4, 3);
        ``d_alpha``, ``d_beta`` are the coefficients' slopes in ``s`` (Python 0 when nil)."""

        def lead(c, n):  # a per-problem coefficient against an array with n more axes
            return c if isinstance(c, float) else c[(None,) * n]

        value = lead(alpha, 1) * q + lead(beta, 1) * mq
        d_q = lead(alpha, 2) * eye4 + lead(beta, 2) * m
        d_w = lead(beta, 2) * mq_rates
        if d_alpha is not None:
            d_w = d_w + (lead(d_alpha, 1) * q)[:, None] * s_rates[None]
        if d_beta is not None:
            d_w = d_w + (lead(d_beta, 1) * mq)[:, None] * s_rates[None]
        return value, d_q, d_w

    # Stage quaternions: q, (1 + h M / 2) q, (1 + h M / 2 + h^2 M^2 / 4) q, (1 + h M + ...) q.
    stages = [
        quaternion(1.0, 0.0, None, None),
        quaternion(1.0, 0.5 * dt, None, None),
        quaternion(1.0 - 0.25 * h2 * s, 0.5 * dt, -0.25 * h2, None),
        quaternion(1.0 - 0.5 * h2 * s, dt - 0.25 * h3 * s, -0.5 * h2, -0.25 * h3),
    ]
    # The raw update is the exponential's fourth-order Taylor polynomial in h M.
    raw, raw_q, raw_w = quaternion(
        1.0 - 0.5 * h2 * s + h4 * s * s / 24.0,
        dt - h3 * s / 6.0,
        -0.5 * h2 + h4 * s / 12.0,
        -h3 / 6.0,
    )
    norm = jnp.linalg.norm(raw, axis=0, keepdims=True)  # (1, *batch)
    unit = raw / norm
    normalize = (eye4 - unit[:, None] * unit[None, :]) / norm[None]
    return stages, (small_matmul(normalize, raw_q), small_matmul(normalize, raw_w))


# Over 50 lines: RK4's four stages written out block by block, in order, so that the MPC's
# linearisation reads as the derivation it checks against.
def step_jacobians(x: jax.Array, u: jax.Array, dt: float) -> tuple[jax.Array, jax.Array]:
    """Exact Jacobians ``(d x' / d x (10, 10), d x' / d u (10, 4))`` of ``step(x, u, dt)``.

    Written out from the model's structure instead of pushing 14 dense tangents through RK4
    (``jax.jacfwd``). The quaternion obeys ``q' = M(w) q`` with ``M`` fixed over the step and
    ``M^2 = -s I``, ``s = |w|^2 / 4`` (a pure quaternion squares to ``-|w|^2``), so every RK4
    stage quaternion is ``alpha_i(s) q + beta_i(s) M q`` in closed form, and so is the raw
    update: the Jacobians need no chain through the stages (``quaternion_stages``). The
    acceleration depends only on the stage quaternion and the thrust, position and velocity
    enter linearly. An additive acceleration held over the step (PI-WAN's ``Λ f_w``) shifts
    ``v`` and ``p`` but leaves both Jacobians unchanged.
    """
    _check_shapes(x, u)
    dtype = x.dtype
    batch = jnp.shape(x)[1:]
    nb = len(batch)
    thrust = u[0]

    def const(c):  # a constant matrix broadcast over the batch lanes
        c = jnp.asarray(c, dtype)
        return jnp.broadcast_to(lanes(c, nb), c.shape + batch)

    h2 = dt * dt
    stages, (quat_q, quat_w) = quaternion_stages(x[QUAT], u[1:4], dt)

    # Stage accelerations a_i = T body_z(q_i) + g (+ p): derivatives w.r.t. q, w and T.
    acc_q, acc_w, acc_thrust = [], [], []
    for qi, qi_q, qi_w in stages:
        bz_q = thrust[None, None] * body_z_jacobian(qi)  # (3, 4)
        acc_q.append(small_matmul(bz_q, qi_q))
        acc_w.append(small_matmul(bz_q, qi_w))
        acc_thrust.append(body_z(qi))
    weights = (1.0, 2.0, 2.0, 1.0)

    def rk4_sum(terms):  # v' = v + dt/6 sum c_i a_i
        return (dt / 6.0) * sum(c * t for c, t in zip(weights, terms, strict=True))

    def pos_sum(terms):  # p' = p + dt v + dt^2/6 (a_1 + a_2 + a_3)
        return (h2 / 6.0) * sum(terms[:3])

    eye3, zero3 = const(jnp.eye(3)), const(jnp.zeros((3, 3)))
    zero43 = const(jnp.zeros((4, 3)))
    jac_x = jnp.concatenate(
        [
            jnp.concatenate([eye3, pos_sum(acc_q), dt * eye3], axis=1),
            jnp.concatenate([zero43, quat_q, zero43], axis=1),
            jnp.concatenate([zero3, rk4_sum(acc_q), eye3], axis=1),
        ]
    )
    jac_u = jnp.concatenate(
        [
            jnp.concatenate([pos_sum(acc_thrust)[:, None], pos_sum(acc_w)], axis=1),
            jnp.concatenate([const(jnp.zeros((4, 1))), quat_w], axis=1),
            jnp.concatenate([rk4_sum(acc_thrust)[:, None], rk4_sum(acc_w)], axis=1),
        ]
    )
    return jac_x, jac_u
