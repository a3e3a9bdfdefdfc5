"""Closed loops: any controller on any plant, one batched step scanned over an episode.

Notation (``B`` episodes in a batch, ``P`` reference points a controller previews):

* A **controller** is a pytree with ``init(x0, reference) -> state`` and
  ``step(state, observation, reference) -> (u, state, ControlInfo)``, like an optax
  ``(init, update)`` pair. Two kinds here: ``Flatness`` (the trajectory's differential-flatness
  feed-forward plus a geometric position feedback, the baseline under everything) and
  ``MPCController`` (the shooting MPC of ``piwan_jax.mpc`` on ``f_nom + correction + Λ f_w``,
  ``f_w`` from a disturbance estimator: Nom-, TCN-, PI-MLP-, PI-TCN-, PI-WAN- and DOB-MPC).
* A **scenario** (``Scenario``) is everything that describes one episode: trajectory, wind,
  mass and drag scales, start time, initial-state offset and a PRNG key.
* ``episode(plant, controller, scenarios, steps=N)`` is one ``lax.scan`` over control steps
  of a *batched* step: the observation, the controller, the actuation and the plant are each
  mapped over the batch inside the step (a single episode is a batch of one); a controller
  with a ``step_batch(states, observations, references)`` method is called on the whole
  batch instead, which is where a batch-minor solver plugs in. The step has
  three hooks (``Hooks``): how the controller's ``Observation`` is formed from the plant,
  how commands travel to the plant, and what the plant samples at each physics substep.
  The default hooks are the paper's setting: the true state, the true mean acceleration of
  the step just flown, commands applied at once, nothing sampled.

``fly`` (flatness baseline), ``track`` (one MPC episode) and ``track_many`` (a sharded batch)
are the jitted entry points; ``piwan_jax.tuning`` differentiates through ``episode`` itself.
The MPC benchmark closes the same loop around the nominal model: ``plant.make("nominal")``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from piwan_jax import controllers, defaults, graphs, nominal, pytrees, sharding
from piwan_jax import estimator as estimator_lib
from piwan_jax import mpc as mpc_lib
from piwan_jax import plant as plant_lib
from piwan_jax import trajectories as trajectories_lib
from piwan_jax import wind as wind_lib

# Re-exported: the controller registry lives in ``piwan_jax.controllers``.
CONTROLLERS = controllers.NAMES
LEARNED = controllers.LEARNED
checkpoint_root = controllers.checkpoint_root
check_controller = controllers.check
make_estimator = controllers.make_estimator
load_controller_model = controllers.load_model


# --- what one episode is ------------------------------------------------------------------


@struct.dataclass
class Scenario:
    """One episode's description (every field traced, so ``vmap`` sweeps any of them)."""

    trajectory: Any  # a trajectory pytree (``trajectories.get`` / ``custom``)
    wind: wind_lib.Wind
    mass_scale: jax.Array  # () plant mass and inertia over the nominal
    drag_scale: jax.Array  # () plant drag over the nominal
    t0: jax.Array  # () s, start time on the trajectory (the vehicle starts on its reference)
    x0_offset: jax.Array  # (10,) added to the reference state at t0 (quaternion renormalised)
    key: jax.Array  # (2,) uint32 PRNG key for whatever the step draws (sensor noise)


def scenario(
    trajectory,
    wind=None,
    *,
    mass_scale=1.0,
    drag_scale=1.0,
    t0=0.0,
    x0_offset=None,
    seed: int = 0,
) -> Scenario:
    """A validated ``Scenario``: ``trajectory`` a trajectory, a name or ``"module:function"``;
    ``wind`` a ``Wind``, ``None`` (still air) or ``(vx, vy[, vz])`` m/s; ``x0_offset`` a
    ``(10,)`` offset of the start state from the reference (position and velocity in m and
    m/s; a quaternion offset is renormalised); ``seed`` the scenario's PRNG seed."""
    trajectory, wind = as_trajectory(trajectory), as_wind(wind)
    for name, value in (("mass_scale", mass_scale), ("drag_scale", drag_scale)):
        plant_lib.check_scale(name, value)
    offset = np.zeros(nominal.STATE_DIM) if x0_offset is None else _check_offset(x0_offset)
    t0 = _check_t0(t0, trajectory)
    return Scenario(
        trajectory=trajectories_lib.anonymous(trajectory),
        wind=wind,
        mass_scale=pytrees.array(mass_scale, dtype=float),
        drag_scale=pytrees.array(drag_scale, dtype=float),
        t0=pytrees.array(t0, dtype=float),
        x0_offset=pytrees.array(offset, dtype=float),
        key=pytrees.prng_key(int(seed)),
    )


def stack_scenarios(scenarios) -> Scenario:
    """A batch ``(B, ...)`` of scenarios of one trajectory type."""
    scenarios = list(scenarios)
    if not scenarios:
        raise ValueError("stack_scenarios needs at least one scenario")
    return Scenario(
        trajectory=trajectories_lib.stack([s.trajectory for s in scenarios]),
        wind=wind_lib.stack([s.wind for s in scenarios]),
        **{
            f: pytrees.stack([getattr(s, f) for s in scenarios])
            for f in ("mass_scale", "drag_scale", "t0", "x0_offset", "key")
        },
    )


def start_state(sc: Scenario) -> jax.Array:
    """The episode's first state ``(10,)``: the reference at ``t0`` plus the offset."""
    x_ref, _ = sc.trajectory.reference(sc.t0)
    x0 = x_ref + sc.x0_offset.astype(x_ref.dtype)
    return x0.at[nominal.QUAT].set(nominal.quat_normalize(x0[nominal.QUAT]))


def _check_offset(x0_offset):
    try:
        arr = np.asarray(x0_offset, dtype=float)
    except jax.errors.TracerArrayConversionError:
        return x0_offset
    if arr.shape != (nominal.STATE_DIM,) or not np.all(np.isfinite(arr)):
        raise ValueError(
            f"x0_offset must be 10 finite numbers [dp(3), dq(4), dv(3)], got shape {arr.shape}"
        )
    return arr


def _check_t0(t0, trajectory):
    try:
        value = float(t0)
    except (TypeError, jax.errors.ConcretizationTypeError):
        return t0
    if not np.isfinite(value) or value < 0 or value >= trajectory.duration:
        raise ValueError(f"t0 must be a start time in [0, {trajectory.duration}) s, got {t0!r}")
    return value


