"""The MPC controller: the shooting MPC of ``piwan_jax.control.mpc`` on
``f_nom + correction + Λ f_w``, ``f_w`` from a disturbance estimator
(``piwan_jax.estimators.disturbance``): Nom-, TCN-, PI-MLP-,
PI-TCN-, PI-WAN-, DOB-MPC and the derived controllers; ``physics-dob``, whose prediction
model holds the ``basic`` drag law at its filter's wind and coefficients
(``PhysicsDynamics``), and ``pi-wan-physics``, the same with its learned remainder (an
acceleration and a body-rate offset) at every predicted state; and the ``oracle``, whose
prediction model holds the plant's own aerodynamic law at the true wind (the floor of the
force models; with the actuator model also the law's moments and a payload's inertia on the
rates, ``OracleMomentDynamics``).

Also here: the disturbance-aware reference (what the MPC tracks with ``reference="aware"``)
and ``assemble``, the one constructor of the controller from an optimiser and an estimator
(``controllers.build`` makes a named one through it, ``tuning`` its traced one).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from piwan_jax.base import defaults, linalg, pytrees
from piwan_jax.control import mpc as mpc_lib
from piwan_jax.control.types import ControlInfo, Observation, Onboard, Reference
from piwan_jax.estimators import aero_filter
from piwan_jax.estimators import disturbance as disturbance_lib
from piwan_jax.estimators import moment as moment_lib
from piwan_jax.estimators import remainder as remainder_lib
from piwan_jax.model import dynamics, nominal, physics, trajectories
from piwan_jax.model.vehicle import QuadParams, Truth


def disturbance_aware(reference: Reference, d: jax.Array, thrust_gain=None) -> Reference:
    """The reference that flies the same trajectory in a disturbance ``d`` m/s^2, ``(3,)``
    held over the horizon or ``(P, 3)`` one per point: at each point the attitude, thrust
    and body rates of flatness of ``a_ref - d`` (so ``nominal.accel(x, u) + d = a_ref``;
    with a ``thrust_gain`` ``g``, ``()`` or ``(P,)``, the thrust divided by ``1 + g``);
    positions and velocities are the trajectory's. ``d = 0`` gives the wind-free (paper)
    reference back."""
    thrust = reference.accel - (
        nominal.gravity().astype(reference.accel.dtype)[None]
        + jnp.broadcast_to(d, reference.accel.shape)
    )
    q, u = jax.vmap(trajectories.flat_attitude_and_input)(thrust, reference.jerk)
    if thrust_gain is not None:  # the model's thrust is (1 + g) T: command less for as much
        u = u.at[:, 0].divide(1.0 + jnp.broadcast_to(thrust_gain, u.shape[:1]))
    return reference.replace(states=reference.states.at[:, nominal.QUAT].set(q), inputs=u)


# --- the oracle's prediction model ------------------------------------------------------------


@struct.dataclass
class OracleInput:
    """The oracle's model input: the plant's own disturbance parameters, held, and the
    controller's constant correction."""

    truth: Truth
    correction: jax.Array  # (3,) m/s^2


@dataclasses.dataclass(frozen=True)
class OracleDynamics:
    """The MPC's model for the ``oracle``: the nominal model with the plant's own thrust
    scaling (a payload divides the thrust) and aerodynamic law (``physics``) at the
    wind it is given, held over the horizon; RK4 over one step of ``dt``. Rotor thrusts
    are taken at the commanded collective thrust (the rate loop and the 30 ms motor lag are
    faster than the horizon)."""

    dt: float
    params: Any  # plant.QuadParams (hashable)

    def residual(self, x, u, p: OracleInput) -> jax.Array:
        """The acceleration ``(3,)`` the plant adds to the nominal model at ``(x, u)``."""
        prm, truth = self.params, p.truth
        q, v = x[nominal.QUAT], x[nominal.VEL]
        thrust = jnp.clip(u[0], 0.0, prm.thrust_max)
        rotor = jnp.full(4, prm.mass * thrust / 4.0, x.dtype)
        # The commanded rates stand in for the body rates (the rate loop tracks them); the
        # torque of the ``full`` law moves the rates, which are this model's inputs.
        f_aero, _ = physics.aero_wrench(
            prm, q, v, u[1:], truth.wind.astype(x.dtype), rotor, truth.drag_scale
        )
        z = nominal.rotate(q, jnp.array([0.0, 0.0, 1.0], x.dtype))
        gain = 1.0 / truth.mass_scale - 1.0
        return z * u[0] * gain + f_aero / (prm.mass * truth.mass_scale) + p.correction

    def __call__(self, x, u, p: OracleInput):
        return _with_residual(self, x, u, p)


