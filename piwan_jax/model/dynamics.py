"""The MPC's prediction models, one MPC step long: the nominal model (``NominalDynamics``),
the model read per stage along the horizon (``HorizonDynamics`` with ``HorizonInput``, what
the disturbance estimators hand the MPC), and any model flown through the vehicle's
actuators (``ActuatedDynamics``: the rotors' lag and the body-rate loop).

They live on the model side, below both the MPC that optimises through them
(``piwan_jax.control.mpc``) and the estimators that learn or fit against them
(``piwan_jax.estimators``). A model is ``dynamics(x, u, p) -> x'``; see ``control.mpc`` for
the optional ``jacobians``, ``jacobian_pattern``, ``staged`` and ``batch_minor``.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from piwan_jax.base import linalg
from piwan_jax.model import nominal
from piwan_jax.model.vehicle import Actuators, QuadParams, RateLaw

Dynamics = Callable[[jax.Array, jax.Array, Any], jax.Array]

_lanes = linalg.lanes
_mm = linalg.small_matmul
_mv = linalg.small_matvec


@dataclasses.dataclass(frozen=True)
class NominalDynamics:
    """The paper's RK4 nominal model over one MPC step, with ``p`` an optional additive
    acceleration ``(3,)`` on ``v'`` held over the step (``f_nom + Λ f_w`` of eq. 11 when
    ``p = Λ f_w``). A frozen dataclass rather than a closure: it is static metadata of the
    MPC, and equal values must hash equal so that a rebuilt MPC reuses the compiled graph."""

    dt: float
    batch_minor = True  # takes (10, *batch) states (see ``nominal``)

    def __call__(self, x: jax.Array, u: jax.Array, p=None) -> jax.Array:
        if p is None:
            return nominal.step(x, u, self.dt)

        def xdot(x, u):
            dx = nominal.xdot(x, u)
            return jnp.concatenate([dx[: nominal.VEL.start], dx[nominal.VEL] + p])

        return nominal.rk4(xdot, self.dt)(x, u)

    @property
    def jacobian_pattern(self) -> linalg.BlockPattern:
        """The known blocks of ``jacobians``' state Jacobian (the Riccati pass skips them)."""
        return nominal.jacobian_pattern(self.dt)

    def jacobians(self, x: jax.Array, u: jax.Array, p=None) -> tuple[jax.Array, jax.Array]:
        """Exact ``(d x'/d x, d x'/d u)``; ``p`` shifts ``v`` and ``p`` additively and so
        changes neither (see ``nominal.step_jacobians``)."""
        return nominal.step_jacobians(x, u, self.dt)


@struct.dataclass
class LawPartials:
    """An acceleration law ``a(q, v, T)`` ``(3,)`` at one state and input, with its partial
    derivatives (what ``law_step_jacobians`` chains through RK4's stages)."""

    accel: jax.Array  # (3,) m/s^2, world frame
    d_quat: jax.Array  # (3, 4)
    d_vel: jax.Array  # (3, 3)
    d_thrust: jax.Array  # (3,) along the commanded collective thrust


def law_step(x, u, dt: float, law, held_accel, held_rate=None) -> jax.Array:
    """One RK4 step ``(10,)`` of the nominal model plus an acceleration law evaluated at
    every stage's state, ``law(x, u) -> (3,)``, plus an acceleration ``held_accel`` ``(3,)``
    and a body-rate offset ``held_rate`` ``(3,)`` (or ``None``) held over the step.
    Batch-minor too (``x (10, *batch)``)."""

    rates = u if held_rate is None else u.at[1:4].add(held_rate)

    def xdot(xs, _):
        dx = nominal.xdot(xs, rates)
        dv = dx[nominal.VEL] + (law(xs, u) + held_accel)
        return jnp.concatenate([dx[: nominal.VEL.start], dv])

    return nominal.rk4(xdot, dt)(x, u)


@struct.dataclass
class LawStepJacobians:
    """``law_step``'s Jacobians: by the state, the input, and the two held terms."""

    x: jax.Array  # (10, 10) d x'/d x
    u: jax.Array  # (10, 4) d x'/d u
    rate: jax.Array  # (10, 3) d x'/d held_rate (the rate columns of ``u``)
    accel: jax.Array | None = None  # (10, 3) d x'/d held_accel, where asked for


