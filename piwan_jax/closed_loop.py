"""Closed loops: a controller, the plant and the wind in one ``lax.scan`` per episode.

* ``track`` flies a controller of the paper (``"nom"``: Nom-MPC, the shooting MPC of
  ``piwan_jax.mpc`` on the nominal model) on the plant: per control step the MPC solves on the
  reference over its horizon, the plant integrates its physics substeps in the wind, all in one
  ``lax.scan``; ``jax.vmap`` of the jitted episode sweeps winds, trajectories and scales.
* ``fly`` is the baseline every controller is measured against: the trajectory's
  differential-flatness feed-forward plus a simple geometric position feedback.
* ``track_model`` closes the MPC loop around a model instead of the plant (no mismatch), which
  is how the MPC is compared with CasADi and acados on the same problem.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from piwan_jax import checkpoint, nominal, sharding
from piwan_jax import estimator as estimator_lib
from piwan_jax import mpc as mpc_lib
from piwan_jax import plant as plant_lib
from piwan_jax import trajectories as trajectories_lib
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
    cost: jax.Array  # () closed-loop MPC cost: sum of e'Qe + du'R du over the episode
    fallbacks: jax.Array  # () int, control steps whose MPC solve was non-finite and replaced
    disturbance: jax.Array  # (N, 3) m/s^2, the correction Λ f_w the MPC used (0 for nom)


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
        return ps, (t, x, x_ref, u_ref, u, out.accel, out.wind)

    _, (times, states, x_ref, u_ref, inputs, accel, winds) = jax.lax.scan(
        body, ps, jnp.arange(steps)
    )
    return _result(times, states, x_ref, u_ref, inputs, accel, winds, jnp.zeros((), jnp.int32))


def _result(times, states, x_ref, u_ref, inputs, accel, winds, fallbacks) -> FlightResult:
    err = jnp.linalg.norm(states[:, nominal.POS] - x_ref[:, nominal.POS], axis=-1)
    w = mpc_lib.Weights.paper()
    cost = jnp.sum((states - x_ref) ** 2 * w.q[None]) + jnp.sum((inputs - u_ref) ** 2 * w.r[None])
    return FlightResult(
        times=times,
        positions=states[:, nominal.POS],
        references=x_ref[:, nominal.POS],
        states=states,
        inputs=inputs,
        accel=accel,
        wind=winds,
        rmse=jnp.sqrt(jnp.mean(err**2)),
        max_error=err.max(),
        cost=cost,
        fallbacks=fallbacks,
        disturbance=jnp.zeros_like(accel),
    )


_fly_jit = jax.jit(_fly, static_argnames=("steps",))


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
    trajectory, wind = as_trajectory(trajectory), as_wind(wind)
    for name, value in (("mass_scale", mass_scale), ("drag_scale", drag_scale)):
        plant_lib.check_scale(name, value)
    steps = episode_steps(trajectory.duration, plant.params.control_dt, seconds)
    trajectory = trajectories_lib.anonymous(trajectory)
    return _fly_jit(plant, trajectory, wind, mass_scale, drag_scale, gains, steps)


CONTROLLERS = ("nom", "tcn", "pi-mlp", "pi-tcn", "pi-wan", "dob")
LEARNED = ("tcn", "pi-mlp", "pi-tcn", "pi-wan")
# Estimator defaults (N_T, Λ, refresh period), chosen on the training trajectories only.
DEFAULT_N_T = 10
DEFAULT_GAIN = 1.0
DEFAULT_EVERY = 1


def checkpoint_root() -> Path:
    """Where named controllers are loaded from: ``$PIWAN_CHECKPOINTS``, else the repository's
    ``checkpoints/`` (the shipped models), else ``./checkpoints``."""
    env = os.environ.get("PIWAN_CHECKPOINTS")
    if env:
        return Path(env)
    shipped = Path(__file__).resolve().parents[1] / "checkpoints"
    return shipped if shipped.is_dir() else Path.cwd() / "checkpoints"


@contextlib.contextmanager
def checkpoints_at(path):
    """Resolve named controllers to the models under ``path`` while the block runs."""
    old = os.environ.get("PIWAN_CHECKPOINTS")
    os.environ["PIWAN_CHECKPOINTS"] = str(path)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("PIWAN_CHECKPOINTS", None)
        else:
            os.environ["PIWAN_CHECKPOINTS"] = old


def make_estimator(
    controller: str,
    *,
    seed: int = 0,
    gain=DEFAULT_GAIN,
    n_t: int = DEFAULT_N_T,
    every: int = DEFAULT_EVERY,
    model: checkpoint.TrainedModel | None = None,
) -> estimator_lib.Estimator:
    """The estimator of a controller: ``nom`` none, ``dob`` the observer, a variant name its
    model from ``checkpoint_root()``, or any model directory (``model`` reuses one already
    loaded with ``load_controller_model``)."""
    if controller == "nom":
        return estimator_lib.make("none", n_t=n_t, every=every)
    if controller == "dob":
        return estimator_lib.make("dob", gain=gain, n_t=n_t, every=every)
    model = load_controller_model(controller) if model is None else model
    return estimator_lib.make("model", model=model, seed=seed, gain=gain, n_t=n_t, every=every)


def load_controller_model(controller: str) -> checkpoint.TrainedModel:
    """The trained model behind a learned controller name or a model directory."""
    check_controller(controller)
    directory = checkpoint_root() / controller if controller in LEARNED else Path(controller)
    return checkpoint.load_model(directory)


def default_mpc(plant: plant_lib.Plant | None = None, **overrides) -> mpc_lib.MPC:
    """The MPC of the closed loops: H = 20 at the control period (0.4 s ahead), one
    Gauss-Newton iteration per control step, the paper's weights, thrust bounded by the
    plant's thrust-to-weight and body rates by +-6 rad/s."""
    params = (plant or plant_lib.make("jax")).params
    options = dict(horizon=20, dt=params.control_dt, iterations=1, thrust_max=params.thrust_max)
    options.update(overrides)
    return mpc_lib.make(**options)


