"""``physics-dob``'s online estimator: the wind, a bias and the ``basic`` drag law's vehicle
coefficients as the states of one extended Kalman filter.

The structure is the plant's ``basic`` law (``physics.basic_drag``): rotor drag linear
in the rotor-plane airspeed times the rotor-speed ratio, parasitic drag quadratic in the
airspeed per body axis. Evaluated at a state ``x`` and input ``u`` with the wind ``w``, the
bias ``b`` and the coefficients ``c`` it predicts the acceleration the nominal model misses,

    ``h(x, u; w, b, c) = basic_drag(q, v - w, s(u), c) / m + b``,

``s(u) = sqrt(T / g)`` the rotor-speed ratio at the commanded thrust (the rotors' lag is
faster than the horizon, as for the oracle). The MPC evaluates ``h`` at every predicted state
along its horizon (``mpc_controller.PhysicsDynamics``), with the filter's estimate held.

**The structure's further terms** (``TERMS``, ``Coefficients.terms``), what real vehicles show
beyond the two drags, each along body z and each zero in ``basic``'s law:

* ``thrust_gain``: the thrust map's slope error about hover, ``k_T (T - g)``: a log's
  mass-normalised thrust comes from a hover-throttle map, exact at hover and nowhere else
  (battery sag, the propeller's curve);
* ``inflow``: thrust lost to the axial airspeed through the rotors, ``-k_i s(u) v_z`` (body
  z airspeed; ``full``'s ``rotor_drag * inflow_ratio``);
* ``lift``: translational lift, ``k_L (v_x^2 + v_y^2)`` (body-frame planar airspeed;
  ``full``'s ``4 lift_coeff / mass``).

``piwan identify`` fits them with the drags and keeps a term only where a held-out fit says
the data excite it (``piwan_jax.estimators.identify``); ``terms=None`` is ``basic``'s law
exactly (the shipped coefficients). The filter holds them at their identified values.

The filter's ten states are two timescales of first-order Gauss-Markov processes, each with
a stationary standard deviation ``sigma`` and a correlation time ``tau``:

* fast: the wind ``w`` (3, m/s; the vertical component with its own, narrow spread) and
  the bias ``b`` (3, m/s^2), both reverting to zero;
* slow: the coefficients' relative departures ``rho`` from the values identified offline
  (``piwan_jax.estimators.identify``): rotor drag ``c_r (1 + rho_0)``, areas ``cda_i (1 + rho_i)``.

Gauss-Markov rather than random walks, so the covariance of a direction the flight does
not excite stays below its stationary value instead of growing without bound (in hover the
wind and the bias are nearly collinear). The measurement is the acceleration residual
``a_meas`` minus the nominal model's mean ``v'`` over the step just flown, with noise
``meas_sigma``; the update is the Joseph form, which keeps the covariance symmetric and
positive in float32.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from piwan_jax.base import defaults, linalg
from piwan_jax.model import dynamics, nominal, physics
from piwan_jax.model.vehicle import QuadParams

STATE_DIM = 10
WIND = slice(0, 3)  # m/s, world frame
BIAS = slice(3, 6)  # m/s^2, world frame
COEFFS = slice(6, 10)  # relative departures of (rotor drag, cda_x, cda_y, cda_z)
# Where the relative departures are kept (a coefficient never changes sign or grows 4x)
RHO_LIMIT = (-0.9, 3.0)
# The structure's terms beyond the drags (module docstring), in ``Coefficients.terms``' order,
# with the size of each a typical vehicle shows (the units of identification's problem)
TERMS = ("thrust_gain", "inflow", "lift")
TERM_UNITS = {"thrust_gain": "1", "inflow": "1/s", "lift": "1/m"}
TERM_SCALE = (0.1, 0.5, 0.01)

# The untuned settings (``FilterSettings.of()``); the shipped ones are chosen per sensing
# profile on the training trajectories and winds (experiments/tune_adaptation.py).
DEFAULTS = {
    "wind_sigma": 20.0,  # m/s, horizontal: wide, so that the wind moves fast ...
    "wind_tau": 20.0,  # s: ... and reverts slowly
    # m/s, vertical: only the small parasitic area along body z sees it, so a wide prior
    # would turn the thrust's noise into metres per second of vertical wind
    "wind_z_sigma": 1.0,
    "bias_sigma": 0.3,  # m/s^2
    "bias_tau": 20.0,  # s
    "coeff_sigma": 0.02,  # relative
    "coeff_tau": 600.0,  # s: refined slowly
    "meas_sigma": 1.0,  # m/s^2: the IMU's noise and what the law misses
}


@struct.dataclass
class Coefficients:
    """The ``basic`` law's vehicle coefficients (identified offline, or the plant's)."""

    rotor_drag: jax.Array  # () 1/s at hover rotor speed, as ``QuadParams.rotor_drag``
    cda: jax.Array  # (3,) m^2, parasitic areas per body axis
    # (3,) the further terms in ``TERMS``' order (a term held at its prior is 0); None:
    # ``basic``'s law alone, evaluated without them
    terms: jax.Array | None = None

    @classmethod
    def of(cls, rotor_drag: float, cda, terms: dict | None = None) -> Coefficients:
        """``terms``: ``{name: value}`` of ``TERMS`` (the others 0); ``None`` or ``{}``:
        ``basic``'s law alone."""
        cda = np.asarray(cda, dtype=float).reshape(-1)
        if cda.shape != (3,) or not (np.all(np.isfinite(cda)) and np.isfinite(rotor_drag)):
            raise ValueError(
                f"coefficients need a finite rotor_drag and 3 finite cda, got {rotor_drag!r}, "
                f"{cda.tolist()!r}"
            )
        if rotor_drag < 0 or np.any(cda < 0):
            raise ValueError(
                f"drag coefficients must be non-negative, got {rotor_drag!r}, {cda.tolist()!r}"
            )
        values = None
        if terms:
            unknown = sorted(set(terms) - set(TERMS))
            if unknown:
                raise ValueError(f"unknown structure terms {unknown}: choose of {', '.join(TERMS)}")
            values = np.array([float(terms.get(k, 0.0)) for k in TERMS])
            if not np.all(np.isfinite(values)):
                raise ValueError(f"structure terms must be finite, got {dict(terms)!r}")
            values = jnp.asarray(values, jnp.float32)
        return cls(
            rotor_drag=jnp.asarray(rotor_drag, jnp.float32), cda=jnp.asarray(cda, jnp.float32),
            terms=values,
        )  # fmt: skip

    @classmethod
    def of_plant(cls, params: QuadParams) -> Coefficients:
        return cls.of(params.rotor_drag, params.cda)

    @classmethod
    def from_record(cls, record: dict) -> Coefficients:
        """The coefficients of a record ``describe`` wrote (``physics-dob.json``'s
        ``identified``, a remainder's ``prior``): ``terms`` holds the admitted terms only."""
        terms = {k: v for k, v in (record.get("terms") or {}).items() if v is not None}
        return cls.of(record["rotor_drag"], record["cda"], terms)

    def describe(self) -> dict:
        out = {
            "rotor_drag": float(self.rotor_drag),
            "cda": [float(c) for c in np.asarray(self.cda)],
        }
        if self.terms is not None:
            out["terms"] = {
                k: float(v) for k, v in zip(TERMS, np.asarray(self.terms), strict=True) if v != 0
            }
        return out