def law_step_jacobians(
    x, u, dt: float, partials, held_accel, held_rate=None, by_accel: bool = False
) -> LawStepJacobians:
    """Exact Jacobians of ``law_step`` with ``partials(x, u) -> LawPartials`` the law's
    value and derivatives at a stage, chained through RK4's stages (batch-minor too); with
    ``by_accel`` also by the held acceleration.

    Each stage ``k_i = f(x_i)``, ``x_i = x + c_i h k_{i-1}``, has ``dk_i = F_i dx_i``. No
    stage depends on ``p``; with the rates held the quaternion's stages are the nominal
    model's, in closed form (``nominal.quaternion_stages``), so only the velocity's stages
    are chained: ``dv_i`` ``(3, 11)`` by ``q``, ``v``, ``T``, ``w`` (and the held
    acceleration), about 200 multiply-adds a stage, where ``jax.jacfwd`` pushes 14 dense
    tangents through the law and the quaternion algebra at every stage."""
    dtype = x.dtype
    batch = jnp.shape(x)[1:]
    nb = len(batch)

    def const(c):
        c = jnp.asarray(c, dtype)
        return jnp.broadcast_to(_lanes(c, nb), c.shape + batch)

    v0, thrust = x[nominal.VEL], u[0]
    rates = u[1:4] if held_rate is None else u[1:4] + held_rate
    stages, (quat_q, quat_w) = nominal.quaternion_stages(x[nominal.QUAT], rates, dt)
    zeros = lambda r, c: const(jnp.zeros((r, c)))  # noqa: E731
    # dv's columns: q0 (4), v0 (3), T, w (3) [, held accel (3)]
    extra = [const(jnp.eye(3))] if by_accel else []
    dv0 = jnp.concatenate([zeros(3, 4), const(jnp.eye(3)), zeros(3, 4 + 3 * by_accel)], axis=1)
    gravity = _lanes(nominal.gravity().astype(dtype), nb)
    vi, dv = v0, dv0
    sum_dv, sum_dka = 0.0, 0.0
    weights, offsets = (1.0, 2.0, 2.0, 1.0), (0.5, 0.5, 1.0, None)
    for (qi, qi_q, qi_w), wgt, c in zip(stages, weights, offsets, strict=True):
        lp = partials(jnp.concatenate([x[nominal.POS], qi, vi]), u)
        bz = nominal.body_z(qi)
        a_q = thrust[None, None] * nominal.body_z_jacobian(qi) + lp.d_quat  # (3, 4)
        own = [_mm(a_q, qi_q), zeros(3, 3), (bz + lp.d_thrust)[:, None], _mm(a_q, qi_w)]
        dka = _mm(lp.d_vel, dv) + jnp.concatenate(own + extra, axis=1)
        sum_dv, sum_dka = sum_dv + wgt * dv, sum_dka + wgt * dka
        if c is not None:
            ka = thrust[None] * bz + gravity + (lp.accel + held_accel)
            vi, dv = v0 + (c * dt) * ka, dv0 + (c * dt) * dka
    d_pos = (dt / 6.0) * sum_dv  # p' = p + h/6 sum w_i v_i
    d_vel = dv0 + (dt / 6.0) * sum_dka
    jac_x = jnp.concatenate(
        [
            jnp.concatenate([const(jnp.eye(3)), d_pos[:, :7]], axis=1),
            jnp.concatenate([zeros(4, 3), quat_q, zeros(4, 3)], axis=1),
            jnp.concatenate([zeros(3, 3), d_vel[:, :7]], axis=1),
        ]
    )
    d_rate = jnp.concatenate([d_pos[:, 8:11], quat_w, d_vel[:, 8:11]])
    d_thrust = jnp.concatenate([d_pos[:, 7:8], zeros(4, 1), d_vel[:, 7:8]])
    d_held = None
    if by_accel:
        d_held = jnp.concatenate([d_pos[:, 11:], zeros(4, 3), d_vel[:, 11:]])
    return LawStepJacobians(
        x=jac_x, u=jnp.concatenate([d_thrust, d_rate], axis=1), rate=d_rate, accel=d_held
    )


