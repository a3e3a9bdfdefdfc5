"""The rate loop's disturbance, estimated as a flight controller could: the angular
acceleration the aerodynamics put on the body beyond what the rate loop commands.

Under the PID rate loop a steady moment ``m`` on the body ends up held by the autopilot's
integrator (``I -> -m`` once the rate error is gone), and until then it shows as a rate error.
A prediction model that flies the commands through the actuators (``dynamics.
ActuatedDynamics``) and does not know ``m`` predicts the rates the loop would reach without
it. ``MomentObserver`` estimates ``m`` online, as an angular-acceleration offset in the
actuator model's rate dynamics (``w' = s + m``), from what a flight controller has at every
control step: the gyro's body rates (``Observation.rates``: the bias-corrected gyro, with the
sensing profile's noise and bias) and the integrator as PX4 publishes it
(``rate_ctrl_status``: ``Observation.rate_integral``). Neither is privileged.

It is a steady-state Kalman filter on the actuator model augmented by a random-walk moment:
``[a; m]' = [[Ad, Ed], [0, 1]] [a; m] + [Bd; 0] u`` over one control period (``dynamics.
actuator_system``, exact for the plant's rotor lag and discrete rate loop), measured by
``y = [w, I]``. The controller propagates its actuator state through the commands in flight
with the held estimate (as it does without one) and corrects both at each observation
(``correct``). The gain is computed once per design on the host (a discrete Riccati
equation), like the state estimator's.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from piwan_jax.model import dynamics


@dataclasses.dataclass(frozen=True)
class MomentObserver:
    """The observer's design (static, hashable). The noise levels set its bandwidth: a
    moment that may wander by ``moment_sigma`` rad/s^2 per sqrt(s), a gyro read to
    ``gyro_sigma`` rad/s per control step, the rotors' torque off the model by
    ``torque_sigma`` rad/s^2 per sqrt(s)."""

    moment_sigma: float = 1.0  # rad/s^2/sqrt(s), the moment's random walk
    gyro_sigma: float = 0.01  # rad/s, one control step's gyro reading
    integral_sigma: float = 0.01  # rad/s^2, the integrator as published
    torque_sigma: float = 3.0  # rad/s^2/sqrt(s), on the rotors' torque over inertia

    def __post_init__(self):
        for name in ("moment_sigma", "gyro_sigma", "integral_sigma", "torque_sigma"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ValueError(f"MomentObserver.{name} must be a positive number, got {value!r}")


def measured_rows(law) -> np.ndarray:
    """``H`` ``(k, n + 3)``: what is measured of ``[a; m]`` under the rate loop ``law``
    (``vehicle.RateLaw``), the body rates and (a loop that integrates) the integrator."""
    n = dynamics.actuator_dim(law)
    rows = [dynamics._RATES + ax for ax in range(3)]
    if law.integrates:
        rows += [dynamics._INT + ax for ax in range(3)]
    h = np.zeros((len(rows), n + dynamics.MOMENT_DIM))
    h[np.arange(len(rows)), rows] = 1.0
    return h


def design(observer: MomentObserver, dyn: dynamics.ActuatedDynamics, control_dt: float):
    """``(F (n+3, n+3), K (n+3, k))`` numpy float64: the augmented actuator system over one
    control period and the observer's steady-state gain (the a-priori form: ``x+ = x- + K
    (y - H x-)``). It depends on the actuators alone, not on ``dyn``'s inner model."""
    return _design(observer, dyn.motor_tau, dyn.law, dyn.loop_dt, float(control_dt))


@functools.lru_cache(maxsize=32)
def _design(observer: MomentObserver, motor_tau: float, law, loop_dt, control_dt: float):
    from scipy.linalg import solve_discrete_are

    n, nm = dynamics.actuator_dim(law), dynamics.MOMENT_DIM
    ad, bd, _, _ = dynamics.actuator_system(motor_tau, law, control_dt, loop_dt)
    f = np.eye(n + nm)
    f[:n, :n] = ad
    f[:n, n:] = bd[:, dynamics.nominal.INPUT_DIM :]
    h = measured_rows(law)
    q = np.full(n + nm, 1e-10)  # every state a little, so that the equation is well posed
    q[[dynamics._SPIN + ax for ax in range(3)]] = observer.torque_sigma**2 * control_dt
    q[n:] = observer.moment_sigma**2 * control_dt
    r = np.full(h.shape[0], observer.gyro_sigma**2)
    r[3:] = observer.integral_sigma**2
    p = solve_discrete_are(f.T, h.T, np.diag(q), np.diag(r))
    gain = p @ h.T @ np.linalg.inv(h @ p @ h.T + np.diag(r))
    return f, gain


def settling_time(observer: MomentObserver, dyn: dynamics.ActuatedDynamics, control_dt: float):
    """Seconds for the observer's slowest error mode to fall to 2 % (``4 / decay rate``)."""
    f, gain = design(observer, dyn, control_dt)
    closed = (np.eye(f.shape[0]) - gain @ measured_rows(dyn.law)) @ f
    radius = float(np.max(np.abs(np.linalg.eigvals(closed))))
    return 4.0 * control_dt / -np.log(radius)


def correct(
    observer: MomentObserver,
    dyn: dynamics.ActuatedDynamics,
    control_dt: float,
    a: jax.Array,
    moment: jax.Array,
    rates: jax.Array,
    integral: jax.Array | None,
) -> tuple[jax.Array, jax.Array]:
    """``(a (n,), moment (3,))`` corrected by what was measured at this observation: the
    body rates ``rates`` ``(3,)`` and the integrator ``integral`` ``(3,)`` (``None`` under a
    loop without one). ``a`` and ``moment``: the prediction to now."""
    _, gain = design(observer, dyn, float(control_dt))
    n = dyn.actuator_dim
    z = jnp.concatenate([a, moment])
    h = measured_rows(dyn.law)
    y = [rates] if integral is None or not dyn.law.integrates else [rates, integral]
    y = jnp.concatenate(y).astype(a.dtype)
    innovation = y - jnp.asarray(h, a.dtype) @ z
    z = z + jnp.asarray(gain, a.dtype) @ innovation
    return z[:n], z[n:]