@dataclasses.dataclass(frozen=True)
class OracleMomentDynamics(OracleDynamics):
    """The oracle's model: ``OracleDynamics`` and what else turns the body, which the
    actuator model (``dynamics.ActuatedDynamics``) adds to the rate loop's work, held over
    each step: the law's moment (``full``) and a payload's inertia (the rotors' torque turns
    a heavier vehicle less). Without the actuator model the rates are the commanded ones and
    this goes unused."""

    def moment(self, x, a, p: OracleInput) -> jax.Array:
        """``(3,)`` rad/s^2, body frame, at ``x`` and the actuators ``a`` (the applied thrust
        and rates first, then the rotors' torque over the nominal inertia): the law's moment
        over the vehicle's inertia, and what a payload takes off the rotors' torque."""
        prm, truth = self.params, p.truth
        applied, spin = a[dynamics.APPLIED], a[dynamics.SPIN]
        q, v = x[nominal.QUAT], x[nominal.VEL]
        thrust = jnp.clip(applied[0], 0.0, prm.thrust_max)
        rotor = jnp.full(4, prm.mass * thrust / 4.0, x.dtype)
        _, torque = physics.aero_wrench(
            prm, q, v, applied[1:], truth.wind.astype(x.dtype), rotor, truth.drag_scale
        )
        inertia = jnp.asarray(prm.inertia, x.dtype) * truth.mass_scale
        return nominal.rotate_inv(q, torque) / inertia + spin * (1.0 / truth.mass_scale - 1.0)


def _with_residual(model, x, u, p):
    """RK4 over ``model.dt`` of the nominal model plus ``model.residual`` on ``v'``."""

    def xdot(x, u):
        dx = nominal.xdot(x, u)
        dv = dx[nominal.VEL] + model.residual(x, u, p)
        return jnp.concatenate([dx[: nominal.VEL.start], dv])

    return nominal.rk4(xdot, model.dt)(x, u)


# --- physics-dob's prediction model -----------------------------------------------------------


@struct.dataclass
class PhysicsInput:
    """``PhysicsDynamics``' input: the filter's estimate, held over the horizon."""

    wind: jax.Array  # (3,) m/s
    rotor_coeff: jax.Array  # () N/(m/s), mass times the rotor-drag coefficient
    cda: jax.Array  # (3,) m^2
    offset: jax.Array  # (3,) m/s^2: the bias, the observer's Λ f_w and the correction
    remainder: Any = None  # pi-wan-physics: the learned remainder (``remainder.Remainder``)
    # (3,) the structure's further terms (``aero_filter.TERMS``); None: the drags alone
    terms: jax.Array | None = None


LINEARIZATIONS = ("closed", "jacfwd")
REMAINDER_AT = ("stage", "step")


@dataclasses.dataclass(frozen=True)
class PhysicsDynamics:
    """``physics-dob``'s model: the nominal model plus the ``basic`` drag law at the estimated
    wind and coefficients, evaluated at every state RK4 visits along the horizon, plus a held
    offset; ``mass`` and ``air_density`` are the vehicle's nominal values. With a learned
    remainder in its input (``pi-wan-physics``) the remainder's acceleration is added to the
    law's and its rate offset to the rates the body turns at: at every RK4 stage's state
    (``remainder_at="stage"``, the default), or once per predicted step, at its start, held
    over its stages (``"step"``: a quarter of the network evaluations; it moved the training
    cells' RMSE by 1.8 % on average, beyond issue 49's 1 %, so it is not the default:
    docs/results.md).

    ``linearization="closed"`` (the default): batch-minor, its Jacobians exact and formed
    without ``jax.jacfwd`` mapped over the problems: the law's partials in closed form
    chained through RK4's stages (``dynamics.law_step_jacobians``; with the remainder held,
    its Jacobian by one forward-mode pass over its features), or with the remainder at every
    stage one batch-minor forward-mode pass over the step (14 tangents side by side with the
    lanes). ``"jacfwd"``: the same model linearised as before issue 49, kept to measure
    against (``experiments/bench_step_cost.py``): one problem at a time, by ``jax.jacfwd``."""

    dt: float
    mass: float
    air_density: float
    linearization: str = "closed"
    remainder_at: str = "stage"

    def __post_init__(self):
        if self.linearization not in LINEARIZATIONS:
            raise ValueError(
                f"linearization must be one of {', '.join(LINEARIZATIONS)}, got "
                f"{self.linearization!r}"
            )
        if self.remainder_at not in REMAINDER_AT:
            raise ValueError(
                f"remainder_at must be one of {', '.join(REMAINDER_AT)}, got {self.remainder_at!r}"
            )

    @property
    def batch_minor(self) -> bool:
        return self.linearization == "closed"

    def _coefficients(self, p: PhysicsInput, dtype):
        return dict(
            wind=p.wind.astype(dtype), rotor_coeff=p.rotor_coeff.astype(dtype),
            cda=p.cda.astype(dtype), mass=self.mass, air_density=self.air_density,
            terms=p.terms,
        )  # fmt: skip

    def residual(self, x, u, p: PhysicsInput) -> jax.Array:
        """The acceleration ``(3,)`` the model adds to the nominal one at ``(x, u)``."""
        dtype = x.dtype
        law = aero_filter.drag_accel(x, u, **self._coefficients(p, dtype))
        model = pytrees.unshared(p.remainder)
        if model is not None:
            law = law + model.accel(x, u, p.wind.astype(dtype))
        return law + p.offset.astype(dtype)

    def _held(self, x, u, p: PhysicsInput, jacobians: bool = False):
        """``(held acceleration (3,), held rate offset (3,) or None, the remainder's
        ``HeldRemainder`` or None)`` over a step from ``x``: the offset, and with
        ``remainder_at="step"`` the remainder at the step's start."""
        offset = p.offset.astype(x.dtype)
        model = pytrees.unshared(p.remainder)
        if model is None or self.remainder_at == "stage":
            return offset, None, None
        held = remainder_lib.held(model, x, u, p.wind.astype(x.dtype), jacobians)
        rate = held.rate if model.rates else None
        return held.accel + offset, rate, held

    def _per_stage_remainder(self, p: PhysicsInput) -> bool:
        return pytrees.unshared(p.remainder) is not None and self.remainder_at == "stage"

    def __call__(self, x, u, p: PhysicsInput):
        coefficients = self._coefficients(p, x.dtype)
        if self._per_stage_remainder(p):
            return self._remainder_per_stage(x, u, p, coefficients)
        accel, rate, _ = self._held(x, u, p)

        def law(xs, us):
            return aero_filter.drag_accel(xs, us, **coefficients)

        return dynamics.law_step(x, u, self.dt, law, accel, rate)

    def _remainder_per_stage(self, x, u, p: PhysicsInput, coefficients):
        """The law and the remainder at every RK4 stage's state (batch-minor too)."""
        model = pytrees.unshared(p.remainder)
        wind = p.wind.astype(x.dtype)

        def xdot(xs, _):
            rem = remainder_lib.held(model, xs, u, wind)  # one evaluation: both outputs
            dx = nominal.xdot(xs, u.at[1:4].add(rem.rate) if model.rates else u)
            law = aero_filter.drag_accel(xs, u, **coefficients)
            dv = dx[nominal.VEL] + law + rem.accel + p.offset.astype(x.dtype)
            return jnp.concatenate([dx[: nominal.VEL.start], dv])

        return nominal.rk4(xdot, self.dt)(x, u)

    @property
    def jacobian_pattern(self) -> linalg.BlockPattern | None:
        """Nothing depends on the position, and it moves by itself: ``d p'/d p = I``."""
        if self.linearization != "closed":
            return None
        return (3, 4, 3), ((1.0, None, None), (0.0, None, None), (0.0, None, None))

    @property
    def jacobians(self):
        """Exact ``(d x'/d x (10, 10), d x'/d u (10, 4))``, batch-minor too (see the class
        notes); ``None`` under ``linearization="jacfwd"`` (the solver then uses
        ``jax.jacfwd``)."""
        if self.linearization != "closed":
            return None
        return self._jacobians

    def _jacobians(self, x, u, p: PhysicsInput):
        if self._per_stage_remainder(p):
            return _forward_mode_jacobians(lambda xs, us: self(xs, us, p), x, u)
        coefficients = self._coefficients(p, x.dtype)
        accel, rate, held = self._held(x, u, p, jacobians=True)

        def partials(xs, us):
            return aero_filter.drag_accel_partials(xs, us, **coefficients)

        jac = dynamics.law_step_jacobians(
            x, u, self.dt, partials, accel, rate, by_accel=held is not None
        )
        if held is None:
            return jac.x, jac.u
        # the held terms move with the step's start state (and input) through the remainder
        through = linalg.small_matmul(jac.accel, held.d_accel)
        if rate is not None:
            through = through + linalg.small_matmul(jac.rate, held.d_rate)
        n = nominal.STATE_DIM
        return jac.x + through[:, :n], jac.u + through[:, n:]