@struct.dataclass
class FilterSettings:
    """The filter's noises (all traced, log-parametrised: ``tuning`` learns them)."""

    log_wind_sigma: jax.Array  # () log m/s
    log_wind_tau: jax.Array  # () log s
    log_wind_z_sigma: jax.Array  # () log m/s
    log_bias_sigma: jax.Array  # () log m/s^2
    log_bias_tau: jax.Array  # () log s
    log_coeff_sigma: jax.Array  # () log of a relative departure
    log_coeff_tau: jax.Array  # () log s
    log_meas_sigma: jax.Array  # () log m/s^2

    @classmethod
    def of(cls, **values) -> FilterSettings:
        unknown = sorted(set(values) - set(DEFAULTS))
        if unknown:
            raise ValueError(
                f"unknown filter settings {unknown}: choose of {', '.join(sorted(DEFAULTS))}"
            )
        merged = {**DEFAULTS, **values}
        bad = {k: v for k, v in merged.items() if not (np.isfinite(v) and v > 0)}
        if bad:
            raise ValueError(f"filter settings must be positive numbers, got {bad}")
        return cls(**{f"log_{k}": jnp.asarray(np.log(v), jnp.float32) for k, v in merged.items()})

    def describe(self) -> dict:
        return {k: float(np.exp(float(getattr(self, f"log_{k}")))) for k in DEFAULTS}


@struct.dataclass
class AeroFilter:
    """The filter: its settings, the identified coefficients it starts from, the vehicle's
    nominal mass and air density (static) and the control period."""

    settings: FilterSettings
    prior: Coefficients
    # ``pi-wan-physics``: a ``remainder.Remainder``, the learned term added to the law at the
    # filter's wind (None: physics-dob's law alone)
    remainder: Any = None
    mass: float = struct.field(pytree_node=False, default=QuadParams.mass)  # kg
    air_density: float = struct.field(pytree_node=False, default=QuadParams.air_density)
    dt: float = struct.field(pytree_node=False, default=defaults.CONTROL_DT)  # s


@struct.dataclass
class FilterState:
    """The filter's estimate and its covariance."""

    mean: jax.Array  # (10,) [w, b, rho]
    cov: jax.Array  # (10, 10)