# --- what a controller sees and returns -----------------------------------------------------


@struct.dataclass
class Reference:
    """The reference a controller previews at one control step (point 0 is now)."""

    states: jax.Array  # (P, 10) flatness reference states, spaced by the controller's preview_dt
    inputs: jax.Array  # (P, 4) flatness reference inputs
    accel: jax.Array  # (P, 3) m/s^2, the trajectory's acceleration (for aware references)
    jerk: jax.Array  # (P, 3) m/s^3, its jerk


def reference_points(trajectory, times) -> Reference:
    """The flatness reference and the trajectory's acceleration and jerk at ``times (P,)``."""

    def one(t):
        x, u = trajectory.reference(t)
        return Reference(
            states=x, inputs=u, accel=trajectory.acceleration(t), jerk=trajectory.jerk(t)
        )

    return jax.vmap(one)(times)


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
    q, u = jax.vmap(trajectories_lib.flat_attitude_and_input)(thrust, reference.jerk)
    if thrust_gain is not None:  # the model's thrust is (1 + g) T: command less for as much
        u = u.at[:, 0].divide(1.0 + jnp.broadcast_to(thrust_gain, u.shape[:1]))
    return reference.replace(states=reference.states.at[:, nominal.QUAT].set(q), inputs=u)


@struct.dataclass
class Truth:
    """What only the ``oracle`` is told: the plant's own disturbance parameters now."""

    wind: jax.Array  # (3,) m/s, the wind the plant holds over the coming step
    mass_scale: jax.Array  # ()
    drag_scale: jax.Array  # ()


@struct.dataclass
class Observation:
    """What the controller is told at the start of a control step."""

    x: jax.Array  # (10,) state [p, q, v] (estimated under a sensing profile)
    accel: jax.Array  # (3,) m/s^2, measured mean acceleration of the step just flown (0 first)
    truth: Truth | None = None  # filled only for a controller that asks (``privileged``)


@struct.dataclass
class ControlInfo:
    """What a controller reports per step, for the record."""

    disturbance: jax.Array  # (3,) m/s^2 acceleration the MPC added to f_nom (0 for others)
    fallback: jax.Array  # () int, 1 when this step's solve was non-finite and replaced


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
    thrust_max: float = struct.field(pytree_node=False, default=4.5 * nominal.GRAVITY)
    preview_dt: float = struct.field(pytree_node=False, default=defaults.CONTROL_DT)
    horizon: int = struct.field(pytree_node=False, default=0)  # previews only the present

    def init(self, x0, reference: Reference):
        return jnp.zeros((), x0.dtype)

    def step(self, state, obs: Observation, reference: Reference):
        u = flatness_control(
            obs.x, reference.states[0], reference.inputs[0], self.gains, self.thrust_max
        )
        info = ControlInfo(disturbance=jnp.zeros(3, u.dtype), fallback=jnp.zeros((), jnp.int32))
        return u, state, info

    def cost_weights(self) -> mpc_lib.Weights:
        return mpc_lib.Weights.paper()


@struct.dataclass
class MPCControllerState:
    """What the MPC controller carries between control steps."""

    mpc: mpc_lib.MPCState
    estimator: estimator_lib.EstimatorState
    last_x: jax.Array  # (10,) observed state at the start of the previous step
    started: jax.Array  # () bool, False before the first step
    # (m + 2, 4) the last commands, newest last (the previous step's is ``pipe[-1]``; an
    # actuation delay of m S + r physics steps needs the m + 2 newest)
    pipe: jax.Array
    age: jax.Array  # () int, control steps since the last solve (onboard rates)
    # what a horizon estimator last handed the MPC (held between its refreshes); None for
    # an estimate held over the horizon
    horizon: mpc_lib.HorizonInput | None = None


@struct.dataclass
class OracleInput:
    """The oracle's model input: the plant's own disturbance parameters, held."""

    wind: jax.Array  # (3,) m/s
    mass_scale: jax.Array  # ()
    drag_scale: jax.Array  # ()
    correction: jax.Array  # (3,) m/s^2, the controller's constant correction


@dataclasses.dataclass(frozen=True)
class OracleDynamics:
    """The MPC's model for the ``oracle``: the nominal model with the plant's own thrust
    scaling (a payload divides the thrust) and aerodynamic law (``plant.physics``) at the
    wind it is given, held over the horizon; RK4 over one step of ``dt``. Rotor thrusts
    are taken at the commanded collective thrust (the rate loop and the 30 ms motor lag are
    faster than the horizon)."""

    dt: float
    params: Any  # plant_lib.QuadParams (hashable)

    def residual(self, x, u, p: OracleInput) -> jax.Array:
        """The acceleration ``(3,)`` the plant adds to the nominal model at ``(x, u)``."""
        from piwan_jax.plant import physics

        prm = self.params
        q, v = x[nominal.QUAT], x[nominal.VEL]
        thrust = jnp.clip(u[0], 0.0, prm.thrust_max)
        rotor = jnp.full(4, prm.mass * thrust / 4.0, x.dtype)
        f_aero = physics.aero_force(prm, q, v, p.wind.astype(x.dtype), rotor, p.drag_scale)
        z = nominal.rotate(q, jnp.array([0.0, 0.0, 1.0], x.dtype))
        gain = 1.0 / p.mass_scale - 1.0
        return z * u[0] * gain + f_aero / (prm.mass * p.mass_scale) + p.correction

    def __call__(self, x, u, p: OracleInput):
        def xdot(x, u):
            dx = nominal.xdot(x, u)
            dv = dx[nominal.VEL] + self.residual(x, u, p)
            return jnp.concatenate([dx[: nominal.VEL.start], dv])

        return nominal.rk4(xdot, self.dt)(x, u)


@struct.dataclass
class _Solve:
    """What one MPC step hands its solver, and keeps for after it."""

    x: jax.Array  # (10,) the state the solve starts from (past the actuation delay)
    x_ref: jax.Array  # (H + 1, 10) the reference it tracks
    u_ref: jax.Array  # (H, 4)
    p_model: Any  # the prediction model's input (per stage for a horizon estimator)
    disturbance: jax.Array  # (3,) the acceleration added to f_nom now, for the record
    estimator: estimator_lib.EstimatorState
    horizon: mpc_lib.HorizonInput | None


