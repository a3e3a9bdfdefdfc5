"""Wind: constant, sinusoidal and Dryden turbulence, as one explicit pytree.

Every wind is the same :class:`Wind` type, ``velocity = mean + sinusoid + gust``, with the
unused parts zero. So constant, sinusoidal and turbulent winds mix freely in one ``jax.vmap``
and never change the compiled graph.

The gust is the Dryden model in world axes: x uses the first-order (longitudinal) form
``sigma sqrt(2 tau) / (1 + tau s)``, y and z the second-order (lateral, vertical) form
``sigma sqrt(tau) (1 + sqrt(3) tau s) / (1 + tau s)^2``, with ``tau = L / V``. Both are
driven by unit white noise and scaled so the stationary standard deviation is exactly
``sigma``. The filter is discretised exactly (its transition ``Phi`` and the noise covariance
``P - Phi P Phi^T`` of the stationary covariance ``P``), so the gust statistics do not depend
on the step length, and it starts in its stationary distribution. Noise is keyed by
``fold_in(key, step)``: the same seed gives the same gusts wherever the filter is stepped.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from piwan_jax.base import pytrees

# Low-altitude MIL-F-8785C scales at about 3 m height: L_u = L_v ~ 23 m, L_w = h ~ 3 m.
DEFAULT_LENGTH = (23.0, 23.0, 3.0)  # m
MIN_AIRSPEED = 1.0  # m/s, keeps tau = L / V finite in still air
MAX_SPEED = 30.0  # m/s, largest accepted mean wind component
_SQRT3 = float(np.sqrt(3.0))


@struct.dataclass
class Wind:
    """Parameters of one wind field (all leaves are arrays, so winds vmap)."""

    mean: jax.Array  # (3,) m/s, world frame
    amplitude: jax.Array  # (3,) m/s, sinusoid amplitude per axis
    frequency: jax.Array  # (3,) Hz
    phase: jax.Array  # (3,) rad
    sigma: jax.Array  # (3,) m/s, Dryden gust standard deviation per axis
    length: jax.Array  # (3,) m, Dryden length scales
    key: jax.Array  # (2,) uint32, seeds the gust noise


@struct.dataclass
class WindState:
    """The gust filter's state: what persists between steps."""

    filter: jax.Array  # (3, 2) Dryden filter states per axis
    step: jax.Array  # () int32, steps taken (keys the noise)