def _forward_mode_jacobians(f, x, u):
    """``(d f/d x (n, n), d f/d u (n, 4))`` of a batch-minor model ``f(x, u)`` by one
    forward-mode pass: the ``n + 4`` unit tangents side by side (``vmap`` of ``jvp``), so
    every operation stays element-wise across the lanes (``jax.jacfwd`` mapped over them
    works one problem at a time)."""
    n, m = x.shape[0], u.shape[0]
    tail = (1,) * (x.ndim - 1)
    basis = jnp.eye(n + m, dtype=x.dtype).reshape((n + m, n + m) + tail)
    basis = jnp.broadcast_to(basis, (n + m, n + m) + x.shape[1:])

    def along(t):
        return jax.jvp(f, (x, u), (t[:n], t[n:]))[1]

    cols = jax.vmap(along, in_axes=1, out_axes=1)(basis)  # (n, n + m, *batch)
    return cols[:, :n], cols[:, n:]


def _physics_input(est: disturbance_lib.Estimator, est_state, offset) -> PhysicsInput:
    filt = est.physics
    mean = est_state.physics.mean.astype(offset.dtype)
    rotor, cda = aero_filter.coefficients(filt, mean)
    return PhysicsInput(
        wind=mean[aero_filter.WIND], rotor_coeff=rotor, cda=cda,
        offset=offset + mean[aero_filter.BIAS], remainder=filt.remainder,
        terms=filt.prior.terms,
    )  # fmt: skip


def _oracle_input(truth: Truth | None, correction, dtype) -> OracleInput:
    if truth is None:  # before the first observation: still air, nominal vehicle
        one = jnp.ones((), dtype)
        truth = Truth(wind=jnp.zeros(3, dtype), mass_scale=one, drag_scale=one)
    held = Truth(
        wind=truth.wind.astype(dtype),
        mass_scale=truth.mass_scale.astype(dtype),
        drag_scale=truth.drag_scale.astype(dtype),
    )
    return OracleInput(truth=held, correction=correction)


# --- the prediction model's terms ----------------------------------------------------------
# What the MPC adds to the nominal model, one small frozen class per kind: the model it
# predicts with, the input that model reads, and what the controller may ask the plant for.
# ``MPCController`` composes a term instead of branching on the controller's kind; a new
# kind of prediction model is one more term (and one registry entry that names it).