@struct.dataclass
class HorizonInput:
    """What ``HorizonDynamics`` reads at one stage: an additive acceleration and a thrust
    gain. The MPC is handed it with a leading horizon axis, ``offsets (H, 3)``,
    ``thrust_gain (H,)``; each stage of a rollout reads its own row."""

    offsets: jax.Array  # (3,) m/s^2 (per stage), (H, 3) along the horizon
    thrust_gain: jax.Array  # () (per stage), (H,) along the horizon: thrust scaled by 1 + g


@dataclasses.dataclass(frozen=True)
class HorizonDynamics:
    """The nominal model with a disturbance that changes along the horizon: stage ``k``
    predicts with ``f_nom(x, [(1 + g_k) T, w]) + offsets_k``, both held over the step (the
    learned residual at the predicted states of the warm start, and an adapted thrust gain;
    a payload scales the thrust). ``staged``: ``p`` is a ``HorizonInput`` with a leading
    horizon axis, sliced per stage by ``rollout`` and the solver."""

    dt: float
    staged = True
    batch_minor = True

    def _scaled(self, u, p: HorizonInput):
        return u.at[0].multiply(1.0 + p.thrust_gain.astype(u.dtype))

    def __call__(self, x: jax.Array, u: jax.Array, p: HorizonInput) -> jax.Array:
        return NominalDynamics(self.dt)(x, self._scaled(u, p), p.offsets.astype(x.dtype))

    @property
    def jacobian_pattern(self) -> linalg.BlockPattern:
        return nominal.jacobian_pattern(self.dt)

    def jacobians(self, x: jax.Array, u: jax.Array, p: HorizonInput):
        """Exact: the offset changes no derivative, the gain scales the thrust column."""
        jx, ju = nominal.step_jacobians(x, self._scaled(u, p), self.dt)
        return jx, ju.at[:, 0].multiply(1.0 + p.thrust_gain.astype(u.dtype)[None])


# The actuator states of ``ActuatedDynamics`` after the plant's state ``[p, q, v]``: the
# applied thrust, the body rates and their rates of change (the rotors' torque over inertia);
# under the PID rate loop also its integrator and the rates it last measured.
ACTUATOR_DIM = 7  # of the P loop
PID_DIM = 13  # of the PID loop (``vehicle.RateLaw.integrates``)
APPLIED = slice(0, nominal.INPUT_DIM)  # of the actuator states: what the vehicle flies with
SPIN = slice(4, 7)  # of the actuator states: the rotors' torque over inertia (rad/s^2)
_RATES, _SPIN, _INT, _PREV = 1, 4, 7, 10  # where each block of three starts
MOMENT_DIM = 3  # a held angular acceleration on the body (``ActuatedDynamics.lag``)


def _law(rate_law) -> RateLaw:
    if isinstance(rate_law, RateLaw):
        return rate_law
    return RateLaw(kind="p", p=tuple(float(g) for g in np.broadcast_to(rate_law, (3,))))


def actuator_dim(rate_law) -> int:
    """The actuator states of a rate loop: 7 for the P loop, 13 for the PID."""
    return PID_DIM if _law(rate_law).integrates else ACTUATOR_DIM


@functools.lru_cache(maxsize=64)
def actuator_system(motor_tau: float, rate_law, dt: float, loop_dt: float | None = None):
    """The actuators over ``dt`` seconds of a held command ``u`` ``(4,)`` and a held
    angular acceleration ``m`` ``(3,)`` on the body (a moment the rate loop does not command,
    as the aerodynamic one), exactly: ``a' = Ad a + Bd [u, m]`` and the mean applied input
    over the step ``Cm a + Dm [u, m]``; numpy float64 ``(n, n)``, ``(n, 7)``, ``(4, n)``,
    ``(4, 7)``, ``n = actuator_dim(rate_law)``.

    The thrust is a first-order lag (``motor_tau``). Each body rate ``w`` follows the rate
    loop through the same rotors: the torque over inertia ``s`` lags what the loop asks,
    ``p e + I - d w' + ff w_cmd`` (``vehicle.RateLaw``), by ``motor_tau``, and
    ``w' = s + m`` (the loop's gyroscopic feed-forward cancels the gyroscopic term); the
    PID's integrator ``I' = i e`` and its last measured rate are states too. ``rate_law``:
    a ``vehicle.RateLaw`` or the P loop's gains ``(3,)``. Not modelled: the integrator's
    limit, anti-windup and I factor (inactive while the rotors are not saturated and the
    rate errors small), rotor saturation.

    ``loop_dt``: the period of a discrete rate loop, as the plant's, which reads ``w`` and
    sets the rotors once per physics step and integrates semi-implicitly (the thrust and
    torque of a step's start act over it, the new rates turn the vehicle; the D term
    differences the rates of two periods): ``dt`` is then a whole number of loop periods.
    ``None``: the continuous loop (zero-order hold)."""
    law = _law(rate_law)
    if loop_dt is None:
        return _continuous_system(float(motor_tau), law, float(dt))
    steps = int(round(dt / loop_dt))
    if steps < 1 or abs(steps * loop_dt - dt) > 1e-9:
        raise ValueError(f"dt = {dt} s is not a whole number of rate-loop periods {loop_dt} s")
    return _discrete_system(float(motor_tau), law, float(loop_dt), steps)