def horizon_reference(trajectory, mpc: mpc_lib.MPC, t):
    """Reference states ``(H + 1, 10)`` and inputs ``(H, 4)`` over the horizon from ``t``."""
    times = t + mpc.dt * jnp.arange(mpc.horizon + 1)
    x_ref, u_ref = jax.vmap(trajectory.reference)(times)
    return x_ref, u_ref[:-1]


def reference_schedule(trajectory, mpc: mpc_lib.MPC, t0, dt: float, steps: int):
    """``at(k) -> (x_ref (H + 1, 10), u_ref (H, 4))``, the horizon reference of control step
    ``k`` (time ``t0 + k dt``).

    When the MPC step is a whole number of control periods (the default: equal), the
    reference is evaluated once on the episode's grid before the scan and each step slices
    it: flatness needs the trajectory's third derivative, and evaluating ``H + 1`` points at
    every step cost about a tenth of a batched Nom-MPC step. Otherwise each step evaluates
    its own horizon (``horizon_reference``)."""
    ratio = mpc.dt / dt
    stride = int(round(ratio))
    if stride < 1 or abs(ratio - stride) > 1e-9:
        return lambda k: horizon_reference(trajectory, mpc, t0 + k * dt)
    span = stride * mpc.horizon + 1
    times = t0 + dt * jnp.arange(steps - 1 + span)
    table_x, table_u = jax.vmap(trajectory.reference)(times)  # (steps - 1 + span, 10), (.., 4)

    def at(k):
        x_ref = jax.lax.dynamic_slice_in_dim(table_x, k, span)[::stride]
        u_ref = jax.lax.dynamic_slice_in_dim(table_u, k, span)[::stride]
        return x_ref, u_ref[:-1]

    return at


@struct.dataclass
class _TrackCarry:
    """What one control step hands to the next."""

    plant: plant_lib.PlantState
    mpc: mpc_lib.MPCState
    estimator: estimator_lib.EstimatorState