@struct.dataclass
class MPCController:
    """The MPC on ``f_nom + correction + Λ f_w``, ``f_w`` from ``estimator``.

    Each step first shows the estimator the step just flown (the previous observation, the
    input commanded for it, and the acceleration measured over it), then solves. With
    ``reference="aware"`` the attitude, thrust and body rates it tracks are those that fly
    the trajectory in the acceleration it was given, so its cost no longer pulls against its
    own estimate; with ``"paper"`` they are the wind-free flatness reference."""

    mpc: mpc_lib.MPC
    estimator: estimator_lib.Estimator
    correction: jax.Array  # (3,) m/s^2 constant acceleration added to the prediction model
    control_dt: float = struct.field(pytree_node=False, default=defaults.CONTROL_DT)
    # "aware": track the reference that flies the trajectory in the disturbance the MPC is
    # given (``disturbance_aware``); "paper": the wind-free flatness reference.
    reference: str = struct.field(pytree_node=False, default=defaults.DEFAULT_REFERENCE)
    # Actuation delay in physics steps (of ``physics_dt``): the controller predicts its
    # observation forward through the commands still in the pipe and previews the
    # reference that much later, so it solves for the instant its command lands.
    delay: int = struct.field(pytree_node=False, default=0)
    physics_dt: float = struct.field(pytree_node=False, default=defaults.CONTROL_DT / 10)
    # Control periods between solves (onboard rates); in between, the last solution's
    # inputs are played out in order.
    solve_every: int = struct.field(pytree_node=False, default=1)
    # The oracle: the MPC's model holds the plant's law (``OracleDynamics``) and is told
    # the truth (``Observation.truth``); its estimator is "none".
    oracle: bool = struct.field(pytree_node=False, default=False)
    # From this many episodes in a batch on, ``step_batch`` solves batch-minor (the vector
    # lanes across episodes); below it, the vmapped single-problem solver is faster.
    batch_minor_from: int = struct.field(pytree_node=False, default=defaults.BATCH_MINOR_FROM)

    @property
    def horizon(self) -> int:
        return self.mpc.horizon

    @property
    def preview_dt(self) -> float:
        return self.mpc.dt

    @property
    def lead(self) -> float:
        """Seconds ahead of the observation at which this controller's command lands."""
        return self.delay * self.physics_dt

    @property
    def privileged(self) -> bool:
        return self.oracle

    @property
    def _split(self) -> tuple[int, int]:
        return divmod(self.delay, int(round(self.control_dt / self.physics_dt)))

    @property
    def staged(self) -> bool:
        """True when the estimator hands the MPC a disturbance per horizon stage."""
        return self.estimator.staged

    def init(self, x0, reference: Reference) -> MPCControllerState:
        if self.staged != mpc_lib.is_staged(self.mpc):
            raise ValueError(
                "an estimator along the horizon (or with a thrust gain) needs the MPC's model "
                "mpc.HorizonDynamics and no other estimator may use it: build the controller "
                "with closed_loop.mpc_controller or closed_loop.prediction_mpc"
            )
        correction = self.correction.astype(x0.dtype)
        p0 = self._oracle_input(None, correction, x0.dtype) if self.oracle else correction
        horizon = None
        if self.staged:
            h = self.mpc.horizon
            horizon = mpc_lib.HorizonInput(
                offsets=jnp.tile(correction[None], (h, 1)), thrust_gain=jnp.zeros(h, x0.dtype)
            )
            p0 = horizon
        m, _ = self._split
        return MPCControllerState(
            mpc=mpc_lib.init(self.mpc, x0, reference.inputs[:-1], p0),
            estimator=estimator_lib.init(self.estimator, x0, reference.inputs[0]),
            last_x=x0,
            started=jnp.zeros((), bool),
            pipe=jnp.tile(reference.inputs[0][None], (m + 2, 1)),
            age=jnp.zeros((), jnp.int32),
            horizon=horizon,
        )

    def _oracle_input(self, truth: Truth | None, correction, dtype) -> OracleInput:
        if truth is None:  # before the first observation: still air, nominal vehicle
            one = jnp.ones((), dtype)
            truth = Truth(wind=jnp.zeros(3, dtype), mass_scale=one, drag_scale=one)
        return OracleInput(
            wind=truth.wind.astype(dtype), mass_scale=truth.mass_scale.astype(dtype),
            drag_scale=truth.drag_scale.astype(dtype), correction=correction,
        )  # fmt: skip

    def _dynamics_for(self, dt: float):
        dyn = self.mpc.dynamics
        if dataclasses.is_dataclass(dyn) and hasattr(dyn, "dt"):
            return dataclasses.replace(dyn, dt=dt)
        return mpc_lib.nominal_dynamics(dt)

    def _predict(self, x, pipe, p):
        """``x`` carried over the actuation delay through the commands in flight: ``r``
        substeps of the oldest, then ``m`` whole periods of the newer ones."""
        m, r = self._split
        if r:
            x = self._dynamics_for(r * self.physics_dt)(x, pipe[-(m + 1)], p)
        step = self._dynamics_for(self.control_dt)
        for j in range(m):
            x = step(x, pipe[-(m - j)], p)
        return x.at[nominal.QUAT].set(nominal.quat_normalize(x[nominal.QUAT]))

    def _applied(self, pipe):
        """The mean input the plant received over the step just flown (known delay)."""
        m, r = self._split
        frac = r * self.physics_dt / self.control_dt
        return frac * pipe[-(m + 2)] + (1.0 - frac) * pipe[-(m + 1)]

    def _along_horizon(self, state, est_state, x, shift, reference: Reference, now):
        """The estimator's disturbance at each stage of the horizon (along the reference or
        the warm start from ``x``, ``Estimator.horizon_source``); between the estimator's
        refreshes the last one handed over, shifted. ``now``: its estimate of now held
        (a ``mpc.HorizonInput`` of one stage)."""
        h = self.mpc.horizon
        if self.estimator.horizon_source == "reference":
            # the reference that flies the trajectory in the disturbance of now: the
            # attitude and thrust the vehicle will hold, not the wind-free ones
            aware = disturbance_aware(reference, now.offsets, now.thrust_gain)
            rows_x, rows_u = aware.states[: h + 1], aware.inputs[:h]
        else:
            rows_u = mpc_lib.shift(state.mpc.inputs, shift)
            rows_x = mpc_lib.shift(state.mpc.states, shift).at[0].set(x)
        new = estimator_lib.along_horizon(self.estimator, est_state, rows_x, rows_u)
        new = new.replace(offsets=new.offsets + self.correction.astype(x.dtype)[None])
        if self.estimator.every == 1:
            return new
        fresh = estimator_lib.refreshed(self.estimator, est_state) | ~state.started
        held = jax.tree.map(lambda a: mpc_lib.shift(a, shift), state.horizon)
        return jax.tree.map(lambda a, b: jnp.where(fresh, a, b), new, held)

    def _prepare(self, state: MPCControllerState, obs: Observation, reference: Reference):
        """Everything of a step before the solve: the estimator shown the step just flown,
        the model's input, the state the solve starts from and the reference it tracks."""
        last_u = state.pipe[-1] if self.delay == 0 else self._applied(state.pipe)
        observed = estimator_lib.observe(
            self.estimator, state.estimator, state.last_x, last_u, obs.accel
        )
        est_state = jax.tree.map(
            lambda new, old: jnp.where(state.started, new, old), observed, state.estimator
        )
        p = self.correction.astype(obs.x.dtype) + estimator_lib.disturbance(
            self.estimator, est_state
        )
        p_model = p
        if self.oracle:
            p_model = self._oracle_input(obs.truth, p, obs.x.dtype)
            # Its aware reference and its record: the plant's residual at the observed state.
            p = self.mpc.dynamics.residual(obs.x, last_u, p_model)
        if self.staged:  # the delay is bridged with the estimate of now
            p_model = mpc_lib.HorizonInput(
                offsets=p, thrust_gain=estimator_lib.thrust_gain(self.estimator, est_state)
            )
        x = obs.x if self.delay == 0 else self._predict(obs.x, state.pipe, p_model)
        horizon = state.horizon
        gain = None
        if self.staged:
            horizon = self._along_horizon(state, est_state, x, self._shift, reference, p_model)
            p_model, p, gain = horizon, horizon.offsets[0], horizon.thrust_gain
        if self.reference == "aware":
            if self.staged:  # one disturbance per reference point (the last one held)
                reference = disturbance_aware(
                    reference,
                    jnp.concatenate([horizon.offsets, horizon.offsets[-1:]]),
                    jnp.concatenate([gain, gain[-1:]]),
                )
            else:
                reference = disturbance_aware(reference, p)
        return _Solve(
            x=x, x_ref=reference.states, u_ref=reference.inputs[:-1], p_model=p_model,
            disturbance=p, estimator=est_state, horizon=horizon,
        )  # fmt: skip

    @property
    def _shift(self) -> float:
        """MPC steps between two solves (the warm start's shift)."""
        return self.solve_every * self.control_dt / self.mpc.dt

    def _finish(self, state: MPCControllerState, obs: Observation, prep: _Solve, u, mpc_state):
        """Everything of a step after the solve: the onboard solve rate, the new state."""
        age = jnp.zeros((), jnp.int32)
        if self.solve_every > 1:
            # Re-solve every ``solve_every`` periods (and at the first step); in between,
            # play the last solution out and keep its warm start.
            solve = (~state.started) | (state.age + 1 >= self.solve_every)
            age = jnp.where(solve, 0, state.age + 1)
            played = state.mpc.inputs[jnp.minimum(age, self.mpc.horizon - 1)]
            u = jnp.where(solve, u, played)
            mpc_state = jax.tree.map(
                lambda new, old: jnp.where(solve, new, old), mpc_state, state.mpc
            )
        new = MPCControllerState(
            mpc=mpc_state,
            estimator=prep.estimator,
            last_x=obs.x,
            started=jnp.ones((), bool),
            pipe=jnp.concatenate([state.pipe[1:], u[None]]),
            age=age,
            horizon=prep.horizon,
        )
        info = ControlInfo(
            disturbance=prep.disturbance, fallback=mpc_state.fallbacks - state.mpc.fallbacks
        )
        return u, new, info

    def step(self, state: MPCControllerState, obs: Observation, reference: Reference):
        prep = self._prepare(state, obs, reference)
        u, mpc_state = mpc_lib.update(
            self.mpc, state.mpc, prep.x, prep.x_ref, prep.u_ref, prep.p_model, steps=self._shift
        )
        return self._finish(state, obs, prep, u, mpc_state)

    def step_batch(self, states: MPCControllerState, obs: Observation, references: Reference):
        """``jax.vmap(step)`` over a batch-major batch, with the solve laid out batch-minor
        (``mpc.update_batch``) from ``batch_minor_from`` episodes on."""
        if states.started.shape[0] < self.batch_minor_from:
            return jax.vmap(self.step)(states, obs, references)
        prep = jax.vmap(self._prepare)(states, obs, references)
        u, mpc_state = mpc_lib.update_batch(
            self.mpc, states.mpc, prep.x, prep.x_ref, prep.u_ref, prep.p_model, steps=self._shift
        )
        return jax.vmap(self._finish)(states, obs, prep, u, mpc_state)

    def cost_weights(self) -> mpc_lib.Weights:
        return self.mpc.weights