@dataclasses.dataclass(frozen=True)
class HeldTerm:
    """``f_nom + p``: the estimator's disturbance (plus the correction) held over the
    horizon, or handed over per stage by a horizon estimator (``dynamics.HorizonDynamics``,
    set by ``prediction_mpc``)."""

    privileged: tuple[str, ...] = ()

    def dynamics(self, mpc: mpc_lib.MPC, est, params):
        return mpc.dynamics

    def initial_input(self, est, est0, correction, dtype):
        return correction

    def model_input(self, est, est_state, obs: Observation, p):
        return p

    def batch_input(self, est, p_model):
        """``p_model`` of a batch (a leading batch axis) as the batch-minor solver reads it:
        what every episode shares marked ``pytrees.Shared``."""
        return p_model

    @property
    def has_residual(self) -> bool:
        return False  # the disturbance it is handed is its whole residual


@dataclasses.dataclass(frozen=True)
class PhysicsTerm(HeldTerm):
    """``physics-dob`` and ``pi-wan-physics``: the drag law at the filter's wind and
    coefficients at every state the horizon visits (``PhysicsDynamics``)."""

    def dynamics(self, mpc, est, params):
        vehicle = est.physics
        return PhysicsDynamics(mpc.dt, vehicle.mass, vehicle.air_density)

    def initial_input(self, est, est0, correction, dtype):
        return _physics_input(est, est0, correction)

    def model_input(self, est, est_state, obs, p):
        return _physics_input(est, est_state, p)

    def batch_input(self, est, p_model):
        # the remainder is the estimator's own, one model for every episode: read once
        remainder = est.physics.remainder
        if remainder is None:
            return p_model
        return p_model.replace(remainder=pytrees.Shared(remainder))

    @property
    def has_residual(self) -> bool:
        return True


@dataclasses.dataclass(frozen=True)
class OracleTerm(HeldTerm):
    """The ``oracle``: the plant's own law at the true wind and scales (``OracleDynamics``),
    told by the plant (its privileged ``truth``; with the actuator model its ``actuators``)."""

    privileged: tuple[str, ...] = ("truth",)

    def dynamics(self, mpc, est, params):
        # what turns the body beyond the rate loop, read only through the actuator model
        return OracleMomentDynamics(mpc.dt, params)

    def initial_input(self, est, est0, correction, dtype):
        return _oracle_input(None, correction, dtype)

    def model_input(self, est, est_state, obs, p):
        return _oracle_input(obs.truth, p, obs.x.dtype)

    @property
    def has_residual(self) -> bool:
        return True


TERMS = {"held": HeldTerm(), "physics": PhysicsTerm(), "oracle": OracleTerm()}


# --- the controller -------------------------------------------------------------------------


@struct.dataclass
class MPCControllerState:
    """What the MPC controller carries between control steps."""

    mpc: mpc_lib.MPCState
    estimator: disturbance_lib.EstimatorState
    last_x: jax.Array  # (10,) observed state at the start of the previous step
    started: jax.Array  # () bool, False before the first step
    # (m + 2, 4) the last commands, newest last (the previous step's is ``pipe[-1]``; an
    # actuation delay of m S + r physics steps needs the m + 2 newest)
    pipe: jax.Array
    age: jax.Array  # () int, control steps since the last solve (onboard rates)
    # what a horizon estimator last handed the MPC (held between its refreshes); None for
    # an estimate held over the horizon
    horizon: dynamics.HorizonInput | None = None
    # (7,) or (13,) with the actuator model: the actuators' state at the last observation
    # (thrust, body rates, their rates of change; the PID's integrator and last rates), as
    # the controller's own commands drove them
    applied: jax.Array | None = None
    # (3,) rad/s^2 with a moment observer: the moment on the body it estimates
    moment: jax.Array | None = None


@struct.dataclass
class SolveInput:
    """What one MPC step hands its solver, and keeps for after it."""

    x: jax.Array  # (n,) the state the solve starts from (past the actuation delay); n = 17
    # with the actuator model (the applied thrust and rates after [p, q, v]; 23 under the
    # PID rate loop), else 10
    x_ref: jax.Array  # (H + 1, n) the reference it tracks (the actuators': u_ref)
    u_ref: jax.Array  # (H, 4)
    p_model: Any  # the prediction model's input (per stage for a horizon estimator)
    disturbance: jax.Array  # (3,) the acceleration added to f_nom now, for the record
    estimator: disturbance_lib.EstimatorState
    horizon: dynamics.HorizonInput | None
    applied: jax.Array | None  # (7,) or (13,) the actuators at the observation
    moment: jax.Array | None = None  # (3,) rad/s^2, the moment observer's estimate