def _continuous_system(tau: float, law: RateLaw, dt: float):
    """``actuator_system``'s continuous loop, by one matrix exponential (Van Loan)."""
    from scipy.linalg import expm

    n, m = actuator_dim(law), nominal.INPUT_DIM
    k = m + MOMENT_DIM  # the inputs: the command, then the moment
    pick = np.eye(n)[:m]  # the applied inputs among the actuator states
    a, b = np.zeros((n, n)), np.zeros((n, k))
    a[0, 0], b[0, 0] = -1.0 / tau, 1.0 / tau
    for ax in range(3):
        w, sw, mom = _RATES + ax, _SPIN + ax, m + ax
        kp, ki, kd, ff = law.p[ax], law.i[ax], law.d[ax], law.ff[ax]
        a[w, sw], b[w, mom] = 1.0, 1.0
        # tau s' = p (u - w) + I - d (s + m) + ff u - s
        a[sw, w], a[sw, sw], b[sw, 1 + ax] = -kp / tau, -(1.0 + kd) / tau, (kp + ff) / tau
        b[sw, mom] = -kd / tau
        if law.integrates:
            a[sw, _INT + ax] = 1.0 / tau
            a[_INT + ax, w], b[_INT + ax, 1 + ax] = -ki, ki
            a[_PREV + ax, sw], b[_PREV + ax, mom] = 1.0, 1.0  # stays the rate itself
    # Van Loan: one exponential gives the transition and its integral over the step.
    big = np.zeros((2 * n + k, 2 * n + k))
    big[:n, :n], big[:n, n : n + k] = a, b
    big[n + k :, :n] = np.eye(n)
    e = expm(big * dt)
    ad, bd = e[:n, :n], e[:n, n : n + k]
    cm, dm = pick @ e[n + k :, :n] / dt, pick @ e[n + k :, n : n + k] / dt
    return ad, bd, cm, dm


def _discrete_system(tau: float, law: RateLaw, loop_dt: float, steps: int):
    """``actuator_system``'s discrete loop over ``steps`` periods of ``loop_dt``."""
    n, m = actuator_dim(law), nominal.INPUT_DIM
    k = m + MOMENT_DIM
    lag = -np.expm1(-loop_dt / tau)  # of the rotors over one loop period
    f, g = np.eye(n), np.zeros((n, k))
    f[0, 0], g[0, 0] = 1.0 - lag, lag
    for ax in range(3):
        w, sw, mom = _RATES + ax, _SPIN + ax, m + ax
        kp, ki, kd, ff = law.p[ax], law.i[ax], law.d[ax], law.ff[ax]
        f[w, sw], g[w, mom] = loop_dt, loop_dt
        # s' = s + lag (p (u - w) + I - d (w - w_prev) / loop_dt + ff u - s)
        f[sw, w], f[sw, sw], g[sw, 1 + ax] = -lag * (kp + kd / loop_dt), 1.0 - lag, lag * (kp + ff)
        if law.integrates:
            f[sw, _INT + ax], f[sw, _PREV + ax] = lag, lag * kd / loop_dt
            f[_INT + ax, w], g[_INT + ax, 1 + ax] = -ki * loop_dt, ki * loop_dt
            f[_PREV + ax, :] = 0.0
            f[_PREV + ax, w] = 1.0
    # z_j = F^j z_0 + (sum_{i<j} F^i) G u; the thrust of periods 0..S-1 acts, the rates of
    # 1..S turn the vehicle
    powers = [np.eye(n)]
    sums = [np.zeros((n, n))]
    for _ in range(steps):
        sums.append(sums[-1] + powers[-1])
        powers.append(f @ powers[-1])
    thrust_rows = slice(0, 1)
    rate_rows = slice(1, m)

    def driven(total):  # the command's columns and the moment's, each product on its own
        return np.concatenate([total @ g[:, :m], total @ g[:, m:]], axis=1)

    cm, dm = np.zeros((m, n)), np.zeros((m, k))
    for j in range(steps):
        cm[thrust_rows] += powers[j][thrust_rows] / steps
        dm[thrust_rows] += driven(sums[j])[thrust_rows] / steps
        cm[rate_rows] += powers[j + 1][rate_rows] / steps
        dm[rate_rows] += driven(sums[j + 1])[rate_rows] / steps
    return powers[steps], driven(sums[steps]), cm, dm