# --- the step's hooks -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TrueObservation:
    """The paper's setting: the controller reads the plant's true state, and the observer
    the true mean acceleration of the step just flown."""

    def init(self, x0: jax.Array, key: jax.Array):
        return ()

    def __call__(self, carry, ps: plant_lib.PlantState, last: plant_lib.StepOutput, key):
        return Observation(x=plant_lib.state_of(ps), accel=last.accel), carry


@dataclasses.dataclass(frozen=True)
class DirectActuation:
    """Commands reach the plant in the step they are computed."""

    def init(self, u0: jax.Array):
        return ()

    def __call__(self, carry, u: jax.Array):
        return u, carry


@dataclasses.dataclass(frozen=True)
class Hooks:
    """The three extension points of the step (static: they are part of the graph).

    * ``observation.init(x0, key) -> carry`` and ``observation(carry, plant_state,
      last_output, key) -> (Observation, carry)``: where the controller's view is formed
      (sensors, a state estimator, measurement latency);
    * ``actuation.init(u0) -> carry`` and ``actuation(carry, u) -> (u_plant, carry)``: where
      commands travel to the plant (an actuation delay);
    * ``sample(plant.Substep) -> pytree`` or ``None``: what the plant reports per physics
      substep (what an IMU samples), handed to the next observation in
      ``last_output.samples``.
    """

    observation: Any = TrueObservation()
    actuation: Any = DirectActuation()
    sample: Any = None


