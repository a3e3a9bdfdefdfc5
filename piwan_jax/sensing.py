"""What the controller sees: sensors, a state estimator, latencies and onboard rates.

A **sensing profile** (``Sensing``, static and hashable) is a named set of parameters:

* motion capture (or GNSS/VIO outdoors): position and attitude samples at their own rate,
  white noise, a latency;
* an IMU sampled at the physics rate (500 Hz): accelerometer (specific force, body frame) and
  gyroscope, each with a white-noise density, a turn-on bias and a bias that wanders as a
  first-order Gauss-Markov process (PX4's simulated ADIS16448), plus broadband vibration on
  the accelerometer;
* the **state estimator** (``StateEstimate``, ``state_estimator_gains``; not to be confused
  with the *disturbance* estimators of ``piwan_jax.disturbance``): a fixed-gain
  (steady-state) Kalman filter per axis on ``[p, v, b_a]``
  driven by the IMU and corrected by the position samples, and a complementary filter on the
  attitude and gyro bias corrected by the attitude samples. It runs on a *delayed horizon*
  (the measurement latency behind) and is predicted forward to now through the buffered IMU
  samples, as PX4's EKF2 output predictor does. It hands the controller ``[p, q, v]`` and an
  acceleration estimate (specific force rotated to the world frame plus gravity, minus the
  estimated bias, low-pass filtered as an INDI loop does, averaged over the control step);
* an actuation delay (commands reach the plant late) and onboard rates: the MPC re-solved
  every ``mpc_every`` control periods and every disturbance estimator refreshed every
  ``estimator_period`` seconds. This module only *describes* them (``onboard`` returns a
  ``loop_types.Onboard``); each controller applies them to itself (``with_onboard``: the
  MPC predicts over the delay through the commands still in the pipe).

Profiles (``PROFILES``), every figure with its source:

* ``ideal``: the paper's simulation, the true state and the true mean acceleration, no delay.
  Bit-identical to the loop without this module.
* ``mocap``: a motion-capture lab, the paper's real setup.
  - Position sigma 1 mm per axis, attitude 0.3 degrees per axis, 100 Hz: Vicon-class dynamic
    errors are under 2 mm and about 0.3 degrees at 100-200 Hz (Merriaux et al., "A Study of
    Vicon System Positioning Performance", Sensors 17(7) 2017).
  - Latency 20 ms from the cameras to the controller: Qualisys measures 6-7 ms for the camera
    system alone; Crazyswarm reports 8-26 ms end to end (Preiss et al., ICRA 2017).
  - IMU: PX4's simulated ADIS16448 (PX4 sitl_gazebo ``gazebo_imu_plugin.h``, from RotorS):
    accelerometer 4.0e-3 m/s^2/sqrt(Hz), bias random walk 6.0e-3 m/s^3/sqrt(Hz), bias
    correlation time 300 s, turn-on bias sigma 0.196 m/s^2 (20 mg); gyroscope 3.39e-4
    rad/s/sqrt(Hz) (2 x 35 deg/h/sqrt(Hz)), bias random walk 3.88e-5 rad/s^2/sqrt(Hz)
    (2 x 4 deg/h/sqrt(h)... as the plugin writes it), correlation time 1000 s, turn-on bias
    0.5 deg/s.
  - Vibration: 1.0 m/s^2 rms per axis, white at the IMU rate (rotor harmonics at 100-300 Hz
    alias into broadband at 500 Hz). ArduPilot's vibration guide calls levels below 30 m/s^2
    acceptable for position hold; 1 m/s^2 is a well-isolated flight controller of a
    lab vehicle, and it dominates the ADIS white noise (4e-3 sqrt(250) = 0.06 m/s^2).
* ``onboard``: ``mocap`` plus the paper's onboard computer: MPC every 3 control periods
  (0.06 s, 16.7 Hz, the whole number of 20 ms periods nearest the paper's 15 Hz), every
  disturbance estimator refreshed at 5 Hz (0.2 s), a 10 ms serial link to the flight
  controller.
* ``outdoor``: GNSS-RTK / VIO-class pose: position sigma 2 cm per axis at 20 Hz (u-blox
  ZED-F9P datasheet: RTK 0.01 m + 1 ppm CEP, navigation rate up to 20 Hz), attitude 1 degree
  (VIO-class), 50 ms latency ("tens of milliseconds"); the same IMU.

The estimator's errors under ``mocap`` on the training trajectories in training winds (the
bounds ``tests/test_sensing.py`` holds it to; RMS over an episode, per axis): position
under 2 mm, velocity under 3 cm/s, the acceleration estimate of a control step under
0.5 m/s^2 (the vibration averaged over 10 samples is 0.32 m/s^2). Finite differences of the
mocap positions at 100 Hz would give sqrt(2) 1 mm / 10 ms = 0.14 m/s of velocity noise alone.

Rates and latencies in seconds become whole numbers of physics steps (rounded; ``describe``
says where a value was rounded). Everything here is pure JAX with a keyed PRNG: the noise of
one episode comes from its ``Scenario.key``, so sensing seeds ``vmap`` like winds.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from piwan_jax import defaults, nominal
from piwan_jax.loop_types import (
    DirectActuation,
    Hooks,
    Observation,
    Onboard,
    TrueObservation,
    delay_split,
)

PROFILE_NAMES = defaults.SENSING_PROFILES
DEFAULT_PROFILE = defaults.DEFAULT_SENSING


@dataclasses.dataclass(frozen=True)
class Sensing:
    """A sensing profile: static (part of the compiled graph), hashable, validated."""

    profile: str = "ideal"
    # Pose source (motion capture, or GNSS/VIO outdoors). rate 0: the true state (ideal).
    mocap_rate: float = 0.0  # Hz
    pos_sigma: float = 0.0  # m, white noise per axis
    att_sigma: float = 0.0  # rad, white rotation noise per axis
    mocap_latency: float = 0.0  # s, sample to estimator
    # IMU (sampled at the physics rate).
    accel_noise: float = 0.0  # m/s^2/sqrt(Hz), white-noise density
    accel_bias_rw: float = 0.0  # m/s^3/sqrt(Hz), bias random walk
    accel_bias_tau: float = 300.0  # s, bias correlation time
    accel_turn_on: float = 0.0  # m/s^2, turn-on bias sigma
    gyro_noise: float = 0.0  # rad/s/sqrt(Hz)
    gyro_bias_rw: float = 0.0  # rad/s^2/sqrt(Hz)
    gyro_bias_tau: float = 1000.0  # s
    gyro_turn_on: float = 0.0  # rad/s
    vibration: float = 0.0  # m/s^2 rms per axis, white at the IMU rate
    # Acceleration estimate: first-order low-pass at this cutoff (Hz) on the world-frame
    # acceleration from the IMU; 0 means no filter (the plain mean over the control step).
    accel_cutoff: float = 0.0
    # Commands and rates.
    actuation_delay: float = 0.0  # s, command to plant
    mpc_every: int = 1  # control periods between MPC solves
    estimator_period: float = 0.0  # s between disturbance-estimator refreshes (0: each step)

    @property
    def is_ideal(self) -> bool:
        """True when nothing differs from the paper's simulation: the true state, no delay,
        the MPC and the estimator at every control step."""
        return (
            self.mocap_rate == 0.0
            and self.actuation_delay == 0.0
            and self.mpc_every == 1
            and self.estimator_period == 0.0
        )

    def steps(self, physics_dt: float) -> dict:
        """Rates and latencies as whole numbers of physics steps."""
        return {
            "mocap_period": max(1, round(1.0 / (self.mocap_rate * physics_dt)))
            if self.mocap_rate > 0
            else 0,
            "mocap_latency": round(self.mocap_latency / physics_dt),
            "actuation_delay": round(self.actuation_delay / physics_dt),
        }

    def estimator_every(self, control_dt: float) -> int | None:
        """Control steps between estimator refreshes, ``None`` when the profile leaves it."""
        if self.estimator_period <= 0:
            return None
        return max(1, round(self.estimator_period / control_dt))


_MOCAP = dict(
    mocap_rate=100.0,
    pos_sigma=0.001,
    att_sigma=math.radians(0.3),
    mocap_latency=0.02,
    accel_noise=4.0e-3,
    accel_bias_rw=6.0e-3,
    accel_bias_tau=300.0,
    accel_turn_on=0.196,
    gyro_noise=2.0 * 35.0 / 3600.0 / 180.0 * math.pi,
    gyro_bias_rw=2.0 * 4.0 / 3600.0 / 180.0 * math.pi,
    gyro_bias_tau=1000.0,
    gyro_turn_on=math.radians(0.5),
    vibration=1.0,
    # Chosen on the training trajectories and winds only: `python experiments/tune_sensing.py`
    # (DOB-MPC, twin plant, 10 s, sensing seeds 0-1): mean RMSE 0.0504 m unfiltered, 0.0493
    # at 5 Hz, 0.0487 at 10 Hz (best), 0.0494 at 20 Hz, 0.0499 at 40 Hz.
    accel_cutoff=10.0,
)

PROFILES: dict[str, Sensing] = {
    "ideal": Sensing(profile="ideal"),
    "mocap": Sensing(profile="mocap", **_MOCAP),
    "onboard": Sensing(
        profile="onboard", **_MOCAP, actuation_delay=0.01, mpc_every=3, estimator_period=0.2
    ),
    "outdoor": Sensing(
        profile="outdoor",
        **{
            **_MOCAP,
            "mocap_rate": 20.0,
            "pos_sigma": 0.02,
            "att_sigma": math.radians(1.0),
            "mocap_latency": 0.05,
        },
    ),
}

_FIELDS = {f.name: f for f in dataclasses.fields(Sensing) if f.name != "profile"}
_LIMITS = {  # accepted ranges: generous, but no negative noise or a one-minute latency
    "mocap_rate": (0.0, 1000.0),
    "pos_sigma": (0.0, 1.0),
    "att_sigma": (0.0, 0.5),
    "mocap_latency": (0.0, 0.5),
    "accel_noise": (0.0, 1.0),
    "accel_bias_rw": (0.0, 1.0),
    "accel_bias_tau": (1.0, 1e6),
    "accel_turn_on": (0.0, 5.0),
    "gyro_noise": (0.0, 1.0),
    "gyro_bias_rw": (0.0, 1.0),
    "gyro_bias_tau": (1.0, 1e6),
    "gyro_turn_on": (0.0, 1.0),
    "vibration": (0.0, 20.0),
    "accel_cutoff": (0.0, 250.0),
    "actuation_delay": (0.0, 0.5),
    "mpc_every": (1, 50),
    "estimator_period": (0.0, 10.0),
}


def parse_overrides(text: str | None) -> dict:
    """``"k=v,k=v"`` as a dict of floats (``mpc_every`` an int); ``ValueError`` naming the
    keys otherwise."""
    if text is None or not str(text).strip():
        return {}
    out = {}
    for item in str(text).split(","):
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or key not in _FIELDS:
            raise ValueError(
                f"bad sensing override {item.strip()!r}: write K=V with K one of "
                f"{', '.join(_FIELDS)}"
            )
        try:
            out[key] = float(value)
        except ValueError:
            raise ValueError(f"sensing override {key} needs a number, got {value!r}") from None
    return out


def resolve(sensing: Any = DEFAULT_PROFILE, overrides: dict | str | None = None) -> Sensing:
    """A validated ``Sensing`` from a profile name or a ``Sensing``, with ``overrides``
    (a dict or ``"k=v,..."``) of single parameters applied."""
    if sensing is None:
        sensing = DEFAULT_PROFILE
    if isinstance(sensing, dict):  # {"profile": name, **parameters}, e.g. a JSON record
        sensing = dict(sensing)
        name = sensing.pop("profile", DEFAULT_PROFILE)
        extra = {k: v for k, v in sensing.items() if k in _FIELDS}
        extra.update(parse_overrides(overrides) if isinstance(overrides, str) else overrides or {})
        return resolve(name, extra)
    if isinstance(sensing, Sensing):
        base = sensing
    elif isinstance(sensing, str) and sensing in PROFILES:
        base = PROFILES[sensing]
    else:
        raise ValueError(
            f"unknown sensing profile {sensing!r}: choose one of {', '.join(PROFILE_NAMES)}"
        )
    if isinstance(overrides, str) or overrides is None:
        overrides = parse_overrides(overrides)
    values = {}
    for key, value in dict(overrides).items():
        if key not in _FIELDS:
            raise ValueError(f"unknown sensing parameter {key!r}: choose from {', '.join(_FIELDS)}")
        lo, hi = _LIMITS[key]
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"sensing parameter {key} needs a number, got {value!r}") from None
        if not (math.isfinite(v) and lo <= v <= hi):
            raise ValueError(f"sensing parameter {key} must be in [{lo}, {hi}], got {value!r}")
        if key == "mpc_every":
            if v != int(v):
                raise ValueError(f"sensing parameter mpc_every must be a whole number, got {value}")
            v = int(v)
        values[key] = v
    out = dataclasses.replace(base, **values) if values else base
    noisy = (out.pos_sigma, out.att_sigma, out.accel_noise, out.gyro_noise, out.vibration)
    if out.mocap_rate == 0.0 and any(v > 0 for v in noisy):
        raise ValueError(
            "sensor noise needs a pose source: set mocap_rate > 0 (Hz) or start from a profile "
            "that has one (mocap, onboard, outdoor)"
        )
    return out


def overrides_of(sensing: Sensing) -> str:
    """``"k=v,..."`` of the parameters where ``sensing`` differs from its named profile
    (``resolve(sensing.profile, overrides_of(sensing)) == sensing``)."""
    base = PROFILES[sensing.profile]
    return ",".join(
        f"{k}={getattr(sensing, k)!r}" for k in _FIELDS if getattr(sensing, k) != getattr(base, k)
    )


def describe(sensing: Sensing, physics_dt: float, control_dt: float) -> dict:
    """Every parameter of ``sensing``, its rates in physics steps, and a note for each value
    that was rounded to a whole number of steps (for JSON outputs)."""
    out = {"profile": sensing.profile}
    out.update({k: getattr(sensing, k) for k in _FIELDS})
    steps = sensing.steps(physics_dt)
    out["physics_steps"] = steps
    every = sensing.estimator_every(control_dt)
    out["estimator_every"] = every
    notes = []
    for key, seconds in (
        ("mocap_latency", sensing.mocap_latency),
        ("actuation_delay", sensing.actuation_delay),
    ):
        used = steps[key] * physics_dt
        if abs(used - seconds) > 1e-9:
            notes.append(f"{key} {seconds:g} s rounded to {steps[key]} physics steps ({used:g} s)")
    if sensing.mocap_rate > 0:
        used = 1.0 / (steps["mocap_period"] * physics_dt)
        if abs(used - sensing.mocap_rate) > 1e-6:
            notes.append(f"mocap_rate {sensing.mocap_rate:g} Hz rounded to {used:g} Hz")
    if every is not None and abs(every * control_dt - sensing.estimator_period) > 1e-9:
        notes.append(
            f"estimator_period {sensing.estimator_period:g} s rounded to {every} control steps"
        )
    out["rounding"] = notes
    return out


# --- the state estimator's gains -------------------------------------------------------------


def _steady_gain(f, q, h, r, period: int) -> np.ndarray:
    """Steady-state Kalman gain ``(n,)`` of ``x' = F x + w`` (``cov Q``) measured every
    ``period`` steps by ``y = h x + v`` (``var r``), by iterating the Riccati map."""
    n = f.shape[0]
    fm = np.linalg.matrix_power(f, period)
    qm = np.zeros((n, n))
    fi = np.eye(n)
    for _ in range(period):
        qm = qm + fi @ q @ fi.T
        fi = f @ fi
    p = np.eye(n)
    gain = np.zeros(n)
    for _ in range(20000):
        s = h @ p @ h + r
        gain_new = p @ h / s
        p_post = p - np.outer(gain_new, h @ p)
        p = fm @ p_post @ fm.T + qm
        if np.max(np.abs(gain_new - gain)) < 1e-12:
            break
        gain = gain_new
    return gain_new


@dataclasses.dataclass(frozen=True)
class StateEstimatorGains:
    """Fixed gains of the estimator (numpy, static)."""

    translation: tuple[float, float, float]  # K on [p, v, b_a] per axis at a position sample
    rotation: tuple[float, float]  # K on [angle, b_g] per axis at an attitude sample


@functools.lru_cache(maxsize=32)
def state_estimator_gains(sensing: Sensing, physics_dt: float) -> StateEstimatorGains:
    """The state estimator's steady-state gains for the profile's noise at its pose rate."""
    dt = physics_dt
    period = max(1, sensing.steps(dt)["mocap_period"])
    # Accelerometer noise per sample: white density plus vibration (both per axis).
    s_a2 = sensing.accel_noise**2 / dt + sensing.vibration**2
    # The world-frame bias also turns with the body; a floor on its walk keeps it trackable.
    s_b2 = max(sensing.accel_bias_rw, 0.05) ** 2 * dt
    f = np.array([[1.0, dt, -0.5 * dt * dt], [0.0, 1.0, -dt], [0.0, 0.0, 1.0]])
    g = np.array([0.5 * dt * dt, dt, 0.0])
    q = np.outer(g, g) * s_a2 + np.diag([0.0, 0.0, s_b2])
    kt = _steady_gain(f, q, np.array([1.0, 0.0, 0.0]), max(sensing.pos_sigma, 1e-5) ** 2, period)
    s_g2 = sensing.gyro_noise**2 / dt
    f_r = np.array([[1.0, -dt], [0.0, 1.0]])
    g_r = np.array([dt, 0.0])
    s_bg2 = max(sensing.gyro_bias_rw, 1e-4) ** 2 * dt
    q_r = np.outer(g_r, g_r) * max(s_g2, 1e-10) + np.diag([0.0, s_bg2])
    kr = _steady_gain(f_r, q_r, np.array([1.0, 0.0]), max(sensing.att_sigma, 1e-5) ** 2, period)
    return StateEstimatorGains(
        translation=tuple(float(v) for v in kt), rotation=tuple(float(v) for v in kr)
    )


# --- pure-JAX pieces -------------------------------------------------------------------------


def _quat_rotvec(q: jax.Array) -> jax.Array:
    """Rotation vector ``(3,)`` of a unit quaternion (the short way round)."""
    q = q * jnp.sign(q[0] + 1e-12)
    v = q[1:]
    s = jnp.sqrt(jnp.sum(v**2) + 1e-24)
    angle = 2.0 * jnp.arctan2(s, q[0])
    return v * (angle / s)


@struct.dataclass
class ImuSample:
    """What the plant hands the IMU at one physics substep (``Hooks.sample``)."""

    pos: jax.Array  # (3,) m, true position
    quat: jax.Array  # (4,) true attitude
    specific_force: jax.Array  # (3,) m/s^2, body frame, R' (a - g)
    omega: jax.Array  # (3,) rad/s, body rates


@dataclasses.dataclass(frozen=True)
class Sampler:
    """The per-substep hook: the true kinematics an IMU and a camera see there."""

    def __call__(self, sub) -> ImuSample:
        q = sub.qpos[nominal.QUAT]
        f = nominal.rotate_inv(q, sub.accel - nominal.gravity().astype(sub.accel.dtype))
        return ImuSample(pos=sub.qpos[:3], quat=q, specific_force=f, omega=sub.qvel[3:])


@struct.dataclass
class StateEstimate:
    """The state estimator's state at one instant (delayed horizon or now)."""

    p: jax.Array  # (3,) m
    v: jax.Array  # (3,) m/s
    b_a: jax.Array  # (3,) m/s^2, accelerometer bias, world frame
    q: jax.Array  # (4,)
    b_g: jax.Array  # (3,) rad/s, gyro bias, body frame