@struct.dataclass
class MPCController:
    """The MPC on ``f_nom + correction + Λ f_w``, ``f_w`` from ``estimator``.

    Each step first shows the estimator the step just flown (the previous observation, the
    input commanded for it, and the acceleration measured over it), then solves. With
    ``reference="aware"`` the attitude, thrust and body rates it tracks are those that fly
    the trajectory in the acceleration it was given, so its cost no longer pulls against its
    own estimate; with ``"paper"`` they are the wind-free flatness reference.

    Under an actuation delay (``onboard.delay`` physics steps) it predicts its observation
    forward through the commands still in the pipe and previews the reference that much
    later, so it solves for the instant its command lands; with ``onboard.solve_every > 1``
    it re-solves every that many control periods and plays the last solution out in
    between.

    With the actuator model (``dynamics.ActuatedDynamics``, ``actuator_model="on"`` of
    ``controllers.mpc_controller``) the solve starts from the observed state and the thrust and body
    rates the actuators apply: propagated from its own commands through the lag (the oracle
    reads the plant's), and the estimator is shown the applied input of the step just flown,
    so its disturbance is what remains beyond the actuators. With a ``moment`` observer
    (``estimators.moment``) that state is corrected at each observation by the gyro's rates
    and the rate loop's integrator, and the moment it estimates is held over the horizon
    (``dynamics.MomentInput``)."""

    mpc: mpc_lib.MPC
    estimator: disturbance_lib.Estimator
    correction: jax.Array  # (3,) m/s^2 constant acceleration added to the prediction model
    onboard: Onboard = struct.field(pytree_node=False, default=Onboard())
    # "aware" or "paper" (see the class notes)
    reference: str = struct.field(pytree_node=False, default=defaults.DEFAULT_REFERENCE)
    # What the MPC adds to the nominal model (``TERMS``): the held estimate, physics-dob's
    # law, or the oracle's plant law and the privileged truth it asks for.
    term: HeldTerm = struct.field(pytree_node=False, default=HeldTerm())
    # From this many episodes in a batch on, ``step_batch`` solves batch-minor (the vector
    # lanes across episodes); below it, the vmapped single-problem solver is faster.
    batch_minor_from: int = struct.field(pytree_node=False, default=defaults.BATCH_MINOR_FROM)
    # the rate loop's disturbance estimated online (needs the actuator model); None: none
    moment: moment_lib.MomentObserver | None = struct.field(pytree_node=False, default=None)

    # --- the optional members of ``types.Controller`` ---

    @property
    def horizon(self) -> int:
        return self.mpc.horizon

    @property
    def preview_dt(self) -> float:
        return self.mpc.dt

    @property
    def lead(self) -> float:
        return self.onboard.lead

    @property
    def extra_fields(self) -> tuple[str, ...]:
        asked = self.term.privileged
        # a controller told the truth starts its actuator model from the plant's actuators
        return (*asked, "actuators") if asked and self.actuated else asked

    @property
    def actuated(self) -> bool:
        """True when the prediction model carries the actuators (``dynamics.ActuatedDynamics``)."""
        return mpc_lib.is_actuated(self.mpc)

    def cost_weights(self) -> mpc_lib.Weights:
        return self.mpc.weights

    def with_onboard(self, onboard: Onboard) -> MPCController:
        """This controller with a sensing profile's onboard settings: the delay it
        compensates, its solve period, its estimator's refresh period."""
        est = self.estimator
        if onboard.estimator_every is not None:
            est = est.replace(every=onboard.estimator_every)
        return self.replace(estimator=est, onboard=onboard)

    # --- the step ---

    @property
    def staged(self) -> bool:
        """True when the estimator hands the MPC a disturbance per horizon stage."""
        return self.estimator.staged

    @property
    def _shift(self) -> float:
        """MPC steps between two solves (the warm start's shift)."""
        return self.onboard.solve_every * self.onboard.control_dt / self.mpc.dt

    def init(self, x0, reference: Reference) -> MPCControllerState:
        if self.staged != mpc_lib.is_staged(self.mpc):
            raise ValueError(
                "an estimator along the horizon (or with a thrust gain) needs the MPC's model "
                "mpc.HorizonDynamics and no other estimator may use it: build the controller "
                "with controllers.mpc_controller or mpc_controller.prediction_mpc"
            )
        correction = self.correction.astype(x0.dtype)
        est0 = disturbance_lib.init(self.estimator, x0, reference.inputs[0])
        p0 = self.term.initial_input(self.estimator, est0, correction, x0.dtype)
        horizon = None
        if self.staged:
            h = self.mpc.horizon
            horizon = dynamics.HorizonInput(
                offsets=jnp.tile(correction[None], (h, 1)), thrust_gain=jnp.zeros(h, x0.dtype)
            )
            p0 = horizon
        m, _ = self.onboard.split
        applied = None
        if self.actuated:  # at the first reference input, the rates steady
            applied = self.mpc.dynamics.steady(reference.inputs[0].astype(x0.dtype))
        moment = None
        if self.moment is not None:
            if not self.actuated or self.staged or self.term.privileged:
                raise ValueError(
                    "a moment observer needs the actuator model, an estimate held over the "
                    "horizon and no privileged truth (not the oracle): build it with "
                    "controllers.mpc_controller(..., actuator_model='on', moment_estimate='on')"
                )
            moment = jnp.zeros(dynamics.MOMENT_DIM, x0.dtype)
            p0 = dynamics.MomentInput(inner=p0, moment=moment)
        x_model = x0 if applied is None else jnp.concatenate([x0, applied])
        return MPCControllerState(
            mpc=mpc_lib.init(self.mpc, x_model, reference.inputs[:-1], p0),
            estimator=est0,
            last_x=x0,
            started=jnp.zeros((), bool),
            pipe=jnp.tile(reference.inputs[0][None], (m + 2, 1)),
            age=jnp.zeros((), jnp.int32),
            horizon=horizon,
            applied=applied,
            moment=moment,
        )

    def _dynamics_for(self, dt: float):
        dyn = self.mpc.dynamics
        if isinstance(dyn, dynamics.ActuatedDynamics):
            return dyn.with_dt(dt)
        if dataclasses.is_dataclass(dyn) and hasattr(dyn, "dt"):
            return dataclasses.replace(dyn, dt=dt)
        return dynamics.nominal_dynamics(dt)

    def _predict(self, x, pipe, p):
        """``x`` carried over the actuation delay through the commands in flight: ``r``
        substeps of the oldest, then ``m`` whole periods of the newer ones."""
        m, r = self.onboard.split
        if r:
            x = self._dynamics_for(r * self.onboard.physics_dt)(x, pipe[-(m + 1)], p)
        step = self._dynamics_for(self.onboard.control_dt)
        for j in range(m):
            x = step(x, pipe[-(m - j)], p)
        return x.at[nominal.QUAT].set(nominal.quat_normalize(x[nominal.QUAT]))

    def _received(self, pipe) -> list[tuple[float, jax.Array]]:
        """The commands the plant received over the step just flown, with how long each
        (s): the actuation delay splits the period between two of the pipe's."""
        m, r = self.onboard.split
        head = r * self.onboard.physics_dt
        pieces = [(head, pipe[-(m + 2)])] if r else []
        return pieces + [(self.onboard.control_dt - head, pipe[-(m + 1)])]

    def _applied(self, pipe):
        """The mean input the plant received over the step just flown (known delay)."""
        # ``_received``'s split, written as it always was: the estimators' input stays
        # bit-identical to the flights recorded before the actuator model.
        if self.onboard.delay == 0:
            return pipe[-1]
        m, r = self.onboard.split
        frac = r * self.onboard.physics_dt / self.onboard.control_dt
        return frac * pipe[-(m + 2)] + (1.0 - frac) * pipe[-(m + 1)]

    def _actuators(self, state: MPCControllerState, obs: Observation):
        """``(now (7,) or (13,), mean (4,), moment (3,) or None)``: the actuators' state at this
        observation and the mean input they applied over the step just flown, driven by the
        commands the plant received from the last estimate on (and the held moment
        estimate), then corrected by the observation's rates and integrator where there is
        a moment observer (the oracle's now: the plant's own)."""
        lag = self.mpc.dynamics
        a, mean, total = state.applied, 0.0, self.onboard.control_dt
        before = state.applied[dynamics.APPLIED]
        for length, u in self._received(state.pipe):
            end, avg = lag.lag(a, u, length, state.moment)
            a, mean = end, mean + (length / total) * avg
        moment = state.moment
        if self.moment is not None and obs.rates is not None:
            a, moment = moment_lib.correct(
                self.moment, lag, self.onboard.control_dt, a, state.moment, obs.rates,
                obs.rate_integral,
            )  # fmt: skip
            moment = jnp.where(state.started, moment, state.moment)
        now = jnp.where(state.started, a, state.applied)
        mean = jnp.where(state.started, mean, before)
        if "actuators" in self.extra_fields and obs.actuators is not None:
            now = lag.from_actuators(obs.actuators, mean.dtype)
        return now, mean, moment

    def _along_horizon(self, state, est_state, x, reference: Reference, now):
        """The estimator's disturbance at each stage of the horizon (along the reference or
        the warm start from ``x``, ``Estimator.horizon_source``); between the estimator's
        refreshes the last one handed over, shifted. ``now``: its estimate of now held
        (a ``dynamics.HorizonInput`` of one stage)."""
        h, shift = self.mpc.horizon, self._shift
        if self.estimator.horizon_source == "reference":
            # the reference that flies the trajectory in the disturbance of now: the
            # attitude and thrust the vehicle will hold, not the wind-free ones
            aware = disturbance_aware(reference, now.offsets, now.thrust_gain)
            rows_x, rows_u = aware.states[: h + 1], aware.inputs[:h]
        else:
            rows_u = mpc_lib.shift(state.mpc.inputs, shift)
            rows_x = mpc_lib.shift(state.mpc.states, shift).at[0].set(x)
        rows_x = rows_x[:, : nominal.STATE_DIM]  # the actuators' states are the model's own
        new = disturbance_lib.along_horizon(self.estimator, est_state, rows_x, rows_u)
        new = new.replace(offsets=new.offsets + self.correction.astype(x.dtype)[None])
        if self.estimator.every == 1:
            return new
        fresh = disturbance_lib.refreshed(self.estimator, est_state) | ~state.started
        held = jax.tree.map(lambda a: mpc_lib.shift(a, shift), state.horizon)
        return jax.tree.map(lambda a, b: jnp.where(fresh, a, b), new, held)

    def _estimate(self, state: MPCControllerState, obs: Observation, last_u):
        """The estimator shown the step just flown; its disturbance of now ``(3,)`` and the
        model input that holds it (the oracle's: the truth; a horizon estimator's: one
        stage, bridging the delay)."""
        observed = disturbance_lib.observe(
            self.estimator, state.estimator, state.last_x, last_u, obs.accel
        )
        est_state = jax.tree.map(
            lambda new, old: jnp.where(state.started, new, old), observed, state.estimator
        )
        p = self.correction.astype(obs.x.dtype) + disturbance_lib.disturbance(
            self.estimator, est_state
        )
        p_model = self.term.model_input(self.estimator, est_state, obs, p)
        if self.term.has_residual:
            # Its aware reference and its record: the model's residual at the observed state.
            p = self._model_of_the_plant.residual(obs.x, last_u, p_model)
        if self.staged:
            gain = disturbance_lib.thrust_gain(self.estimator, est_state)
            p_model = dynamics.HorizonInput(offsets=p, thrust_gain=gain)
        return est_state, p, p_model

    @property
    def _model_of_the_plant(self):
        """The 10-state prediction model (inside the actuator model when there is one)."""
        dyn = self.mpc.dynamics
        return dyn.inner if isinstance(dyn, dynamics.ActuatedDynamics) else dyn

    def _prepare(self, state: MPCControllerState, obs: Observation, reference: Reference):
        """Everything of a step before the solve: the estimate, the state the solve starts
        from (past the delay) and the reference it tracks."""
        applied, x, moment = None, obs.x, None
        if self.actuated:
            applied, shown, moment = self._actuators(state, obs)
            x = jnp.concatenate([obs.x, applied])
        else:
            shown = self._applied(state.pipe)
        est_state, p, p_model = self._estimate(state, obs, shown)
        if moment is not None:
            p_model = dynamics.MomentInput(inner=p_model, moment=moment)
        x = x if self.onboard.delay == 0 else self._predict(x, state.pipe, p_model)
        horizon = state.horizon
        if self.staged:
            horizon = self._along_horizon(state, est_state, x, reference, p_model)
            p_model, p = horizon, horizon.offsets[0]
        if self.reference == "aware":
            if self.staged:  # one disturbance per reference point (the last one held)
                gain = horizon.thrust_gain
                reference = disturbance_aware(
                    reference,
                    jnp.concatenate([horizon.offsets, horizon.offsets[-1:]]),
                    jnp.concatenate([gain, gain[-1:]]),
                )
            else:
                reference = disturbance_aware(reference, p)
        x_ref = reference.states
        if self.actuated:  # the actuators' reference: the reference inputs (zero weight)
            u = reference.inputs.astype(x_ref.dtype)
            rest = jnp.zeros((u.shape[0], self.mpc.dynamics.actuator_dim - u.shape[1]), u.dtype)
            x_ref = jnp.concatenate([x_ref, u, rest], axis=1)
        return SolveInput(
            x=x, x_ref=x_ref, u_ref=reference.inputs[:-1], p_model=p_model,
            disturbance=p, estimator=est_state, horizon=horizon, applied=applied, moment=moment,
        )  # fmt: skip

    def _finish(self, state: MPCControllerState, obs: Observation, prep: SolveInput, u, solved):
        """Everything of a step after the solve: the onboard solve rate, the new state."""
        age = jnp.zeros((), jnp.int32)
        every = self.onboard.solve_every
        if every > 1:
            # Re-solve every ``every`` periods (and at the first step); in between, play the
            # last solution out and keep its warm start.
            solve = (~state.started) | (state.age + 1 >= every)
            age = jnp.where(solve, 0, state.age + 1)
            played = state.mpc.inputs[jnp.minimum(age, self.mpc.horizon - 1)]
            u = jnp.where(solve, u, played)
            solved = jax.tree.map(lambda new, old: jnp.where(solve, new, old), solved, state.mpc)
        new = MPCControllerState(
            mpc=solved,
            estimator=prep.estimator,
            last_x=obs.x,
            started=jnp.ones((), bool),
            pipe=jnp.concatenate([state.pipe[1:], u[None]]),
            age=age,
            horizon=prep.horizon,
            applied=prep.applied,
            moment=prep.moment,
        )
        moment = prep.moment
        info = ControlInfo(
            disturbance=prep.disturbance,
            fallback=solved.fallbacks - state.mpc.fallbacks,
            moment=jnp.zeros(3, prep.disturbance.dtype) if moment is None else moment,
        )
        return u, new, info

    def step(self, state: MPCControllerState, obs: Observation, reference: Reference):
        prep = self._prepare(state, obs, reference)
        u, solved = mpc_lib.update(
            self.mpc, state.mpc, prep.x, prep.x_ref, prep.u_ref, prep.p_model, steps=self._shift
        )
        return self._finish(state, obs, prep, u, solved)

    def step_batch(self, states: MPCControllerState, obs: Observation, references: Reference):
        """``jax.vmap(step)`` over a batch-major batch, with the solve laid out batch-minor
        (``mpc.update_batch``) from ``batch_minor_from`` episodes on."""
        if states.started.shape[0] < self.batch_minor_from:
            return pytrees.map_batch(self.step)(states, obs, references)
        prep = jax.vmap(self._prepare)(states, obs, references)
        inner, moment = dynamics.split_moment(prep.p_model)
        p_model = self.term.batch_input(self.estimator, inner)
        if moment is not None:
            p_model = dynamics.MomentInput(inner=p_model, moment=moment)
        u, solved = mpc_lib.update_batch(
            self.mpc, states.mpc, prep.x, prep.x_ref, prep.u_ref, p_model, steps=self._shift
        )
        return jax.vmap(self._finish)(states, obs, prep, u, solved)


