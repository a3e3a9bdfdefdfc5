"""What one episode is: a ``Scenario`` (trajectory, wind, mass and drag scales, start time,
start-state offset, PRNG key), validated at the boundary and stacked into batches that
``vmap`` sweeps over any of its fields."""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from flax import struct

from piwan_jax.base import pytrees
from piwan_jax.model import nominal
from piwan_jax.model import trajectories as trajectories_lib
from piwan_jax.model import wind as wind_lib
from piwan_jax.sim import plant as plant_lib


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
    """A validated ``Scenario``.

    Args:
      trajectory: a trajectory, a name or ``"module:function"``.
      wind: a ``Wind``, ``None`` (still air) or ``(vx, vy[, vz])`` m/s.
      mass_scale, drag_scale: ``()`` plant mass (and inertia) and drag over the nominal.
      t0: ``()`` s, the start time on the trajectory.
      x0_offset: ``(10,)`` offset of the start state from the reference (position and
        velocity in m and m/s; a quaternion offset is renormalised).
      seed: the scenario's PRNG seed (sensor noise).
    """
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
    arr = pytrees.concrete(x0_offset)
    if arr is None:
        return x0_offset
    if arr.shape != (nominal.STATE_DIM,) or not np.all(np.isfinite(arr)):
        raise ValueError(
            f"x0_offset must be 10 finite numbers [dp(3), dq(4), dv(3)], got shape {arr.shape}"
        )
    return arr


def _check_t0(t0, trajectory):
    try:
        arr = pytrees.concrete(t0)
    except TypeError:
        arr = None
    if arr is None or arr.size != 1:
        return t0
    value = float(arr.reshape(()))
    if not np.isfinite(value) or value < 0 or value >= trajectory.duration:
        raise ValueError(f"t0 must be a start time in [0, {trajectory.duration}) s, got {t0!r}")
    return value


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
