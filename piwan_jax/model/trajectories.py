"""Reference trajectories: the paper's seven, user position functions, and flatness references.

A trajectory is a position function of time ``p(t) -> (3,)``. Velocity, acceleration and jerk
are its derivatives (in closed form for the named ones, by ``jax.jvp`` for a user's); the
reference state ``x_ref (10,)`` and input ``u_ref (4,)`` follow by
differential flatness with yaw held at zero. Every trajectory starts from rest: its phase runs
through a septic ramp whose first four derivatives vanish at ``t = 0``, so velocity,
acceleration and jerk are zero there and the reference starts in hover.

The seven named trajectories share one harmonic form (first and second harmonics of a phase
plus a linear drift), so they are one pytree type and ``jax.vmap`` runs them side by side.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from piwan_jax.base import defaults, pytrees
from piwan_jax.model import nominal

DURATION = defaults.EPISODE_SECONDS  # s, every named trajectory (the paper's)
RAMP = 3.0  # s, phase ramp from rest
ALTITUDE = 1.5  # m, hover height of the named trajectories

TRAINING = defaults.TRAINING_TRAJECTORIES
UNSEEN = defaults.UNSEEN_TRAJECTORIES


def _ramped_phase(t: jax.Array, ramp: jax.Array) -> jax.Array:
    """Time warp: ``phi(0) = 0``, ``phi'`` rises smoothly from 0 to 1 over the ramp, then 1.

    ``phi'`` is the septic smoothstep, so derivatives 1 to 4 of ``phi`` vanish at ``t = 0``.
    """
    return _ramped_phase_derivatives(t, ramp)[0]  # one place for the polynomial


def _ramped_phase_derivatives(t: jax.Array, ramp: jax.Array):
    """``phi`` of ``_ramped_phase`` and its first three derivatives at ``t``, in closed form."""
    tau = t / ramp
    on_ramp = (
        ramp * tau**5 * (7.0 - 14.0 * tau + 10.0 * tau**2 - 2.5 * tau**3),
        tau**4 * (35.0 - 84.0 * tau + 70.0 * tau**2 - 20.0 * tau**3),
        tau**3 * (140.0 - 420.0 * tau + 420.0 * tau**2 - 140.0 * tau**3) / ramp,
        tau**2 * (420.0 - 1680.0 * tau + 2100.0 * tau**2 - 840.0 * tau**3) / ramp**2,
    )
    after = (0.5 * ramp + (t - ramp), jnp.ones_like(t), jnp.zeros_like(t), jnp.zeros_like(t))
    return tuple(
        jnp.where(t <= 0.0, 0.0, jnp.where(t < ramp, r, a))
        for r, a in zip(on_ramp, after, strict=True)
    )


class _Reference:
    """Derivatives and flatness, shared by every trajectory type (needs ``position``).

    Everything derives from ``derivatives`` (position and its first three derivatives in
    one pass), which a trajectory type that knows them in closed form overrides: separate
    nested ``jvp`` chains for the velocity, acceleration, jerk and the attitude's rate
    traced the position function 27 times per reference point, two fifths of a DOB-MPC
    episode's graph; one chain traces it 8 times, ``Harmonic``'s closed form once.
    """

    def position(self, t) -> jax.Array:  # pragma: no cover - overridden
        raise NotImplementedError

    def derivatives(self, t) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        """Position, velocity, acceleration and jerk at ``t``, each ``(3,)``: one nested
        ``jvp`` chain through ``position``."""
        t = jnp.asarray(t, dtype=float)

        def up_to_velocity(s):
            return jax.jvp(self.position, (s,), (jnp.ones_like(s),))

        def up_to_acceleration(s):
            (p, v), (_, a) = jax.jvp(up_to_velocity, (s,), (jnp.ones_like(s),))
            return p, v, a

        (p, v, a), (_, _, j) = jax.jvp(up_to_acceleration, (t,), (jnp.ones_like(t),))
        return p, v, a, j

    def velocity(self, t) -> jax.Array:
        """``p'(t)`` ``(3,)``."""
        return self.derivatives(t)[1]

    def acceleration(self, t) -> jax.Array:
        """``p''(t)`` ``(3,)``."""
        return self.derivatives(t)[2]

    def jerk(self, t) -> jax.Array:
        """``p'''(t)`` ``(3,)``."""
        return self.derivatives(t)[3]

    def attitude(self, t) -> jax.Array:
        """Flatness attitude ``(4,)``: body z along the thrust vector, yaw zero."""
        return thrust_attitude(self.acceleration(t) - nominal.gravity())

    def flat(self, t) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        """``reference(t)`` and the acceleration and jerk it was built from: ``x_ref (10,)``,
        ``u_ref (4,)``, ``p'' (3,)``, ``p''' (3,)``."""
        p, v, a, j = self.derivatives(t)
        q, u_ref = flat_attitude_and_input(a - nominal.gravity(), j)
        return jnp.concatenate([p, q, v]), u_ref, a, j

    def reference(self, t) -> tuple[jax.Array, jax.Array]:
        """Reference state ``x_ref (10,)`` and input ``u_ref (4,)`` at time ``t``.

        Thrust is the norm of ``p'' - g``; body rates come from the exact derivative of the
        flatness attitude, ``w = 2 vec(q* ⊗ q')`` with ``q'`` the attitude's derivative along
        the jerk, so they are consistent with the nominal model's quaternion kinematics by
        construction.
        """
        x_ref, u_ref, _, _ = self.flat(t)
        return x_ref, u_ref

    def references(self, times) -> tuple[jax.Array, jax.Array]:
        """References at many times: ``(N, 10)`` and ``(N, 4)``."""
        return jax.vmap(self.reference)(jnp.asarray(times, dtype=float))