# --- one episode ------------------------------------------------------------------------------


@struct.dataclass
class FlightResult:
    """Episodes: what flew, what was asked, and how far apart they were (a batch adds a
    leading axis to every field)."""

    times: jax.Array  # (N,) s since t0, at the start of each control step
    positions: jax.Array  # (N, 3) m, true position at the start of each step
    references: jax.Array  # (N, 3) m
    states: jax.Array  # (N, 10) true state at the start of each step
    inputs: jax.Array  # (N, 4) u = [T, w] as the plant received it
    accel: jax.Array  # (N, 3) m/s^2, true mean acceleration of each step (the label)
    wind: jax.Array  # (N, 3) m/s
    rmse: jax.Array  # () m, position RMSE over the episode
    max_error: jax.Array  # () m, largest position error
    cost: jax.Array  # () sum of e'Qe + du'R du over the episode, the flying MPC's Q and R
    fallbacks: jax.Array  # () int, control steps whose MPC solve was non-finite and replaced
    # (N, 3) m/s^2: the acceleration the MPC added to f_nom, correction + Λ f_w (0 for nom)
    disturbance: jax.Array
    # What the controller was told (the true values under ``ideal`` sensing):
    observed_states: jax.Array  # (N, 10) the state estimate at the start of each step
    observed_accel: jax.Array  # (N, 3) m/s^2, the acceleration estimate of the step before


@struct.dataclass
class _Record:
    """One step of one episode, as recorded."""

    x: jax.Array  # (10,)
    x_ref: jax.Array  # (10,)
    u_ref: jax.Array  # (4,)
    u: jax.Array  # (4,) as applied
    accel: jax.Array  # (3,)
    wind: jax.Array  # (3,)
    disturbance: jax.Array  # (3,)
    fallback: jax.Array  # ()
    x_obs: jax.Array  # (10,)
    accel_obs: jax.Array  # (3,)


@struct.dataclass
class LoopState:
    """The carry of the episode scan; every leaf has a leading batch axis ``(B, ...)``."""

    plant: plant_lib.PlantState
    last: plant_lib.StepOutput  # the step just flown (zeros before the first)
    controller: Any
    observation: Any
    actuation: Any


def _stride(preview_dt: float, dt: float) -> int | None:
    """Control periods between preview points when it is a whole number, else ``None``."""
    ratio = preview_dt / dt
    stride = int(round(ratio))
    return stride if stride >= 1 and abs(ratio - stride) <= 1e-9 else None


def reference_table(trajectory, t0, *, horizon: int, stride: int, dt: float, steps: int):
    """The ``Reference`` on the episode's grid (``steps + stride H`` points), evaluated once
    before the scan: flatness needs the trajectory's third derivative, and evaluating
    ``H + 1`` points at every step cost about a tenth of a batched Nom-MPC step."""
    return reference_points(trajectory, t0 + dt * jnp.arange(steps + stride * horizon))


def reference_at(trajectory, t0, table, k, *, horizon: int, stride, dt, preview_dt):
    """The ``Reference`` of control step ``k``: a slice of ``table`` when the preview step is
    a whole number of control periods (``stride``), else evaluated at its own times."""
    if stride is None:
        return reference_points(trajectory, t0 + k * dt + preview_dt * jnp.arange(horizon + 1))
    span = stride * horizon + 1
    return jax.tree.map(lambda a: jax.lax.dynamic_slice_in_dim(a, k, span)[::stride], table)


def reference_schedule(trajectory, mpc: mpc_lib.MPC, t0, dt: float, steps: int):
    """``at(k) -> (x_ref (H + 1, 10), u_ref (H, 4))``: the MPC's horizon reference at control
    step ``k`` of one episode, as the loop computes it (a table slice when ``mpc.dt`` is a
    whole number of control periods ``dt``, else evaluated per step)."""
    stride = _stride(mpc.dt, dt)
    kw = dict(horizon=mpc.horizon, stride=stride, dt=dt)
    table = None
    if stride is not None:
        table = reference_table(trajectory, t0, steps=steps, **kw)

    def at(k):
        ref = reference_at(trajectory, t0, table, k, preview_dt=mpc.dt, **kw)
        return ref.states, ref.inputs[:-1]

    return at


def horizon_reference(trajectory, mpc: mpc_lib.MPC, t):
    """Reference states ``(H + 1, 10)`` and inputs ``(H, 4)`` over the horizon from ``t``."""
    times = t + mpc.dt * jnp.arange(mpc.horizon + 1)
    x_ref, u_ref = jax.vmap(trajectory.reference)(times)
    return x_ref, u_ref[:-1]


def _zero_output(plant, ps, wind, hooks: Hooks, dtype) -> plant_lib.StepOutput:
    """A ``StepOutput`` of zeros shaped like the plant's (the 'last step' before the first).
    Built field by field: tracing a whole plant step for its shape (``eval_shape``) cost
    about 2 s of every MJX episode's first trace; only the sample hook's output is traced."""
    samples = None
    if hooks.sample is not None:
        substeps = 1 if plant.backend == "nominal" else plant.params.substeps
        sub = plant_lib.Substep(
            qpos=ps.qpos, qvel=ps.qvel, accel=jnp.zeros(3, ps.qvel.dtype),
            dt=jnp.asarray(plant.params.physics_dt, ps.qvel.dtype),
        )  # fmt: skip
        shape = jax.eval_shape(hooks.sample, sub)
        samples = jax.tree.map(lambda s: jnp.zeros((substeps, *s.shape), s.dtype), shape)
    vel_dtype = ps.qvel.dtype
    return plant_lib.StepOutput(
        x=plant_lib.state_of(ps),
        accel=jnp.zeros(3, vel_dtype),
        wind=jnp.zeros(3, vel_dtype),
        rotor=ps.rotor,
        samples=samples,
    )