def _vec3(value, name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number or 3 numbers (x, y, z), got {value!r}") from None
    if arr.ndim == 0:
        arr = np.full(3, float(arr))
    if arr.shape != (3,):
        raise ValueError(f"{name} must be a number or 3 numbers (x, y, z), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return arr


def _make(mean, amplitude=0.0, frequency=0.0, phase=0.0, sigma=0.0, length=DEFAULT_LENGTH, seed=0):
    mean = _vec3(mean, "mean wind")
    amplitude = _vec3(amplitude, "amplitude")
    sigma = _vec3(sigma, "sigma")
    length = _vec3(length, "length")
    if np.any(np.abs(mean) + np.abs(amplitude) > MAX_SPEED):
        raise ValueError(f"wind components must stay within +-{MAX_SPEED} m/s, got mean {mean}")
    if np.any(sigma < 0) or np.any(sigma > MAX_SPEED / 2):
        raise ValueError(f"gust sigma must be in [0, {MAX_SPEED / 2}] m/s, got {sigma}")
    if np.any(length <= 0):
        raise ValueError(f"Dryden length scales must be positive metres, got {length}")
    frequency = _vec3(frequency, "frequency")
    if np.any(frequency < 0):
        raise ValueError(f"frequency must be >= 0 Hz (use phase for a sign), got {frequency}")
    if int(seed) != seed or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed}")
    return Wind(
        mean=pytrees.array(mean),
        amplitude=pytrees.array(amplitude),
        frequency=pytrees.array(frequency),
        phase=pytrees.array(_vec3(phase, "phase")),
        sigma=pytrees.array(sigma),
        length=pytrees.array(length),
        key=pytrees.prng_key(int(seed)),
    )


def constant(vx: float, vy: float, vz: float = 0.0) -> Wind:
    """Steady wind with independent x, y, z components in m/s."""
    return _make((vx, vy, vz))


def sinusoid(mean=(0.0, 0.0, 0.0), amplitude=(1.0, 0.0, 0.0), frequency=0.2, phase=0.0) -> Wind:
    """``mean + amplitude * sin(2 pi frequency t + phase)`` per axis (m/s, Hz, rad)."""
    return _make(mean, amplitude=amplitude, frequency=frequency, phase=phase)


def dryden(mean=(0.0, 0.0, 0.0), sigma=1.0, seed: int = 0, length=DEFAULT_LENGTH) -> Wind:
    """Mean wind plus Dryden turbulence of standard deviation ``sigma`` (m/s, per axis)."""
    return _make(mean, sigma=sigma, length=length, seed=seed)


def still() -> Wind:
    """No wind."""
    return constant(0.0, 0.0, 0.0)


def stack(winds) -> Wind:
    """Stack winds into one batched pytree (leading axis) for ``jax.vmap``."""
    winds = list(winds)
    if not winds:
        raise ValueError("stack() needs at least one wind")
    return pytrees.stack(winds)


def _tau(wind: Wind) -> jax.Array:
    """Correlation times ``(3,)`` in s: ``L / V`` at the mean wind speed."""
    airspeed = jnp.maximum(jnp.linalg.norm(wind.mean), MIN_AIRSPEED)
    return wind.length / airspeed


def _stationary_cov(tau: jax.Array) -> jax.Array:
    """Stationary covariance ``(3, 2, 2)`` of ``x1' = (n - x1)/tau, x2' = (x1 - x2)/tau``."""
    base = jnp.array([[2.0, 1.0], [1.0, 1.0]])
    return base[None] / (4.0 * tau)[:, None, None]


def _output_weights(wind: Wind) -> jax.Array:
    """Per-axis weights ``(3, 2)`` mapping filter states to gust velocity (std ``sigma``)."""
    tau = _tau(wind)
    first = jnp.stack([wind.sigma[0] * jnp.sqrt(2.0 * tau[0]), jnp.zeros(())])
    second = (wind.sigma[1:] * jnp.sqrt(tau[1:]))[:, None] * jnp.array([[_SQRT3, 1.0 - _SQRT3]])
    return jnp.concatenate([first[None], second], axis=0)


def _noise_chol(tau: jax.Array, dt: float) -> jax.Array:
    """Cholesky factor ``(3, 2, 2)`` of the exact one-step noise covariance.

    ``Q = (1/tau) int_0^r e^{-2s} [[1, s], [s, s^2]] ds`` with ``r = dt / tau``. Its entries are
    regularised lower incomplete gamma functions, accurate for the small ``r`` of a control step
    where ``P - Phi P Phi^T`` would cancel to noise in float32.
    """
    y = 2.0 * dt / tau
    i0 = 0.5 * jax.scipy.special.gammainc(1.0, y)
    i1 = 0.25 * jax.scipy.special.gammainc(2.0, y)
    i2 = 0.25 * jax.scipy.special.gammainc(3.0, y)
    l11 = jnp.sqrt(i0)
    l21 = i1 / l11
    l22 = jnp.sqrt(jnp.maximum(i2 - l21**2, 0.0))
    zero = jnp.zeros_like(l11)
    chol = jnp.stack([jnp.stack([l11, zero], -1), jnp.stack([l21, l22], -1)], -2)
    return chol / jnp.sqrt(tau)[:, None, None]


def _noise(wind: Wind, step: jax.Array) -> jax.Array:
    return jax.random.normal(jax.random.fold_in(wind.key, step), (3, 2))


def init(wind: Wind) -> WindState:
    """Gust filter state drawn from its stationary distribution."""
    chol = jnp.linalg.cholesky(_stationary_cov(_tau(wind)))
    x0 = jnp.einsum("aij,aj->ai", chol, _noise(wind, jnp.asarray(-1, jnp.int32)))
    return WindState(filter=x0, step=jnp.zeros((), jnp.int32))


def advance(wind: Wind, state: WindState, dt: float) -> WindState:
    """Step the gust filter by ``dt`` seconds (exact discretisation)."""
    tau = _tau(wind)
    decay = jnp.exp(-dt / tau)
    # Transition of the Jordan pair (x1, x2): exp(A dt) = decay [[1, 0], [dt/tau, 1]].
    phi = decay[:, None, None] * jnp.stack(
        [
            jnp.stack([jnp.ones_like(tau), jnp.zeros_like(tau)], -1),
            jnp.stack([dt / tau, jnp.ones_like(tau)], -1),
        ],
        axis=-2,
    )
    chol = _noise_chol(tau, dt)
    x = jnp.einsum("aij,aj->ai", phi, state.filter) + jnp.einsum(
        "aij,aj->ai", chol, _noise(wind, state.step)
    )
    return WindState(filter=x, step=state.step + 1)


def velocity(wind: Wind, state: WindState, t) -> jax.Array:
    """Wind velocity ``(3,)`` in m/s (world frame) at time ``t`` with gust state ``state``."""
    t = jnp.asarray(t, dtype=wind.mean.dtype)
    periodic = wind.amplitude * jnp.sin(2.0 * jnp.pi * wind.frequency * t + wind.phase)
    gust = jnp.sum(_output_weights(wind) * state.filter, axis=-1)
    return wind.mean + periodic + gust


def sample(wind: Wind, dt: float, steps: int) -> jax.Array:
    """Wind velocities ``(steps, 3)`` at ``t = k dt`` (a convenience for plots and tests)."""

    def body(state, k):
        v = velocity(wind, state, k * dt)
        return advance(wind, state, dt), v

    _, vs = jax.lax.scan(body, init(wind), jnp.arange(steps))
    return vs