def actuator_matrices(motor_tau: float, rate_law, dt: float, loop_dt: float | None = None):
    """``actuator_system`` without its moment columns: ``(Ad, Bd, Cm, Dm)``, ``(n, n)``,
    ``(n, 4)``, ``(4, n)``, ``(4, 4)``, numpy float64 (``rate_law``: a ``vehicle.RateLaw`` or
    the P loop's gains ``(3,)``)."""
    law = _law(rate_law)
    ad, bd, cm, dm = actuator_system(float(motor_tau), law, float(dt), loop_dt)
    m = nominal.INPUT_DIM
    return ad, bd[:, :m], cm, dm[:, :m]


@struct.dataclass
class MomentInput:
    """What an ``ActuatedDynamics`` reads when a moment estimate rides with the model input:
    ``inner``'s own input and a held angular acceleration on the body, turning the rates
    beyond what the rate loop commands (``estimators.moment``: the aerodynamic moment the
    autopilot's integrator holds)."""

    inner: Any  # what the 10-state model reads (a held disturbance, physics-dob's input, ...)
    moment: jax.Array  # (3,) rad/s^2, body frame, held over the horizon


def split_moment(p) -> tuple[Any, jax.Array | None]:
    """``(inner input, held moment (3,) or None)`` of a model input."""
    if isinstance(p, MomentInput):
        return p.inner, p.moment
    return p, None