def episode(
    plant: plant_lib.Plant, controller, scenarios: Scenario, *, steps: int, hooks: Hooks = Hooks()
) -> FlightResult:
    """Fly a batch of ``scenarios`` (leading axis ``B``) for ``steps`` control steps with
    ``controller``: one ``lax.scan`` over time of a step mapped over the batch. Pure (jit,
    grad and shard it from outside); the result has a leading batch axis."""
    dt = plant.params.control_dt
    horizon = controller.horizon
    stride = _stride(controller.preview_dt, dt)
    ref_kw = dict(horizon=horizon, stride=stride, dt=dt)
    batch = jax.tree.leaves(scenarios.t0)[0].shape[0]
    # A controller whose commands land ``lead`` seconds late previews the reference from
    # then on; the record still compares the vehicle with the reference of its own instant.
    lead = float(getattr(controller, "lead", 0.0))
    privileged = bool(getattr(controller, "privileged", False))

    def table_of(sc: Scenario):
        if stride is None:
            return None
        return reference_table(sc.trajectory, sc.t0 + lead, steps=steps, **ref_kw)

    def reference(sc, table, k):
        return reference_at(
            sc.trajectory, sc.t0 + lead, table, k, preview_dt=controller.preview_dt, **ref_kw
        )

    def now_reference(sc, k):
        x_ref, u_ref = sc.trajectory.reference(sc.t0 + k * dt)
        return x_ref, u_ref

    def init_one(sc: Scenario, table) -> LoopState:
        x0 = start_state(sc)
        ps = plant_lib.init(plant, x0, sc.wind)
        ref0 = reference(sc, table, 0)
        k_obs, _ = jax.random.split(sc.key)
        return LoopState(
            plant=ps,
            last=_zero_output(plant, ps, sc.wind, hooks, x0.dtype),
            controller=controller.init(x0, ref0),
            observation=hooks.observation.init(x0, k_obs),
            actuation=hooks.actuation.init(ref0.inputs[0]),
        )

    def sense(ls: LoopState, sc: Scenario, table, k):
        key = jax.random.fold_in(sc.key, k)
        obs, obs_carry = hooks.observation(ls.observation, ls.plant, ls.last, key)
        if privileged:
            wind_now = wind_lib.velocity(sc.wind, ls.plant.wind, ls.plant.time)
            obs = obs.replace(
                truth=Truth(wind=wind_now, mass_scale=sc.mass_scale, drag_scale=sc.drag_scale)
            )
        return obs, obs_carry, reference(sc, table, k)

    def actuate(ls: LoopState, sc: Scenario, ref: Reference, u, ctrl, info, obs_carry, obs, k):
        u_plant, act = hooks.actuation(ls.actuation, u)
        ps, out = plant_lib.step(
            plant, ls.plant, u_plant, sc.wind, sc.mass_scale, sc.drag_scale, sample=hooks.sample
        )
        x_ref, u_ref = (ref.states[0], ref.inputs[0]) if lead == 0 else now_reference(sc, k)
        record = _Record(
            x=plant_lib.state_of(ls.plant),
            x_ref=x_ref,
            u_ref=u_ref,
            u=u_plant if u_plant.ndim == 1 else jnp.mean(u_plant, axis=0),
            accel=out.accel,
            wind=out.wind,
            disturbance=info.disturbance,
            fallback=info.fallback,
            x_obs=obs.x,
            accel_obs=obs.accel,
        )
        new = LoopState(plant=ps, last=out, controller=ctrl, observation=obs_carry, actuation=act)
        return new, record

    # A controller may bring its own batched step (e.g. a solver laid out batch-minor);
    # otherwise its single-episode step is mapped over the batch.
    control = getattr(controller, "step_batch", None) or jax.vmap(controller.step)

    tables = jax.vmap(table_of)(scenarios)
    carry = jax.vmap(init_one)(scenarios, tables)

    def body(carry: LoopState, k):
        obs, obs_carry, ref = jax.vmap(sense, in_axes=(0, 0, 0, None))(carry, scenarios, tables, k)
        u, ctrl, info = control(carry.controller, obs, ref)
        return jax.vmap(actuate, in_axes=(0,) * 8 + (None,))(
            carry, scenarios, ref, u, ctrl, info, obs_carry, obs, k
        )

    _, records = jax.lax.scan(body, carry, jnp.arange(steps))
    records = jax.tree.map(lambda a: jnp.swapaxes(a, 0, 1), records)  # (B, N, ...)
    weights = controller.cost_weights()
    times = jnp.broadcast_to(dt * jnp.arange(steps), (batch, steps))
    return jax.vmap(lambda r, t: _result(r, t, weights))(records, times)


def _result(r: _Record, times, weights: mpc_lib.Weights) -> FlightResult:
    err = jnp.linalg.norm(r.x[:, nominal.POS] - r.x_ref[:, nominal.POS], axis=-1)
    cost = jnp.sum((r.x - r.x_ref) ** 2 * weights.q[None]) + jnp.sum(
        (r.u - r.u_ref) ** 2 * weights.r[None]
    )
    return FlightResult(
        times=times,
        positions=r.x[:, nominal.POS],
        references=r.x_ref[:, nominal.POS],
        states=r.x,
        inputs=r.u,
        accel=r.accel,
        wind=r.wind,
        rmse=jnp.sqrt(jnp.mean(err**2)),
        max_error=err.max(),
        cost=cost,
        fallbacks=jnp.sum(r.fallback),
        disturbance=r.disturbance,
        observed_states=r.x_obs,
        observed_accel=r.accel_obs,
    )


def _typed_episode(plant, controller, scenarios, *, steps, hooks, controller_type):
    # ``controller_type`` only keys the compiled graph: a flax subclass (say, one that adds a
    # ``step_batch``) flattens to a tree equal to its base class's, so without the type the
    # two would share one traced episode.
    del controller_type
    return episode(plant, controller, scenarios, steps=steps, hooks=hooks)


_episode_typed_jit = jax.jit(_typed_episode, static_argnames=("steps", "hooks", "controller_type"))


def _episode_jit(plant, controller, scenarios, *, steps: int, hooks: Hooks = Hooks()):
    """``episode`` jitted, one compiled graph per controller type, step count and hooks."""
    return _episode_typed_jit(
        plant, controller, scenarios, steps=steps, hooks=hooks, controller_type=type(controller)
    )


@functools.lru_cache(maxsize=32)
def _episode_fn(steps: int, hooks: Hooks, controller_type):
    """The episode with its static settings bound, as ``graphs.call`` exports it."""
    del controller_type  # a key only (see ``_typed_episode``)
    return jax.jit(functools.partial(episode, steps=steps, hooks=hooks))


# --- building controllers ---------------------------------------------------------------------