def thrust_attitude(thrust: jax.Array) -> jax.Array:
    """The attitude ``(4,)`` whose body z points along ``thrust`` ``(3,)`` (the mass-normalised
    thrust vector), yaw held at zero."""
    z_b = thrust / jnp.linalg.norm(thrust)
    y_b = jnp.cross(z_b, jnp.array([1.0, 0.0, 0.0], thrust.dtype))
    y_b = y_b / jnp.linalg.norm(y_b)
    x_b = jnp.cross(y_b, z_b)
    return nominal.rot_to_quat(jnp.stack([x_b, y_b, z_b], axis=1))


def flat_attitude_and_input(thrust: jax.Array, thrust_rate: jax.Array):
    """Flatness from the thrust vector: the attitude ``q (4,)`` and the input
    ``u = [|thrust|, w] (4,)`` that produce the mass-normalised thrust vector ``thrust (3,)``
    while it changes at ``thrust_rate (3,)``; ``w = 2 vec(q* ⊗ q')`` is the exact derivative
    of that attitude. With ``thrust = a - g`` and ``thrust_rate = jerk`` this is the
    reference of ``_Reference.reference``; with ``thrust = a - g - d`` it is the reference that
    flies ``a`` in a disturbance ``d`` held constant (``closed_loop``'s aware reference)."""
    q, qdot = jax.jvp(thrust_attitude, (thrust,), (thrust_rate,))
    omega = 2.0 * nominal.quat_mul(nominal.quat_conj(q), qdot)[1:]
    return q, jnp.concatenate([jnp.linalg.norm(thrust)[None], omega])


@struct.dataclass
class Harmonic(_Reference):
    """``p(t) = center + sum_k (a_k cos(k θ) + b_k sin(k θ)) + drift θ``, ``θ = ω phi(t)``.

    The form of all seven named trajectories. Arrays are pytree leaves, so a stack of
    trajectories vmaps; ``name`` and ``duration`` are static.
    """

    center: jax.Array  # (3,) m
    cos: jax.Array  # (3, 2) m, first and second harmonic
    sin: jax.Array  # (3, 2) m
    drift: jax.Array  # (3,) m per rad of phase
    omega: jax.Array  # () rad/s, phase rate after the ramp
    ramp: jax.Array  # () s
    name: str = struct.field(pytree_node=False, default="harmonic")
    duration: float = struct.field(pytree_node=False, default=DURATION)

    def position(self, t) -> jax.Array:
        """``p(t)`` ``(3,)`` in m."""
        theta = self.omega * _ramped_phase(jnp.asarray(t, dtype=float), self.ramp)
        k = jnp.array([1.0, 2.0])
        return (
            self.center
            + self.cos @ jnp.cos(k * theta)
            + self.sin @ jnp.sin(k * theta)
            + self.drift * theta
        )

    def derivatives(self, t) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        """Position, velocity, acceleration and jerk ``(3,)`` each, in closed form: the
        chain rule through the phase (``test_trajectories`` holds it to ``jvp``)."""
        t = jnp.asarray(t, dtype=float)
        th0, th1, th2, th3 = (self.omega * d for d in _ramped_phase_derivatives(t, self.ramp))
        k = jnp.array([1.0, 2.0])
        c, s = jnp.cos(k * th0), jnp.sin(k * th0)
        # d^n p / dθ^n for n = 1, 2, 3 (the drift enters the first only)
        g1 = self.sin @ (k * c) - self.cos @ (k * s) + self.drift
        g2 = -(self.cos @ (k**2 * c) + self.sin @ (k**2 * s))
        g3 = self.cos @ (k**3 * s) - self.sin @ (k**3 * c)
        p = self.center + self.cos @ c + self.sin @ s + self.drift * th0
        v = g1 * th1
        a = g2 * th1**2 + g1 * th2
        j = g3 * th1**3 + 3.0 * g2 * th1 * th2 + g1 * th3
        return p, v, a, j