def make(
    prior: Coefficients, settings: FilterSettings | dict | None = None, *, dt=None,
    remainder=None,
) -> AeroFilter:  # fmt: skip
    """A filter starting from the coefficients ``prior``; ``settings`` a ``FilterSettings``
    or the keywords of ``FilterSettings.of`` (``None``: the untuned defaults); ``remainder``
    a ``remainder.Remainder`` learned against ``prior`` (``pi-wan-physics``)."""
    if settings is None or isinstance(settings, dict):
        settings = FilterSettings.of(**(settings or {}))
    dt = defaults.CONTROL_DT if dt is None else float(dt)
    return AeroFilter(settings=settings, prior=prior, dt=dt, remainder=remainder)


def _sigmas_taus(filt: AeroFilter, dtype):
    s = filt.settings
    sigma = jnp.concatenate([
        jnp.full(2, jnp.exp(s.log_wind_sigma)), jnp.exp(s.log_wind_z_sigma)[None],
        jnp.full(3, jnp.exp(s.log_bias_sigma)),
        jnp.full(4, jnp.exp(s.log_coeff_sigma)),
    ]).astype(dtype)  # fmt: skip
    tau = jnp.concatenate([
        jnp.full(3, jnp.exp(s.log_wind_tau)), jnp.full(3, jnp.exp(s.log_bias_tau)),
        jnp.full(4, jnp.exp(s.log_coeff_tau)),
    ]).astype(dtype)  # fmt: skip
    return sigma, tau


def init(filt: AeroFilter, dtype=jnp.float32) -> FilterState:
    """Still air, no bias, the identified coefficients, each at its stationary spread."""
    sigma, _ = _sigmas_taus(filt, dtype)
    return FilterState(mean=jnp.zeros(STATE_DIM, dtype), cov=jnp.diag(sigma**2))


def coefficients(filt: AeroFilter, mean: jax.Array):
    """``(rotor drag coefficient (), N/(m/s): mass times rotor_drag; cda (3,))`` at the
    filter's ``mean``."""
    rho = jnp.clip(mean[COEFFS], *RHO_LIMIT)
    dtype = mean.dtype
    rotor = filt.mass * filt.prior.rotor_drag.astype(dtype) * (1.0 + rho[0])
    return rotor, filt.prior.cda.astype(dtype) * (1.0 + rho[1:])


def speed_ratio(u: jax.Array) -> jax.Array:
    """``()`` the rotor-speed ratio ``sqrt(T / g)`` at the commanded collective thrust (all
    four rotors at the hover-normalised share of it), smooth through zero thrust."""
    return jnp.sqrt(jnp.maximum(u[0], 0.0) / nominal.GRAVITY + 1e-6)


def _structure_along_z(v_air, u, terms):
    """The structure's body-z acceleration ``()`` at the body-frame airspeed ``v_air``."""
    return (
        terms[0] * (u[0] - nominal.GRAVITY)
        - terms[1] * speed_ratio(u) * v_air[2]
        + terms[2] * (v_air[0] ** 2 + v_air[1] ** 2)
    )


def structure_accel(x, u, wind, terms) -> jax.Array:
    """``(3,)`` m/s^2, world frame: the further terms' acceleration (``TERMS``, ``terms``
    ``(3,)``) at ``(x, u)`` in ``wind``, along body z."""
    q = x[nominal.QUAT]
    v_air = nominal.rotate_inv(q, x[nominal.VEL] - wind)
    return nominal.body_z(q) * _structure_along_z(v_air, u, terms)[None]


def drag_accel(x, u, wind, rotor_coeff, cda, mass, air_density, terms=None) -> jax.Array:
    """``(3,)`` m/s^2: the ``basic`` law's acceleration at ``(x, u)`` in ``wind``, plus the
    structure's further terms where ``terms`` ``(3,)`` is given. Batch-minor too (every
    argument with the same trailing batch axes, ``x (10, *batch)``)."""
    q, v = x[nominal.QUAT], x[nominal.VEL]
    force = physics.basic_drag(q, v - wind, speed_ratio(u), rotor_coeff, cda, air_density)
    if terms is None:
        return force / mass
    return force / mass + structure_accel(x, u, wind, jnp.asarray(terms, x.dtype))