def default_mpc(plant: plant_lib.Plant | None = None, **overrides) -> mpc_lib.MPC:
    """The MPC of the closed loops: H = 20 at the control period (0.4 s ahead), one
    Gauss-Newton iteration per control step, the paper's weights, thrust bounded by the
    plant's thrust-to-weight and body rates by +-6 rad/s."""
    params = (plant or plant_lib.make("jax")).params
    options = dict(horizon=20, dt=params.control_dt, iterations=1, thrust_max=params.thrust_max)
    options.update(overrides)
    return mpc_lib.make(**options)


def flatness_controller(plant: plant_lib.Plant, gains: FeedbackGains | None = None) -> Flatness:
    """The flatness + PD baseline for ``plant`` (its thrust bound and control period)."""
    return Flatness(
        gains=FeedbackGains() if gains is None else gains,
        thrust_max=float(plant.params.thrust_max),
        preview_dt=plant.params.control_dt,
    )


def prediction_mpc(mpc: mpc_lib.MPC, est: estimator_lib.Estimator) -> mpc_lib.MPC:
    """``mpc`` with the prediction model ``est`` needs: ``mpc.HorizonDynamics`` for an
    estimator that hands over a disturbance per stage, else ``mpc`` as it is."""
    if est.staged and not mpc_lib.is_staged(mpc):
        return mpc.replace(dynamics=mpc_lib.HorizonDynamics(mpc.dt))
    return mpc


def mpc_controller(
    controller: str = "nom",
    plant: plant_lib.Plant | None = None,
    *,
    mpc: mpc_lib.MPC | None = None,
    estimator: estimator_lib.Estimator | None = None,
    correction=None,
    models_dir=None,
    reference: str = defaults.DEFAULT_REFERENCE,
    profile: str = defaults.DEFAULT_SENSING,
) -> MPCController:
    """The MPC controller named ``controller`` (or a model directory) on ``plant``
    (``profile``: the sensing profile whose model a learned name loads, see
    ``controllers.model_directory``):
    ``estimator`` overrides its default estimator (``controllers.make_estimator``),
    ``correction`` is a constant acceleration ``(3,)`` m/s^2 added to the prediction model,
    ``reference`` is ``"aware"`` or ``"paper"`` (see ``MPCController``)."""
    check_reference(reference)
    plant = plant or plant_lib.make("jax")
    est = (
        controllers.make_estimator(controller, models_dir=models_dir, profile=profile)
        if estimator is None
        else estimator
    )
    oracle = controller == "oracle"
    mpc = prediction_mpc(default_mpc(plant) if mpc is None else mpc, est)
    if oracle:
        mpc = mpc.replace(dynamics=OracleDynamics(mpc.dt, plant.params))
    return MPCController(
        mpc=mpc,
        estimator=est,
        correction=_check_correction(correction),
        control_dt=plant.params.control_dt,
        reference=reference,
        physics_dt=plant.params.physics_dt,
        oracle=oracle,
    )


def check_reference(reference: str) -> str:
    """``reference`` if it names a reference mode, else a ``ValueError`` naming them."""
    if reference not in defaults.REFERENCES:
        raise ValueError(
            f"unknown reference {reference!r}: choose one of {', '.join(defaults.REFERENCES)}"
        )
    return reference


def _check_correction(correction):
    if correction is None:
        return jnp.zeros(3, jnp.float32)
    try:
        arr = np.asarray(correction, dtype=float)
    except jax.errors.TracerArrayConversionError:
        return jnp.broadcast_to(correction, (3,))
    if arr.shape not in ((), (3,)) or not np.all(np.isfinite(arr)):
        raise ValueError(
            f"correction must be a finite acceleration of shape (3,) in m/s^2, got {arr!r}"
        )
    return jnp.broadcast_to(jnp.asarray(correction, jnp.float32), (3,))


# --- entry points -----------------------------------------------------------------------------


def as_trajectory(trajectory):
    """A trajectory object from itself, a name or ``"module:function"`` (``ValueError``
    naming the choices otherwise)."""
    if isinstance(trajectory, str):
        return trajectories_lib.resolve(trajectory)
    if not (hasattr(trajectory, "reference") and hasattr(trajectory, "duration")):
        raise ValueError(
            f"trajectory must come from pw.trajectories.get(name) or .custom(fn), or be a "
            f"name, got {type(trajectory).__name__}"
        )
    return trajectory


def as_wind(wind) -> wind_lib.Wind:
    """A wind from itself, ``None`` (still air) or a constant ``(vx, vy[, vz])`` in m/s."""
    if wind is None:
        return wind_lib.still()
    if isinstance(wind, wind_lib.Wind):
        return wind
    if isinstance(wind, (tuple, list, np.ndarray)) and len(wind) in (2, 3):
        return wind_lib.constant(*wind)
    raise ValueError(
        "wind must come from pw.wind.constant / sinusoid / dryden or be (vx, vy[, vz]) in m/s, "
        f"got {wind!r}"
    )


def episode_steps(duration: float, control_dt: float, seconds: float | None = None) -> int:
    """Number of control steps of an episode (``seconds`` overrides the trajectory length)."""
    length = duration if seconds is None else seconds
    if not np.isfinite(length) or length <= 0:
        raise ValueError(f"seconds must be a positive duration, got {seconds}")
    return max(1, int(round(length / control_dt)))


def _first(result: FlightResult) -> FlightResult:
    return pytrees.index(result, 0)