@dataclasses.dataclass(frozen=True)
class ActuatedDynamics:
    """A prediction model ``inner`` (any 10-state model of this module's signature) that
    flies what the actuators apply rather than what is commanded. The state grows by the
    actuators', ``x = [p, q, v, a]``: under the P loop ``a = [T, w (3), s (3)]`` (17 states
    in all), the applied mass-normalised thrust, the body rates and their rates of change;
    under the PID also ``[I (3), w_prev (3)]`` (23 in all), its integrator and the rates it
    last measured. The command ``u`` drives them through the plant's rotor lag and rate loop
    (``actuator_system``).

    Over one step of ``dt`` with ``u`` held the actuators are propagated exactly (the
    continuous loop, or the plant's discrete one at ``loop_dt``) and ``inner`` is flown with
    the applied input's mean over the step (exact for what enters linearly, as the thrust's
    impulse does), so the Jacobians follow from ``inner``'s by the chain rule in closed
    form. An ``inner`` with a ``moment(x, a, p) -> (3,)`` (rad/s^2, body frame, from the
    actuators ``a``: the oracle's aerodynamic moment) turns the rates by it too, held over
    the step (its
    Jacobians then come from ``jacfwd``). A ``MomentInput`` for ``p`` adds its held moment
    the same way; it depends on neither the state nor the command, so the closed-form
    Jacobians hold. Very fast actuators give ``inner`` back. Not
    modelled: rotor saturation (the MPC's box keeps the commands inside what the rotors
    give), the integrator's limit and anti-windup."""

    inner: Any  # the 10-state model flown on the applied inputs
    motor_tau: float  # s, the rotors' first-order lag
    rate_gain: tuple[float, float, float]  # 1/s, the P loop's gains (``rate_law`` None)
    loop_dt: float | None = None  # s, a discrete rate loop's period (``actuator_system``)
    rate_law: RateLaw | None = None  # the plant's rate loop; None: the P loop of rate_gain
    # the solver's Riccati pass reads the Jacobians' structure (``structure``); False: it
    # takes them dense, as before issue 49 (kept to measure against)
    structured: bool = True

    @property
    def dt(self) -> float:
        return self.inner.dt

    @property
    def law(self) -> RateLaw:
        return _law(self.rate_gain if self.rate_law is None else self.rate_law)

    @property
    def actuator_dim(self) -> int:
        return actuator_dim(self.law)

    @property
    def staged(self) -> bool:
        return bool(getattr(self.inner, "staged", False))

    @property
    def batch_minor(self) -> bool:
        return bool(getattr(self.inner, "batch_minor", False))

    def with_dt(self, dt: float) -> ActuatedDynamics:
        """The same model over a step of ``dt`` (the delay compensation's substeps)."""
        return dataclasses.replace(self, inner=dataclasses.replace(self.inner, dt=dt))

    def steady(self, u: jax.Array) -> jax.Array:
        """The actuators settled on the command ``u`` ``(4,)``: its thrust and rates applied,
        nothing turning them (the PID's integrator holding what its feed-forward adds)."""
        rates = u[1:]
        zeros = jnp.zeros(3, u.dtype)
        if not self.law.integrates:
            return jnp.concatenate([u, zeros])
        hold = -jnp.asarray(self.law.ff, u.dtype) * rates
        return jnp.concatenate([u, zeros, hold, rates])

    def from_actuators(self, act: Actuators, dtype) -> jax.Array:
        """The actuator states of what the plant reports (``vehicle.Actuators``)."""
        parts = [act.thrust[None], act.rates, act.rate_accel]
        if self.law.integrates:
            parts += [act.integral, act.rate_prev]
        return jnp.concatenate(parts).astype(dtype)

    def _matrices(self, dt: float, like: jax.Array):
        """``actuator_system`` over ``dt`` as arrays of ``like``'s dtype, with a unit axis
        per trailing batch axis of ``like`` (``(4, *batch)``); the moment's columns apart:
        ``(Ad, Bd, Cm, Dm, Ed, Em)``."""
        nb = like.ndim - 1
        m = nominal.INPUT_DIM
        ad, bd, cm, dm = actuator_system(self.motor_tau, self.law, float(dt), self.loop_dt)
        mats = (ad, bd[:, :m], cm, dm[:, :m], bd[:, m:], dm[:, m:])
        return tuple(_lanes(jnp.asarray(np.ascontiguousarray(mat), like.dtype), nb) for mat in mats)

    def lag(
        self, a: jax.Array, u: jax.Array, length: float, moment=None
    ) -> tuple[jax.Array, jax.Array]:
        """``(a after length s, the applied input's mean over them (4,))``: the actuators
        ``a`` driven by the command ``u`` ``(4,)`` held for ``length`` seconds (and by a held
        angular acceleration ``moment`` ``(3,)`` rad/s^2 on the body)."""
        if length <= 0:
            return a, a[APPLIED]
        ad, bd, cm, dm, ed, em = self._matrices(length, u)
        a_next, applied = _mv(ad, a) + _mv(bd, u), _mv(cm, a) + _mv(dm, u)
        if moment is not None:
            a_next, applied = a_next + _mv(ed, moment), applied + _mv(em, moment)
        return a_next, applied

    def __call__(self, x: jax.Array, u: jax.Array, p=None) -> jax.Array:
        a = x[nominal.STATE_DIM :]
        p, moment = split_moment(p)
        if hasattr(self.inner, "moment"):
            own = self.inner.moment(x[: nominal.STATE_DIM], a, p)
            moment = own if moment is None else moment + own
        a_next, applied = self.lag(a, u, self.dt, moment)
        return jnp.concatenate([self.inner(x[: nominal.STATE_DIM], applied, p), a_next])

    def _applied(self, x: jax.Array, u: jax.Array, p):
        """``(inner's input, the mean applied input over the step (4,))`` at ``x``, ``u``."""
        p, moment = split_moment(p)
        _, _, cm, dm, _, em = self._matrices(self.dt, u)
        applied = _mv(cm, x[nominal.STATE_DIM :]) + _mv(dm, u)
        if moment is not None:
            applied = applied + _mv(em, moment)
        return p, applied

    @property
    def jacobian_pattern(self) -> linalg.BlockPattern | None:
        """``inner``'s pattern with the actuator block appended: nothing depends on the
        actuators but through dense columns, and the actuators on nothing but themselves."""
        inner = getattr(self.inner, "jacobian_pattern", None)
        if inner is None or hasattr(self.inner, "moment"):
            return None
        sizes, blocks = inner
        rows = tuple(row + (None,) for row in blocks)
        return sizes + (self.actuator_dim,), rows + ((0.0,) * len(sizes) + (None,),)

    @property
    def structure(self):
        """``(Ad, Bd, Cm, Dm)`` (numpy) when the solver may use the Jacobians' structure:
        ``d x'/d x = [[J_x, J_u Cm], [0, Ad]]``, ``d x'/d u = [[J_u Dm], [Bd]]`` with
        ``(J_x, J_u)`` ``inner``'s at the applied input (``inner_jacobians``); else
        ``None``."""
        if not self.structured or self.jacobians is None:
            return None
        return actuator_matrices(self.motor_tau, self.law, self.dt, self.loop_dt)

    def inner_jacobians(self, x: jax.Array, u: jax.Array, p=None):
        """``inner``'s Jacobians ``(10, 10)``, ``(10, 4)`` at the state's first ten entries
        and the mean applied input over the step (the blocks of ``structure``)."""
        p, applied = self._applied(x, u, p)
        return self.inner.jacobians(x[: nominal.STATE_DIM], applied, p)

    @property
    def jacobians(self):
        """Exact ``(d x'/d x (n, n), d x'/d u (n, 4))`` from ``inner``'s own Jacobians by the
        chain rule; ``None`` when ``inner`` has none or turns the rates by a moment (the
        solver then uses ``jacfwd``)."""
        own = getattr(self.inner, "jacobians", None)
        if own is None or hasattr(self.inner, "moment"):
            return None
        n_act = self.actuator_dim

        def jacobians(x: jax.Array, u: jax.Array, p=None):
            ad, bd, cm, dm, _, _ = self._matrices(self.dt, u)
            inner_p, applied = self._applied(x, u, p)
            jx, ju = own(x[: nominal.STATE_DIM], applied, inner_p)
            batch = u.shape[1:]
            zeros = jnp.zeros((n_act, nominal.STATE_DIM) + batch, u.dtype)
            ad = jnp.broadcast_to(ad, (n_act, n_act) + batch)
            jx_full = jnp.concatenate(
                [jnp.concatenate([jx, _mm(ju, cm)], axis=1), jnp.concatenate([zeros, ad], 1)]
            )
            bd = jnp.broadcast_to(bd, (n_act, nominal.INPUT_DIM) + batch)
            return jx_full, jnp.concatenate([_mm(ju, dm), bd])

        return jacobians