# --- building controllers ---------------------------------------------------------------------


def _params(plant) -> QuadParams:
    # A controller reads only the vehicle's parameters of a plant (``sim.plant.Plant``), never
    # the simulator itself; no plant means the default vehicle.
    return QuadParams().validate() if plant is None else plant.params


def default_mpc(plant=None, **overrides) -> mpc_lib.MPC:
    """The MPC of the closed loops: H = 20 at the control period (0.4 s ahead), one
    Gauss-Newton iteration per control step, the paper's weights, thrust bounded by the
    plant's thrust-to-weight and body rates by +-6 rad/s (``plant`` a ``sim.plant.Plant``,
    whose ``params`` alone are read; ``None``: the default vehicle)."""
    params = _params(plant)
    options = dict(horizon=20, dt=params.control_dt, iterations=1, thrust_max=params.thrust_max)
    options.update(overrides)
    return mpc_lib.make(**options)


def prediction_mpc(mpc: mpc_lib.MPC, est: disturbance_lib.Estimator) -> mpc_lib.MPC:
    """``mpc`` with the prediction model ``est`` needs: ``dynamics.HorizonDynamics`` for an
    estimator that hands over a disturbance per stage, else ``mpc`` as it is."""
    if est.staged and not mpc_lib.is_staged(mpc):
        return mpc.replace(dynamics=dynamics.HorizonDynamics(mpc.dt))
    return mpc