@struct.dataclass
class Custom(_Reference):
    """A user's position function ``position_fn(t) -> (3,)`` (a JAX function of scalar ``t``)."""

    position_fn: Callable = struct.field(pytree_node=False)
    name: str = struct.field(pytree_node=False, default="custom")
    duration: float = struct.field(pytree_node=False, default=DURATION)

    def position(self, t) -> jax.Array:
        return jnp.asarray(self.position_fn(jnp.asarray(t, dtype=float)), dtype=float)


def _harmonic(name, omega, cos=(), sin=(), drift=(0.0, 0.0, 0.0)) -> Harmonic:
    """Build a named trajectory from sparse harmonic coefficients ``(axis, k, value)``."""
    c = np.zeros((3, 2))
    s = np.zeros((3, 2))
    for axis, k, value in cos:
        c[axis, k - 1] = value
    for axis, k, value in sin:
        s[axis, k - 1] = value
    # Centre so that the start point sits at (0, 0, ALTITUDE) for every trajectory.
    center = np.array([0.0, 0.0, ALTITUDE]) - c.sum(axis=1)
    return Harmonic(
        center=pytrees.array(center),
        cos=pytrees.array(c),
        sin=pytrees.array(s),
        drift=pytrees.array(drift, dtype=float),
        omega=pytrees.array(omega, dtype=float),
        ramp=pytrees.array(RAMP, dtype=float),
        name=name,
    )


X, Y, Z = 0, 1, 2

# (builder, shape, size) per name; sizes and rates give peak speeds of about 1.5-4 m/s.
_SPECS = {
    "circle": (
        lambda: _harmonic("circle", 1.3, cos=[(X, 1, 2.0)], sin=[(Y, 1, 2.0)]),
        "circle in the xy-plane",
        "radius 2 m",
    ),
    "ellipse": (
        lambda: _harmonic("ellipse", 1.0, cos=[(X, 1, 3.0)], sin=[(Y, 1, 1.5)]),
        "ellipse in the xy-plane",
        "semi-axes 3 m x 1.5 m",
    ),
    "lemniscate": (
        lambda: _harmonic("lemniscate", 1.0, sin=[(X, 1, 2.5), (Y, 2, 1.25)]),
        "figure-eight, long axis x",
        "5 m x 2.5 m",
    ),
    "lemniscate_t": (
        lambda: _harmonic("lemniscate_t", 1.0, sin=[(Y, 1, 2.5), (X, 2, 1.25)]),
        "figure-eight, long axis y (transposed)",
        "2.5 m x 5 m",
    ),
    "spiral": (
        lambda: _harmonic(
            "spiral", 1.2, cos=[(X, 1, 1.5)], sin=[(Y, 1, 1.5)], drift=(0.0, 0.0, 0.05)
        ),
        "helix climbing 1.1 m",
        "radius 1.5 m",
    ),
    "warped_ellipse": (
        lambda: _harmonic("warped_ellipse", 0.9, cos=[(X, 1, 2.5)], sin=[(Y, 1, 1.5), (Z, 2, 0.5)]),
        "ellipse warped in z by a second harmonic",
        "semi-axes 2.5 m x 1.5 m, z +-0.5 m",
    ),
    "lemniscate_e": (
        lambda: _harmonic("lemniscate_e", 0.55, sin=[(X, 1, 3.5), (Y, 2, 1.75)]),
        "extended, slower figure-eight",
        "7 m x 3.5 m",
    ),
    # Beyond the paper's seven: the training circle's shape at 1.7x its rate (4.4 m/s peak),
    # where the drag changes along the MPC's horizon (the disturbance matrix's fast case).
    "fast_circle": (
        lambda: _harmonic("fast_circle", 2.2, cos=[(X, 1, 2.0)], sin=[(Y, 1, 2.0)]),
        "circle in the xy-plane, fast",
        "radius 2 m",
    ),
}
EXTRA = ("fast_circle",)  # named, but in neither the training nor the paper's unseen set


def names() -> tuple[str, ...]:
    """The seven trajectories of the paper: the five training ones, then the two unseen
    ones (``get`` also knows the ``EXTRA`` ones)."""
    return TRAINING + UNSEEN


def get(name: str) -> Harmonic:
    """The named trajectory ``name`` (one of :func:`names`)."""
    if name not in _SPECS:
        raise ValueError(
            f"unknown trajectory {name!r}: choose one of {', '.join(names())}, "
            "or pass your own position function to trajectories.custom()"
        )
    return _SPECS[name][0]()