def run(
    plant, controller, scenarios, *, seconds=None, hooks: Hooks | None = None, sensing=None,
    devices=None,
):  # fmt: skip
    """Fly ``scenarios`` (a list of ``Scenario``) with ``controller`` in one jitted, batched
    episode, split over ``devices`` (default all) along a ``"batch"`` mesh (padded to a
    multiple of the device count by repeating the last scenario; the padding is dropped).
    The episode lasts the longest trajectory's duration, or ``seconds``. ``sensing`` (a
    profile name, ``sensing.Sensing`` or dict) sets the hooks and the controller's onboard
    settings (``sensing.hooks``, ``sensing.apply``); each scenario's seed draws its noise.
    ``hooks`` sets the hooks directly instead."""
    from piwan_jax import sensing as sensing_lib

    scenarios = list(scenarios)
    if not scenarios:
        raise ValueError("run needs at least one scenario")
    if sensing is not None:
        if hooks is not None:
            raise ValueError("give run either sensing= or hooks=, not both")
        profile = sensing_lib.resolve(sensing)
        hooks = sensing_lib.hooks(profile, plant.params)
        controller = sensing_lib.apply(controller, profile, plant.params)
    hooks = Hooks() if hooks is None else hooks
    duration = max(float(s.trajectory.duration) for s in scenarios)
    steps = episode_steps(duration, plant.params.control_dt, seconds)
    n = len(scenarios)
    mesh = sharding.batch_mesh(devices)
    pad = sharding.padded(n, mesh) - n
    batch = sharding.shard_leading(stack_scenarios(scenarios + scenarios[-1:] * pad), mesh)
    plant, controller = sharding.replicate((plant, controller), mesh)
    if graphs.directory() is not None and mesh.size == 1:
        # A stored graph skips tracing on a second run (the piwan command enables it).
        fn = _episode_fn(steps, hooks, type(controller))
        static = (steps, hooks, type(controller).__qualname__)
        result = graphs.call("episode", fn, (plant, controller, batch), static=static)
    else:
        result = _episode_jit(plant, controller, batch, steps=steps, hooks=hooks)
    return jax.tree.map(lambda a: a[:n], result) if pad else result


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
    sc = scenario(trajectory, wind, mass_scale=mass_scale, drag_scale=drag_scale)
    ctrl = flatness_controller(plant, gains)
    return _first(run(plant, ctrl, [sc], seconds=seconds, devices=jax.devices()[:1]))


def track(
    controller: str,
    trajectory,
    wind: wind_lib.Wind | None = None,
    *,
    plant: plant_lib.Plant | None = None,
    mpc: mpc_lib.MPC | None = None,
    mass_scale=1.0,
    drag_scale=1.0,
    seconds: float | None = None,
    correction=None,
    estimator: estimator_lib.Estimator | None = None,
    models_dir=None,
    t0=0.0,
    x0_offset=None,
    reference: str = defaults.DEFAULT_REFERENCE,
    sensing=defaults.DEFAULT_SENSING,
    sensing_seed: int = 0,
) -> FlightResult:
    """Fly ``trajectory`` in ``wind`` with ``controller`` on the plant (MJX by default).

    One jitted ``lax.scan`` over the episode; a second call with other winds, trajectories of
    the same kind or scales reuses the compiled graph. ``correction`` is a constant
    acceleration ``(3,)`` m/s^2 added to the MPC's nominal model (zero by default), e.g. to
    study how a disturbance term changes the loop, or to differentiate through it.
    ``estimator`` overrides the controller's default estimator (``make_estimator``), e.g. to
    change ``N_T`` or ``Λ``; ``models_dir`` where named variants are loaded from
    (``controllers.checkpoint_root``). ``t0`` and ``x0_offset`` start the episode later on
    the trajectory and off its reference (see ``Scenario``). ``reference``: ``"aware"``
    (default) or ``"paper"`` (see ``MPCController``). ``sensing``: a profile name
    (``sensing.PROFILE_NAMES``), a ``sensing.Sensing`` or a dict of its parameters;
    ``sensing_seed`` draws its noise.
    """
    from piwan_jax import sensing as sensing_lib

    controllers.check(controller)
    profile = sensing_lib.resolve(sensing)
    plant = plant or plant_lib.make()
    ctrl = mpc_controller(
        controller, plant, mpc=mpc, estimator=estimator, correction=correction,
        models_dir=models_dir, reference=reference, profile=profile.profile,
    )  # fmt: skip
    sc = scenario(
        trajectory, wind, mass_scale=mass_scale, drag_scale=drag_scale, t0=t0,
        x0_offset=x0_offset, seed=check_seed(sensing_seed),
    )  # fmt: skip
    return _first(
        run(plant, ctrl, [sc], seconds=seconds, sensing=profile, devices=jax.devices()[:1])
    )


def check_seed(seed) -> int:
    """``seed`` as an int if it is a whole number >= 0 (a sensing seed), else ``ValueError``."""
    if isinstance(seed, bool) or int(seed) != seed or seed < 0:
        raise ValueError(f"sensing seed must be a non-negative whole number, got {seed!r}")
    return int(seed)


def track_many(
    controller: str,
    trajectories,
    winds,
    *,
    plant: plant_lib.Plant | None = None,
    mpc: mpc_lib.MPC | None = None,
    mass_scales=None,
    drag_scales=None,
    seconds: float | None = None,
    estimator: estimator_lib.Estimator | None = None,
    devices=None,
    models_dir=None,
    reference: str = defaults.DEFAULT_REFERENCE,
    sensing=defaults.DEFAULT_SENSING,
    sensing_seeds=None,
) -> FlightResult:
    """``track`` over a batch in one graph: the ``i``-th episode flies ``trajectories[i]`` in
    ``winds[i]`` with ``mass_scales[i]``, ``drag_scales[i]`` and ``sensing_seeds[i]`` (lists
    of equal length; scales default to 1, seeds to 0). Every field of the result gains a
    leading batch axis; the batch is split over ``devices`` (default all, see ``run``)."""
    from piwan_jax import sensing as sensing_lib

    controllers.check(controller)
    profile = sensing_lib.resolve(sensing)
    trajectories, winds = list(trajectories), list(winds)
    n = len(trajectories)
    if n == 0 or len(winds) != n:
        raise ValueError(
            f"track_many needs equally many trajectories and winds (>= 1), got {n} and {len(winds)}"
        )
    mass_scales = np.ones(n) if mass_scales is None else np.asarray(mass_scales, dtype=float)
    drag_scales = np.ones(n) if drag_scales is None else np.asarray(drag_scales, dtype=float)
    for name, values in (("mass_scales", mass_scales), ("drag_scales", drag_scales)):
        if values.shape != (n,):
            raise ValueError(f"{name} must have one value per episode ({n}), got {values.shape}")
    seeds = [0] * n if sensing_seeds is None else [check_seed(s) for s in sensing_seeds]
    if len(seeds) != n:
        raise ValueError(f"sensing_seeds must have one seed per episode ({n}), got {len(seeds)}")
    scenarios = [
        scenario(t, w, mass_scale=m, drag_scale=d, seed=s)
        for t, w, m, d, s in zip(trajectories, winds, mass_scales, drag_scales, seeds, strict=True)
    ]
    plant = plant or plant_lib.make()
    ctrl = mpc_controller(
        controller, plant, mpc=mpc, estimator=estimator, models_dir=models_dir,
        reference=reference, profile=profile.profile,
    )  # fmt: skip
    return run(plant, ctrl, scenarios, seconds=seconds, sensing=profile, devices=devices)