def with_model_form(
    ctrl: MPCController, linearization: str = "closed", remainder_at: str = "stage"
) -> MPCController:
    """``ctrl`` with its prediction model in another form: ``linearization``
    (``LINEARIZATIONS``) ``"closed"`` as built, ``"jacfwd"`` as before issue 49 (a physics
    model, ``PhysicsDynamics``, in its earlier form, and the actuator model's Jacobians taken
    dense, ``ActuatedDynamics(structured=False)``); ``remainder_at`` (``REMAINDER_AT``) where
    a physics model evaluates its learned remainder. What ``experiments/bench_step_cost.py``
    and ``bench_mpc.py --actuator-model`` measure against; any other model as it is."""
    if linearization not in LINEARIZATIONS:
        raise ValueError(
            f"linearization must be one of {', '.join(LINEARIZATIONS)}, got {linearization!r}"
        )
    dyn = ctrl.mpc.dynamics
    actuated = isinstance(dyn, dynamics.ActuatedDynamics)
    inner = dyn.inner if actuated else dyn
    if isinstance(inner, PhysicsDynamics):
        inner = dataclasses.replace(inner, linearization=linearization, remainder_at=remainder_at)
    if actuated:
        inner = dataclasses.replace(dyn, inner=inner, structured=linearization == "closed")
    return ctrl.replace(mpc=ctrl.mpc.replace(dynamics=inner))