@struct.dataclass
class SensorState:
    """What the sensing hook carries between control steps (per episode)."""

    accel_bias: jax.Array  # (3,) true accelerometer bias (turn-on + wander), body
    gyro_bias: jax.Array  # (3,) true gyro bias, body
    imu_buffer: jax.Array  # (L, 6) [f, w] measured, the last L samples (L = pose latency)
    pose_buffer: jax.Array  # (L, 8) [p, q, valid] pose samples in flight
    delayed: StateEstimate  # the estimate L physics steps ago
    accel_filter: jax.Array  # (3,) low-pass state of the world acceleration
    tick: jax.Array  # () int, physics steps flown
    started: jax.Array  # () bool, False at the first control step (nothing flown yet)


@dataclasses.dataclass(frozen=True)
class SensedObservation:
    """The observation hook of a non-ideal profile: sensors, estimator, latency."""

    sensing: Sensing
    physics_dt: float
    substeps: int

    @property
    def _steps(self):
        return self.sensing.steps(self.physics_dt)

    def init(self, x0: jax.Array, key: jax.Array) -> SensorState:
        s, dtype = self.sensing, x0.dtype
        k_a, k_g = jax.random.split(key)
        b_a = s.accel_turn_on * jax.random.normal(k_a, (3,), dtype)
        b_g = s.gyro_turn_on * jax.random.normal(k_g, (3,), dtype)
        latency = self._steps["mocap_latency"]
        q0 = x0[nominal.QUAT]
        f0 = nominal.rotate_inv(q0, -nominal.gravity().astype(dtype)) + b_a
        imu = jnp.tile(jnp.concatenate([f0, b_g])[None], (latency, 1))
        pose = jnp.zeros((latency, 8), dtype)
        # A pre-flight alignment at rest: the estimator starts converged, knowing the turn-on
        # biases (what EKF2 learns on the ground); the wander is tracked in flight.
        delayed = StateEstimate(
            p=x0[nominal.POS], v=x0[nominal.VEL], b_a=nominal.rotate(q0, b_a), q=q0, b_g=b_g
        )
        return SensorState(
            accel_bias=b_a,
            gyro_bias=b_g,
            imu_buffer=imu,
            pose_buffer=pose,
            delayed=delayed,
            accel_filter=jnp.zeros(3, dtype),
            tick=jnp.zeros((), jnp.int32),
            started=jnp.zeros((), bool),
        )

    def measure(self, carry: SensorState, samples: ImuSample, key):
        """The IMU and pose measurements of this step's substeps ``(S, 6)``, ``(S, 8)``."""
        s, dt = self.sensing, self.physics_dt
        n = samples.pos.shape[0]
        dtype = samples.pos.dtype
        keys = jax.random.split(key, 6)
        normal = lambda k, shape: jax.random.normal(k, shape, dtype)  # noqa: E731

        def wander(bias, tau, rw, k):
            # First-order Gauss-Markov, exact discretisation over each physics step:
            # b_i = phi b_{i-1} + w_i, unrolled as b = phi^(i+1) b_0 + L w with the constant
            # lower-triangular L_ij = phi^(i-j) (a scan of ten tiny steps cost more).
            phi = math.exp(-dt / tau)
            sigma = rw * math.sqrt(tau / 2.0 * (1.0 - phi**2))
            noise = sigma * normal(k, (n, 3))
            if n > 64:  # long samples (tests): the n x n unrolling would not fit
                return jax.lax.scan(lambda b, w: (phi * b + w,) * 2, bias, noise)
            i = np.arange(n)
            lower = np.where(i[:, None] >= i[None, :], phi ** (i[:, None] - i[None, :]), 0.0)
            decay = jnp.asarray(phi ** (i + 1.0), dtype)[:, None]
            b = decay * bias[None] + jnp.asarray(lower, dtype) @ noise
            return b[-1], b

        # The biases are carried as totals (turn-on plus wander).
        b_a_end, b_a = wander(carry.accel_bias, s.accel_bias_tau, s.accel_bias_rw, keys[0])
        b_g_end, b_g = wander(carry.gyro_bias, s.gyro_bias_tau, s.gyro_bias_rw, keys[1])
        accel_white = math.sqrt(s.accel_noise**2 / dt + s.vibration**2)
        gyro_white = s.gyro_noise / math.sqrt(dt)
        f = samples.specific_force + b_a + accel_white * normal(keys[2], (n, 3))
        w = samples.omega + b_g + gyro_white * normal(keys[3], (n, 3))
        imu = jnp.concatenate([f, w], axis=-1)
        p_meas = samples.pos + s.pos_sigma * normal(keys[4], (n, 3))
        q_noise = jax.vmap(nominal.quat_exp)(s.att_sigma * normal(keys[5], (n, 3)))
        q_meas = jax.vmap(nominal.quat_mul)(samples.quat, q_noise)
        period = self._steps["mocap_period"]
        ticks = carry.tick + 1 + jnp.arange(n)
        valid = (ticks % period == 0).astype(dtype)
        pose = jnp.concatenate([p_meas, q_meas, valid[:, None]], axis=-1)
        return imu, pose, b_a_end, b_g_end

    def _propagate(self, est: StateEstimate, imu: jax.Array) -> tuple[StateEstimate, jax.Array]:
        """One IMU step: attitude by the gyro, then ``[p, v]`` by the world acceleration."""
        dt = self.physics_dt
        g = nominal.gravity().astype(imu.dtype)
        q = nominal.quat_normalize(
            nominal.quat_mul(est.q, nominal.quat_exp((imu[3:] - est.b_g) * dt))
        )
        a = nominal.rotate(q, imu[:3]) + g - est.b_a
        v = est.v + dt * a
        p = est.p + dt * est.v + 0.5 * dt * dt * a
        return est.replace(p=p, v=v, q=q), a

    def _correct(
        self, est: StateEstimate, pose: jax.Array, gains: StateEstimatorGains
    ) -> StateEstimate:
        kp, kv, kb = gains.translation
        kq, kbg = gains.rotation
        valid = pose[7]
        e = valid * (pose[:3] - est.p)
        err = valid * _quat_rotvec(nominal.quat_mul(nominal.quat_conj(est.q), pose[3:7]))
        q = nominal.quat_normalize(nominal.quat_mul(est.q, nominal.quat_exp(kq * err)))
        # The gains come from models where the biases enter as -b: their signs carry that.
        return StateEstimate(
            p=est.p + kp * e, v=est.v + kv * e, b_a=est.b_a + kb * e, q=q, b_g=est.b_g + kbg * err
        )

    def __call__(self, carry: SensorState, ps, last, key):
        gains_ = state_estimator_gains(self.sensing, self.physics_dt)
        n = self.substeps
        # Before the first step nothing has been flown and the samples are zeros: measure
        # the vehicle at rest where it stands instead (discarded below), so nothing is NaN.
        dtype = ps.qvel.dtype
        q_now = ps.qpos[nominal.QUAT]
        rest = ImuSample(
            pos=ps.qpos[:3], quat=q_now,
            specific_force=nominal.rotate_inv(q_now, -nominal.gravity().astype(dtype)),
            omega=ps.qvel[3:],
        )  # fmt: skip
        samples = jax.tree.map(
            lambda a, r: jnp.where(carry.started, a, jnp.broadcast_to(r, a.shape)),
            last.samples, rest,
        )  # fmt: skip
        imu, pose, b_a, b_g = self.measure(carry, samples, key)
        imu_all = jnp.concatenate([carry.imu_buffer, imu])  # (L + S, 6), oldest first
        pose_all = jnp.concatenate([carry.pose_buffer, pose])
        # The S oldest entries are those measured L physics steps ago: due now.

        # The delayed horizon: the S samples that are L steps old now reach the estimator.
        def delayed_step(est, inputs):
            imu_i, pose_i = inputs
            est, a = self._propagate(est, imu_i)
            est = self._correct(est, pose_i, gains_)
            return est, (est.q, a)

        delayed, (q_d, _) = jax.lax.scan(delayed_step, carry.delayed, (imu_all[:n], pose_all[:n]))

        # Forward to now through the L newest IMU samples (no pose has arrived for them).
        def forward_step(est, imu_i):
            est, a = self._propagate(est, imu_i)
            return est, est.q

        now, q_f = jax.lax.scan(forward_step, delayed, imu_all[n:])
        # Attitudes at the S newest samples, to rotate their specific forces to the world.
        q_new = jnp.concatenate([q_d, q_f])[-n:]
        g = nominal.gravity().astype(imu.dtype)
        a_world = jax.vmap(nominal.rotate)(q_new, imu[:, :3]) + (g - now.b_a)[None]
        cutoff = self.sensing.accel_cutoff
        if cutoff > 0:
            alpha = 1.0 - math.exp(-2.0 * math.pi * cutoff * self.physics_dt)

            def lowpass(y, a):
                y = y + alpha * (a - y)
                return y, y

            started = carry.tick > 0
            y0 = jnp.where(started, carry.accel_filter, a_world[0])
            y_end, filtered = jax.lax.scan(lowpass, y0, a_world)
        else:
            y_end, filtered = a_world[-1], a_world
        accel = jnp.mean(filtered, axis=0)
        x_hat = jnp.concatenate([now.p, now.q, now.v])
        new = SensorState(
            accel_bias=b_a,
            gyro_bias=b_g,
            imu_buffer=imu_all[n:],
            pose_buffer=pose_all[n:],
            delayed=delayed,
            accel_filter=y_end,
            tick=carry.tick + n,
            started=jnp.ones((), bool),
        )
        d0 = carry.delayed  # at the first step: the aligned start estimate, nothing measured
        first = Observation(x=jnp.concatenate([d0.p, d0.q, d0.v]), accel=jnp.zeros(3, accel.dtype))
        pick = lambda a, b: jnp.where(carry.started, a, b)  # noqa: E731
        obs = jax.tree.map(pick, Observation(x=x_hat, accel=accel), first)
        new = jax.tree.map(pick, new, carry.replace(started=jnp.ones((), bool)))
        return obs, new