def drag_accel_partials(
    x, u, wind, rotor_coeff, cda, mass, air_density, terms=None
) -> dynamics.LawPartials:
    """``drag_accel`` with its derivatives in closed form (what the MPC's Jacobians chain
    through its RK4 stages, ``model.dynamics.law_step_jacobians``); batch-minor too.

    The law is ``R(q) g(b, T)`` with ``b = R(q)' (v - wind)`` the body airspeed and ``g`` the
    body-frame drags over the mass plus the structure's body-z terms, so
    ``d/dv = R (dg/db) R'``, ``d/dq = dR/dq g + R (dg/db) db/dq`` and ``d/dT = R dg/dT``."""
    dtype = x.dtype
    q, v = x[nominal.QUAT], x[nominal.VEL]
    air = v - wind
    rot = nominal.quat_to_rot(q)
    b = nominal.rotate_inv(q, air)
    ratio = speed_ratio(u)
    # d sqrt(max(T, 0) / g + 1e-6) / dT
    d_ratio = jnp.where(u[0] > 0.0, 0.5 / (nominal.GRAVITY * ratio), 0.0)
    g_body = physics.basic_drag_body(b, ratio, rotor_coeff, cda, air_density) / mass
    g_b = physics.basic_drag_body_jacobian(b, ratio, rotor_coeff, cda, air_density) / mass
    planar = jnp.concatenate([b[:2], jnp.zeros_like(b[2:])])
    rotor = physics.scalar_lanes(rotor_coeff, b)
    g_thrust = -rotor * d_ratio[None] * planar / mass
    if terms is not None:
        t = jnp.asarray(terms, dtype)
        z = _structure_along_z(b, u, t)
        ez = jnp.zeros_like(b).at[2].set(1.0)
        g_body = g_body + ez * z[None]
        dz_db = jnp.stack([2.0 * t[2] * b[0], 2.0 * t[2] * b[1], -t[1] * ratio])
        g_b = g_b + ez[:, None] * dz_db[None, :]
        g_thrust = g_thrust + ez * (t[0] - t[1] * b[2] * d_ratio)[None]
    rg_b = linalg.small_matmul(rot, g_b)
    return dynamics.LawPartials(
        accel=linalg.small_matvec(rot, g_body),  # drag_accel to float rounding
        d_quat=nominal.rotate_jacobian(q, g_body)
        + linalg.small_matmul(rg_b, nominal.rotate_inv_jacobian(q, air)),
        d_vel=linalg.small_matmul(rg_b, jnp.swapaxes(rot, 0, 1)),
        d_thrust=linalg.small_matvec(rot, g_thrust),
    )


def nominal_step_mean(x: jax.Array, u: jax.Array, dt: float) -> jax.Array:
    """``(3,)``: the nominal model's mean ``v'`` over a step of ``dt`` from ``x`` under ``u``
    (RK4), what a measured mean acceleration is compared with: unlike ``nominal.accel`` at the
    step's start it turns the thrust with the commanded rates (0.1 m/s^2 at 0.5 rad/s)."""
    return (nominal.step(x, u, dt)[nominal.VEL] - x[nominal.VEL]) / dt


def accel(filt: AeroFilter, mean: jax.Array, x: jax.Array, u: jax.Array) -> jax.Array:
    """``h(x, u; z)`` ``(3,)``: the drag law plus the bias at the filter state ``mean`` (and
    the learned remainder at the same wind, where the filter has one)."""
    rotor, cda = coefficients(filt, mean)
    law = drag_accel(x, u, mean[WIND], rotor, cda, filt.mass, filt.air_density, filt.prior.terms)
    law = law + mean[BIAS]
    if filt.remainder is not None:
        law = law + filt.remainder.accel(x, u, mean[WIND])
    return law


def update(filt: AeroFilter, state: FilterState, x, u, accel_meas) -> FilterState:
    """One step: propagate the Gauss-Markov states over ``dt``, then correct with the
    residual of the step just flown from ``x`` under ``u``: ``accel_meas`` minus the nominal
    model's mean ``v'`` over it."""
    dtype = x.dtype
    sigma, tau = _sigmas_taus(filt, dtype)
    phi = jnp.exp(-filt.dt / tau)  # (10,)
    mean = phi * state.mean
    cov = phi[:, None] * state.cov * phi[None, :] + jnp.diag(sigma**2 * (1.0 - phi**2))
    meas_var = jnp.exp(2.0 * filt.settings.log_meas_sigma).astype(dtype)
    y = accel_meas - nominal_step_mean(x, u, filt.dt)
    h = accel(filt, mean, x, u)
    jac = jax.jacfwd(lambda z: accel(filt, z, x, u))(mean)  # (3, 10)
    s = jac @ cov @ jac.T + meas_var * jnp.eye(3, dtype=dtype)
    gain = jnp.linalg.solve(s, jac @ cov).T  # (10, 3) = P H' S^-1 (S, P symmetric)
    mean = mean + gain @ (y - h)
    mean = mean.at[COEFFS].set(jnp.clip(mean[COEFFS], *RHO_LIMIT))
    a = jnp.eye(STATE_DIM, dtype=dtype) - gain @ jac
    cov = a @ cov @ a.T + meas_var * gain @ gain.T
    return FilterState(mean=mean, cov=0.5 * (cov + cov.T))
