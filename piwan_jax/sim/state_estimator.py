"""The state estimator: what a vehicle makes of its IMU and pose samples (not to be confused
with the *disturbance* estimators of ``piwan_jax.estimators.disturbance``).

``SensedObservation`` is the observation hook of a non-ideal sensing profile
(``piwan_jax.sim.sensing``): it samples an IMU at every physics substep (``Sampler``), draws
its noise, biases and pose samples from the profile, and runs the estimator:

* a fixed-gain (steady-state) Kalman filter per axis on ``[p, v, b_a]``, driven by the IMU
  and corrected by the position samples (``state_estimator_gains``);
* a complementary filter on the attitude and the gyro bias, corrected by the attitude
  samples;
* on a *delayed horizon* (the measurement latency behind), predicted forward to now through
  the buffered IMU samples, as PX4's EKF2 output predictor does.

It hands the controller ``[p, q, v]`` and an acceleration estimate (the specific force
rotated to the world frame plus gravity, minus the estimated bias, low-pass filtered as an
INDI loop does, averaged over the control step). Pure JAX with a keyed PRNG.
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

from piwan_jax.control.types import Observation
from piwan_jax.model import nominal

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
def state_estimator_gains(sensing, physics_dt: float) -> StateEstimatorGains:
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

    sensing: Any  # a sensing.Sensing (static, hashable)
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
        integral = ps.rate_state.integral  # the autopilot's own state, as it publishes it
        first = Observation(
            x=jnp.concatenate([d0.p, d0.q, d0.v]), accel=jnp.zeros(3, accel.dtype),
            rates=ps.qvel[3:], rate_integral=integral,
        )  # fmt: skip
        # the newest gyro sample, less the estimator's bias (what the rate loop reads)
        rates = imu[-1, 3:] - now.b_g
        pick = lambda a, b: jnp.where(carry.started, a, b)  # noqa: E731
        told = Observation(x=x_hat, accel=accel, rates=rates, rate_integral=integral)
        obs = jax.tree.map(pick, told, first)
        new = jax.tree.map(pick, new, carry.replace(started=jnp.ones((), bool)))
        return obs, new