def _track(plant, mpc, est, trajectory, wind, mass_scale, drag_scale, correction, steps, t0=0.0):
    """One episode: MPC on ``f_nom + correction + Λ f_w``, the plant, the estimator; it
    starts on the reference at time ``t0`` (traced; mid-trajectory windows are how
    ``piwan_jax.tuning`` truncates its gradients)."""
    dt = plant.params.control_dt
    x0, _ = trajectory.reference(t0)
    reference = reference_schedule(trajectory, mpc, t0, dt, steps)
    x_ref0, u_ref0 = reference(0)
    correction = jnp.broadcast_to(jnp.asarray(correction, x0.dtype), (3,))
    est_state = estimator_lib.init(est, x0, u_ref0[0])
    carry = _TrackCarry(
        plant=plant_lib.init(plant, x0, wind),
        mpc=mpc_lib.init(mpc, x0, u_ref0, correction),
        estimator=est_state,
    )
    mpc_steps = dt / mpc.dt  # MPC steps per control step, for the warm start's shift

    def body(carry: _TrackCarry, k):
        t = t0 + k * dt
        x = plant_lib.state_of(carry.plant)
        x_ref, u_ref = reference(k)
        p = correction + estimator_lib.disturbance(est, carry.estimator)
        u, mpc_state = mpc_lib.update(mpc, carry.mpc, x, x_ref, u_ref, p, steps=mpc_steps)
        ps, out = plant_lib.step(plant, carry.plant, u, wind, mass_scale, drag_scale)
        est_state = estimator_lib.observe(est, carry.estimator, x, u, out.accel)
        record = (t, x, x_ref[0], u_ref[0], u, out.accel, out.wind, p)
        return _TrackCarry(plant=ps, mpc=mpc_state, estimator=est_state), record

    carry, (times, states, x_ref, u_ref, inputs, accel, winds, p) = jax.lax.scan(
        body, carry, jnp.arange(steps)
    )
    result = _result(times, states, x_ref, u_ref, inputs, accel, winds, carry.mpc.fallbacks)
    return result.replace(disturbance=p)


_track_jit = jax.jit(_track, static_argnames=("steps",))


def check_controller(controller: str) -> str:
    if controller not in CONTROLLERS and not Path(controller).is_dir():
        raise ValueError(
            f"unknown controller {controller!r}: choose one of {', '.join(CONTROLLERS)} or "
            "give a model directory written by `piwan train`"
        )
    return controller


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
) -> FlightResult:
    """Fly ``trajectory`` in ``wind`` with ``controller`` on the plant (MJX by default).

    One jitted ``lax.scan`` over the episode; a second call with other winds, trajectories of
    the same kind or scales reuses the compiled graph. ``correction`` is a constant
    acceleration ``(3,)`` m/s^2 added to the MPC's nominal model (zero by default), e.g. to
    study how a disturbance term changes the loop, or to differentiate through it.
    ``estimator`` overrides the controller's default estimator (``make_estimator``), e.g. to
    change ``N_T`` or ``Λ``.
    """
    est = make_estimator(controller) if estimator is None else estimator
    plant = plant or plant_lib.make()
    mpc = default_mpc(plant) if mpc is None else mpc
    trajectory, wind = as_trajectory(trajectory), as_wind(wind)
    for name, value in (("mass_scale", mass_scale), ("drag_scale", drag_scale)):
        plant_lib.check_scale(name, value)
    correction = _check_correction(correction)
    steps = episode_steps(trajectory.duration, plant.params.control_dt, seconds)
    trajectory = trajectories_lib.anonymous(trajectory)
    return _track_jit(plant, mpc, est, trajectory, wind, mass_scale, drag_scale, correction, steps)


def _check_correction(correction):
    if correction is None:
        return jnp.zeros(3)
    try:
        arr = np.asarray(correction, dtype=float)
    except jax.errors.TracerArrayConversionError:
        return correction
    if arr.shape not in ((), (3,)) or not np.all(np.isfinite(arr)):
        raise ValueError(
            f"correction must be a finite acceleration of shape (3,) in m/s^2, got {arr!r}"
        )
    return jnp.broadcast_to(jnp.asarray(correction), (3,))