def describe(name: str) -> dict:
    """Shape, size and peak speed of a named trajectory (for tables and ``--help``)."""
    traj = get(name)
    times = jnp.linspace(0.0, traj.duration, 2001)
    speed = jnp.linalg.norm(jax.vmap(traj.velocity)(times), axis=-1)
    _, shape, size = _SPECS[name]
    return {"name": name, "shape": shape, "size": size, "peak_speed": float(speed.max())}


def stack(trajectories):
    """Stack trajectories into one batched pytree (leading axis), for ``jax.vmap``: named
    (harmonic) ones of any shape, or copies of one custom trajectory (its function is static,
    so it has no array to batch)."""
    trajectories = list(trajectories)
    if trajectories and all(isinstance(t, Custom) for t in trajectories):
        if len(set(trajectories)) != 1:
            raise ValueError(
                "different custom trajectories cannot share a batch (each function is its "
                "own graph): fly them in separate calls"
            )
        return trajectories[0]
    if not trajectories or not all(isinstance(t, Harmonic) for t in trajectories):
        raise ValueError(
            "stack() takes a non-empty list of named (Harmonic) trajectories, or copies of "
            "one custom trajectory"
        )
    # Names are static metadata; a batch shares one so that it is one pytree structure.
    same = [t.replace(name="batch") for t in trajectories]
    return pytrees.stack(same)


def anonymous(trajectory):
    """The trajectory without its display name, so that jitted entry points compile once for
    all named trajectories (the name is static metadata and would key the compile cache)."""
    if isinstance(trajectory, Harmonic):
        return trajectory.replace(name="batch")
    return trajectory


def custom(position_fn: Callable, duration: float = DURATION, name: str = "custom") -> Custom:
    """Wrap a user's JAX position function ``position_fn(t) -> (3,)`` as a trajectory.

    The function must be differentiable three times in ``t`` (jerk feeds the body rates).
    Start it at rest if the quadrotor starts in hover, or expect a transient.
    """
    if not callable(position_fn):
        raise ValueError("custom() needs a callable position_fn(t) -> (3,)")
    try:
        duration = float(duration)
    except (TypeError, ValueError):
        duration = float("nan")
    if not np.isfinite(duration) or duration <= 0.0:
        raise ValueError(f"duration must be a positive number of seconds, got {duration}")
    try:
        p0 = jax.eval_shape(position_fn, jax.ShapeDtypeStruct((), jnp.float32))
    except Exception as err:  # noqa: BLE001 - report any failure of the user's function
        raise ValueError(
            f"position_fn could not be evaluated on a scalar time: {err}. "
            "Write it with jax.numpy so that position_fn(t) -> (3,)"
        ) from err
    if getattr(p0, "shape", None) != (3,):
        raise ValueError(
            f"position_fn(t) must return shape (3,), got {getattr(p0, 'shape', type(p0))}"
        )
    for t in (0.0, 0.5 * duration, duration):
        p = pytrees.concrete(position_fn(jnp.float32(t)))
        if p is None:
            break  # built inside a trace (e.g. differentiated through): values unknown
        if not np.all(np.isfinite(p)):
            raise ValueError(f"position_fn({t:g}) is not finite ({p.tolist()}): fix the function")
    return Custom(position_fn=position_fn, name=name, duration=duration)


def resolve(spec: str):
    """A trajectory from a name (``"circle"``) or a user function (``"pkg.module:function"``).

    ``function`` is either a position function ``p(t) -> (3,)`` or a zero-argument factory
    that returns a trajectory object (anything with ``reference`` and ``duration``).
    """
    if ":" not in spec:
        return get(spec)
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        raise ValueError(f"trajectory {spec!r} must look like 'package.module:function'")
    import importlib

    try:
        module = importlib.import_module(module_name)
    except Exception as err:  # noqa: BLE001 - any import failure is the user's to fix
        raise ValueError(
            f"cannot import module {module_name!r} for trajectory {spec!r}: {err}"
        ) from err
    fn = getattr(module, attr, None)
    if fn is None or not callable(fn):
        raise ValueError(f"module {module_name!r} has no function {attr!r}")
    if _is_factory(fn):
        made = fn()
        if not (hasattr(made, "reference") and hasattr(made, "duration")):
            raise ValueError(
                f"{spec!r} takes no argument, so it must return a trajectory (from "
                f"pw.trajectories.custom or .get), got {type(made).__name__}"
            )
        return made
    return custom(fn, name=attr)


def _is_factory(fn) -> bool:
    """True when ``fn`` can be called with no argument (a factory), False when it needs the
    time (a position function)."""
    import inspect

    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return False
    try:
        sig.bind()
    except TypeError:
        return False
    return True