@dataclasses.dataclass(frozen=True)
class DelayedActuation:
    """Commands reach the plant ``delay`` physics steps late: whole control periods through a
    pipe, the remainder inside the step (the plant then gets one input per substep)."""

    delay: int  # physics steps
    substeps: int

    @property
    def split(self) -> tuple[int, int]:
        return delay_split(self.delay, self.substeps)

    def init(self, u0: jax.Array):
        m, r = self.split
        # The commands in flight, oldest first: m whole periods, one more when the
        # remainder splits a step between two of them.
        return jnp.tile(u0[None], (m + (1 if r else 0), 1))

    def __call__(self, pipe, u):
        m, r = self.split
        pipe = jnp.concatenate([pipe, u[None]])
        if r == 0:
            return pipe[0], pipe[1:]
        older, newer = pipe[0], pipe[1]
        early = (jnp.arange(self.substeps) < r)[:, None]
        per_substep = jnp.where(early, older[None], newer[None])
        return per_substep, pipe[1:]


def hooks(sensing: Sensing, plant_params, samples_per_step: int | None = None) -> Hooks:
    """The loop's ``Hooks`` for a profile (the default hooks for ``ideal``) on a plant of
    ``plant_params`` that samples ``samples_per_step`` substeps per control step (its
    ``Plant.samples_per_step``; the physics substeps when not given). A profile whose
    sensors sample the physics substeps, or whose delay splits a control period, needs a
    plant that has them: a ``ValueError`` on the nominal plant."""
    if sensing.is_ideal:
        return Hooks()
    steps = sensing.steps(plant_params.physics_dt)
    substeps = plant_params.substeps
    if samples_per_step is not None and samples_per_step != substeps:
        split = delay_split(steps["actuation_delay"], substeps)[1]
        if sensing.mocap_rate > 0 or split:
            raise ValueError(
                f"sensing profile {sensing.profile!r} samples sensors or delays commands "
                f"within a control period, and this plant has {samples_per_step} sample per "
                "step: fly it on the mjx or jax plant (the nominal plant flies only ideal sensing)"
            )
    observation = (
        SensedObservation(sensing, plant_params.physics_dt, substeps)
        if sensing.mocap_rate > 0
        else TrueObservation()
    )
    actuation = (
        DelayedActuation(steps["actuation_delay"], substeps)
        if steps["actuation_delay"] > 0
        else DirectActuation()
    )
    sample = Sampler() if sensing.mocap_rate > 0 else None
    return Hooks(observation=observation, actuation=actuation, sample=sample)


def onboard(sensing: Sensing, plant_params) -> Onboard | None:
    """The onboard settings the profile describes, for a controller to apply to itself
    (``Controller.with_onboard``): the actuation delay in physics steps, the solve period,
    the estimator's refresh period; ``None`` under ``ideal``, where there are none."""
    if sensing.is_ideal:
        return None
    return Onboard(
        control_dt=plant_params.control_dt,
        physics_dt=plant_params.physics_dt,
        delay=sensing.steps(plant_params.physics_dt)["actuation_delay"],
        solve_every=int(sensing.mpc_every),
        estimator_every=sensing.estimator_every(plant_params.control_dt),
    )
