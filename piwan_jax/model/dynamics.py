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
# applied thrust, the body rates and their rates of change (the rotors' torque over inertia).
ACTUATOR_DIM = 7
ACTUATOR = slice(nominal.STATE_DIM, nominal.STATE_DIM + ACTUATOR_DIM)
APPLIED = slice(0, nominal.INPUT_DIM)  # of the actuator states: what the vehicle flies with


@functools.lru_cache(maxsize=32)
def actuator_matrices(
    motor_tau: float, rate_gain: tuple[float, ...], dt: float, loop_dt: float | None = None
):
    """The actuators over ``dt`` seconds of a held command, exactly: ``a' = Ad a + Bd u``
    ``(7, 7)``, ``(7, 4)``, and the mean applied input over the step ``Cm a + Dm u``
    ``(4, 7)``, ``(4, 4)``, numpy float64.

    The thrust is a first-order lag (``motor_tau``). Each body rate ``w`` follows a
    proportional rate loop through the same rotors: the torque over inertia ``s`` lags
    ``k (w_cmd - w)`` by ``motor_tau`` and ``w' = s`` (the loop's gyroscopic feed-forward
    cancels the gyroscopic term), a second order with ``k = rate_gain``.

    ``loop_dt``: the period of a discrete rate loop, as the plant's, which reads ``w`` and
    sets the rotors once per physics step and integrates semi-implicitly (the thrust and
    torque of a step's start act over it, the new rates turn the vehicle): ``dt`` is then a
    whole number of loop periods. ``None``: the continuous loop (zero-order hold)."""
    tau = float(motor_tau)
    n, m = ACTUATOR_DIM, nominal.INPUT_DIM
    pick = np.eye(n)[:m]  # the applied inputs among the actuator states
    if loop_dt is None:
        from scipy.linalg import expm

        a = np.zeros((n, n))
        b = np.zeros((n, m))
        a[0, 0], b[0, 0] = -1.0 / tau, 1.0 / tau
        for i, k in enumerate(rate_gain):
            w, sw = 1 + i, 4 + i
            a[w, sw] = 1.0
            a[sw, w], a[sw, sw], b[sw, 1 + i] = -k / tau, -1.0 / tau, k / tau
        # Van Loan: one exponential gives the transition and its integral over the step.
        big = np.zeros((2 * n + m, 2 * n + m))
        big[:n, :n], big[:n, n : n + m] = a, b
        big[n + m :, :n] = np.eye(n)
        e = expm(big * dt)
        ad, bd = e[:n, :n], e[:n, n : n + m]
        cm, dm = pick @ e[n + m :, :n] / dt, pick @ e[n + m :, n : n + m] / dt
        return ad, bd, cm, dm
    steps = int(round(dt / loop_dt))
    if steps < 1 or abs(steps * loop_dt - dt) > 1e-9:
        raise ValueError(f"dt = {dt} s is not a whole number of rate-loop periods {loop_dt} s")
    lag = -np.expm1(-loop_dt / tau)  # of the rotors over one loop period
    f, g = np.eye(n), np.zeros((n, m))
    f[0, 0], g[0, 0] = 1.0 - lag, lag
    for i, k in enumerate(rate_gain):
        w, sw = 1 + i, 4 + i
        f[w, sw] = loop_dt
        f[sw, w], f[sw, sw], g[sw, 1 + i] = -lag * k, 1.0 - lag, lag * k
    # z_j = F^j z_0 + (sum_{i<j} F^i) G u; the thrust of periods 0..S-1 acts, the rates of
    # 1..S turn the vehicle
    powers = [np.eye(n)]
    sums = [np.zeros((n, n))]
    for _ in range(steps):
        sums.append(sums[-1] + powers[-1])
        powers.append(f @ powers[-1])
    thrust_rows = slice(0, 1)
    rate_rows = slice(1, m)
    cm, dm = np.zeros((m, n)), np.zeros((m, m))
    for j in range(steps):
        cm[thrust_rows] += powers[j][thrust_rows] / steps
        dm[thrust_rows] += (sums[j] @ g)[thrust_rows] / steps
        cm[rate_rows] += powers[j + 1][rate_rows] / steps
        dm[rate_rows] += (sums[j + 1] @ g)[rate_rows] / steps
    return powers[steps], sums[steps] @ g, cm, dm