def _track_many(plant, mpc, est, trajectories, winds, mass_scales, drag_scales, steps):
    def one(trajectory, wind, mass_scale, drag_scale):
        zero = jnp.zeros(3)
        return _track(plant, mpc, est, trajectory, wind, mass_scale, drag_scale, zero, steps)

    return jax.vmap(one)(trajectories, winds, mass_scales, drag_scales)


_track_many_jit = jax.jit(_track_many, static_argnames=("steps",))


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
) -> FlightResult:
    """``track`` over a batch in one vmapped graph: the ``i``-th episode flies
    ``trajectories[i]`` in ``winds[i]`` with ``mass_scales[i]`` and ``drag_scales[i]``
    (lists of equal length; scales default to 1). Every field of the result gains a leading
    batch axis.

    On several devices (``devices``, default all) the episodes are split across them along
    a ``"batch"`` mesh (padded to a multiple of the device count by repeating the last
    episode; the padding is dropped from the result)."""
    est = make_estimator(controller) if estimator is None else estimator
    trajectories = [as_trajectory(t) for t in trajectories]
    winds = [as_wind(w) for w in winds]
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
        for v in values:
            plant_lib.check_scale(name, v)
    plant = plant or plant_lib.make()
    mpc = default_mpc(plant) if mpc is None else mpc
    durations = {t.duration for t in trajectories}
    steps = episode_steps(max(durations), plant.params.control_dt, seconds)
    mesh = sharding.batch_mesh(devices)
    pad = sharding.padded(n, mesh) - n
    batch = sharding.shard_leading(
        (
            trajectories_lib.stack(trajectories + trajectories[-1:] * pad),
            wind_lib.stack(winds + winds[-1:] * pad),
            jnp.asarray(np.concatenate([mass_scales, np.repeat(mass_scales[-1:], pad)])),
            jnp.asarray(np.concatenate([drag_scales, np.repeat(drag_scales[-1:], pad)])),
        ),
        mesh,
    )
    result = _track_many_jit(plant, mpc, est, *batch, steps)
    return jax.tree.map(lambda a: a[:n], result) if pad else result


def _track_model(mpc, trajectory, x0, dt, steps):
    """Nom-MPC with the nominal model itself as the plant (no model mismatch)."""
    reference = reference_schedule(trajectory, mpc, 0.0, dt, steps)
    x_ref0, u_ref0 = reference(0)
    disturbance = jnp.zeros(3, x0.dtype)
    state = mpc_lib.init(mpc, x0, u_ref0, disturbance)

    def body(carry, k):
        x, state = carry
        t = k * dt
        x_ref, u_ref = reference(k)
        u, state = mpc_lib.update(mpc, state, x, x_ref, u_ref, disturbance, steps=dt / mpc.dt)
        return (nominal.step(x, u, dt), state), (t, x, x_ref[0], u_ref[0], u)

    (_, state), (times, states, x_ref, u_ref, inputs) = jax.lax.scan(
        body, (x0, state), jnp.arange(steps)
    )
    zeros = jnp.zeros_like(states[:, :3])
    return _result(times, states, x_ref, u_ref, inputs, zeros, zeros, state.fallbacks)


_track_model_jit = jax.jit(_track_model, static_argnames=("dt", "steps"))


def track_model(mpc: mpc_lib.MPC, trajectory, *, x0=None, dt: float = 0.02, seconds=None):
    """Nom-MPC closed around the nominal model (RK4 at ``dt``) from ``x0`` (the reference's
    start by default): the MPC benchmark's common problem with CasADi and acados."""
    x0 = trajectory.reference(0.0)[0] if x0 is None else plant_lib.check_state(x0)
    steps = episode_steps(trajectory.duration, dt, seconds)
    trajectory = trajectories_lib.anonymous(trajectory)
    return _track_model_jit(mpc, trajectory, x0, float(dt), steps)