def actuated(dynamics, motor_tau: float, rate_gain, loop_dt: float | None = None, rate_law=None):
    """``dynamics`` flown through the actuators of a plant with rotor lag ``motor_tau`` (s),
    P-loop gains ``rate_gain`` ``(3,)`` (1/s) or the rate loop ``rate_law``
    (``vehicle.RateLaw``) and a rate loop running every ``loop_dt`` s (``None``:
    continuous); an ``ActuatedDynamics`` is returned as it is."""
    if isinstance(dynamics, ActuatedDynamics):
        return dynamics
    gains = tuple(float(g) for g in np.broadcast_to(rate_gain, (3,)))
    if not motor_tau > 0 or not all(g > 0 for g in gains):
        raise ValueError(
            f"the actuator model needs motor_tau > 0 s and rate gains > 0 1/s, got "
            f"{motor_tau!r} and {rate_gain!r}"
        )
    if loop_dt is not None and not loop_dt > 0:
        raise ValueError(f"loop_dt must be a positive period in seconds or None, got {loop_dt!r}")
    if rate_law is not None and rate_law.kind == "p":
        rate_law = None  # the P loop is rate_gain's (one model, one hash)
    loop = None if loop_dt is None else float(loop_dt)
    return ActuatedDynamics(dynamics, float(motor_tau), gains, loop, rate_law)


def for_vehicle(dynamics, params: QuadParams):
    """``dynamics`` flown through ``params``' actuators: its rotor lag and rate loop
    (``QuadParams.rate_law``), the loop running once per physics step as the plant's."""
    return actuated(
        dynamics, params.motor_tau, params.rate_gain, params.physics_dt, rate_law=params.rate_law
    )


def nominal_dynamics(dt: float) -> Dynamics:
    """``NominalDynamics(dt)``: the default prediction model."""
    return NominalDynamics(float(dt))