@dataclasses.dataclass(frozen=True)
class ActuatedDynamics:
    """A prediction model ``inner`` (any 10-state model of this module's signature) that
    flies what the actuators apply rather than what is commanded. The state grows by seven,
    ``x = [p, q, v, a] (17,)``, ``a = [T, w (3), s (3)]``: the applied mass-normalised
    thrust, the body rates and their rates of change, driven by the command ``u`` through
    the plant's rotor lag and rate loop (``actuator_matrices``).

    Over one step of ``dt`` with ``u`` held the actuators are propagated exactly (the
    continuous loop, or the plant's discrete one at ``loop_dt``) and
    ``inner`` is flown with the applied input's mean over the step (exact for what enters
    linearly, as the thrust's impulse does), so the Jacobians follow from ``inner``'s by
    the chain rule in closed form. Very fast actuators give ``inner`` back. Not modelled:
    rotor saturation (the MPC's box keeps the commands inside what the rotors give)."""

    inner: Any  # the 10-state model flown on the applied inputs
    motor_tau: float  # s, the rotors' first-order lag
    rate_gain: tuple[float, float, float]  # 1/s, the body-rate loop's proportional gains
    loop_dt: float | None = None  # s, a discrete rate loop's period (``actuator_matrices``)

    @property
    def dt(self) -> float:
        return self.inner.dt

    @property
    def staged(self) -> bool:
        return bool(getattr(self.inner, "staged", False))

    @property
    def batch_minor(self) -> bool:
        return bool(getattr(self.inner, "batch_minor", False))

    def with_dt(self, dt: float) -> ActuatedDynamics:
        """The same model over a step of ``dt`` (the delay compensation's substeps)."""
        return dataclasses.replace(self, inner=dataclasses.replace(self.inner, dt=dt))

    def _matrices(self, dt: float, like: jax.Array):
        """``actuator_matrices`` over ``dt`` as arrays of ``like``'s dtype, with a unit
        axis per trailing batch axis of ``like`` (``(4, *batch)``)."""
        nb = like.ndim - 1
        mats = actuator_matrices(self.motor_tau, self.rate_gain, float(dt), self.loop_dt)
        return tuple(_lanes(jnp.asarray(mat, like.dtype), nb) for mat in mats)

    def lag(self, a: jax.Array, u: jax.Array, length: float) -> tuple[jax.Array, jax.Array]:
        """``(a after length s (7,), the applied input's mean over them (4,))``: the
        actuators ``a`` driven by the command ``u`` ``(4,)`` held for ``length`` seconds."""
        if length <= 0:
            return a, a[APPLIED]
        ad, bd, cm, dm = self._matrices(length, u)
        return _mv(ad, a) + _mv(bd, u), _mv(cm, a) + _mv(dm, u)

    def __call__(self, x: jax.Array, u: jax.Array, p=None) -> jax.Array:
        a_next, applied = self.lag(x[ACTUATOR], u, self.dt)
        return jnp.concatenate([self.inner(x[: nominal.STATE_DIM], applied, p), a_next])

    @property
    def jacobian_pattern(self) -> linalg.BlockPattern | None:
        """``inner``'s pattern with the actuator block appended: nothing depends on the
        actuators but through dense columns, and the actuators on nothing but themselves."""
        inner = getattr(self.inner, "jacobian_pattern", None)
        if inner is None:
            return None
        sizes, blocks = inner
        rows = tuple(row + (None,) for row in blocks)
        return sizes + (ACTUATOR_DIM,), rows + ((0.0,) * len(sizes) + (None,),)

    @property
    def jacobians(self):
        """Exact ``(d x'/d x (17, 17), d x'/d u (17, 4))`` from ``inner``'s own Jacobians by
        the chain rule; ``None`` when ``inner`` has none (the solver then uses ``jacfwd``)."""
        own = getattr(self.inner, "jacobians", None)
        if own is None:
            return None

        def jacobians(x: jax.Array, u: jax.Array, p=None):
            ad, bd, cm, dm = self._matrices(self.dt, u)
            applied = _mv(cm, x[ACTUATOR]) + _mv(dm, u)
            jx, ju = own(x[: nominal.STATE_DIM], applied, p)
            batch = u.shape[1:]
            zeros = jnp.zeros((ACTUATOR_DIM, nominal.STATE_DIM) + batch, u.dtype)
            ad = jnp.broadcast_to(ad, (ACTUATOR_DIM, ACTUATOR_DIM) + batch)
            jx_full = jnp.concatenate(
                [jnp.concatenate([jx, _mm(ju, cm)], axis=1), jnp.concatenate([zeros, ad], 1)]
            )
            bd = jnp.broadcast_to(bd, (ACTUATOR_DIM, nominal.INPUT_DIM) + batch)
            return jx_full, jnp.concatenate([_mm(ju, dm), bd])

        return jacobians


def actuated(dynamics, motor_tau: float, rate_gain, loop_dt: float | None = None):
    """``dynamics`` flown through the actuators of a plant with rotor lag ``motor_tau`` (s),
    body-rate loop gains ``rate_gain`` ``(3,)`` (1/s) and a rate loop running every
    ``loop_dt`` s (``None``: continuous); an ``ActuatedDynamics`` is returned as it is."""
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
    loop = None if loop_dt is None else float(loop_dt)
    return ActuatedDynamics(dynamics, float(motor_tau), gains, loop)


def nominal_dynamics(dt: float) -> Dynamics:
    """``NominalDynamics(dt)``: the default prediction model."""
    return NominalDynamics(float(dt))