def check_reference(reference: str) -> str:
    """``reference`` if it names a reference mode, else a ``ValueError`` naming them."""
    if reference not in defaults.REFERENCES:
        raise ValueError(
            f"unknown reference {reference!r}: choose one of {', '.join(defaults.REFERENCES)}"
        )
    return reference


def check_correction(correction) -> jax.Array:
    """A constant correction ``(3,)`` m/s^2 (zeros for ``None``); ``ValueError`` unless it
    is 1 or 3 finite numbers (a traced one passes through, broadcast)."""
    if correction is None:
        return jnp.zeros(3, jnp.float32)
    arr = pytrees.concrete(correction)
    if arr is None:
        return jnp.broadcast_to(correction, (3,))
    if arr.shape not in ((), (3,)) or not np.all(np.isfinite(arr)):
        raise ValueError(
            f"correction must be a finite acceleration of shape (3,) in m/s^2, got {arr!r}"
        )
    return jnp.broadcast_to(jnp.asarray(correction, jnp.float32), (3,))


def model_term(term: str, est: disturbance_lib.Estimator) -> HeldTerm:
    """The prediction model's term ``term`` (a ``registry.TERM_NAMES`` name: an entry's),
    physics-dob's law for any estimator of kind ``physics``."""
    if term != "oracle" and est.kind == "physics":
        return TERMS["physics"]
    return TERMS[term]


def assemble(
    mpc: mpc_lib.MPC,
    est: disturbance_lib.Estimator,
    term: str = "held",
    plant=None,
    *,
    reference: str = defaults.DEFAULT_REFERENCE,
    actuator_model: bool = False,
    correction=None,
    moment: moment_lib.MomentObserver | None = None,
) -> MPCController:
    """The MPC controller of an optimiser ``mpc`` (at the weights it flies) and an estimator
    ``est`` on ``plant`` (whose ``params`` alone are read; ``None``: the default vehicle):
    the prediction model ``term`` needs (``model_term``), through the plant's actuators with
    ``actuator_model`` (``dynamics.ActuatedDynamics``: the rotors' lag on the thrust, the
    body-rate loop through the same rotors, once per physics step), and with a ``moment``
    observer the rate loop's disturbance estimated online (``estimators.moment``). What
    ``controllers.build`` makes of a resolved spec, and what tuning builds inside its traced
    loss."""
    check_reference(reference)
    params = _params(plant)
    term_ = model_term(term, est)
    mpc = prediction_mpc(mpc, est)
    mpc = mpc.replace(dynamics=term_.dynamics(mpc, est, params))
    if actuator_model:
        # the plant's rate loop, once per physics step (``dynamics.actuator_system``)
        mpc = mpc.replace(dynamics=dynamics.for_vehicle(mpc.dynamics, params))
    return MPCController(
        mpc=mpc,
        estimator=est,
        correction=check_correction(correction),
        onboard=Onboard(control_dt=params.control_dt, physics_dt=params.physics_dt),
        reference=reference,
        term=term_,
        moment=moment,
    )
