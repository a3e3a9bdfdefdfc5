"""Offline identification of the ``basic`` drag law's vehicle coefficients from a dataset,
for ``physics-dob`` (``piwan identify``).

The acceleration residual of every row, ``accel`` minus the nominal model's mean ``v'`` over
the row's step (what the nominal model misses),
is fitted by ``aero_filter.drag_accel`` at the row's state and input: the rotor-drag
coefficient and the three parasitic areas are shared by every episode, and each episode has
its own constant wind, a nuisance parameter (the wind a user's logs were flown in is not
known). Damped Gauss-Newton on all of them at once: the normal equations are block-arrow
shaped (four shared unknowns, three per episode), so each episode's wind block is
eliminated first (a Schur complement) and the step costs one 4x4 solve plus one 3x3 per
episode, however many episodes there are.

The result is written beside the models, in ``physics-dob.json`` of a checkpoint root
(``registry.physics_file``), with the command and the dataset's checksum; the
filter settings the tuning chose per sensing profile live in the same file and are kept
when the coefficients are rewritten.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from piwan_jax.base import defaults
from piwan_jax.base import io as io_lib
from piwan_jax.estimators import aero_filter
from piwan_jax.model.vehicle import QuadParams

FORMAT = 1
FILE = "physics-dob.json"
# The unknowns are scaled by the default vehicle's values (units of the problem, so that the
# normal equations are well conditioned in float32; the fit does not start from them).
_SCALE = np.array([QuadParams.rotor_drag, *QuadParams.cda])
_FLOOR = 0.05  # of _SCALE: the least coefficient the fit considers
_WIND_STEPS = 5  # Gauss-Newton steps on the winds alone before the joint ones


@struct.dataclass
class Identified:
    """What ``identify`` found."""

    coefficients: aero_filter.Coefficients
    winds: jax.Array  # (E, 3) m/s, each episode's wind (the nuisance parameters)
    rmse_before: jax.Array  # () m/s^2, the residual the nominal model leaves (per component)
    rmse_after: jax.Array  # () m/s^2, what the fitted law leaves
    iterations: int = struct.field(pytree_node=False, default=0)


def _residuals(theta, winds, states, inputs, targets, mass, air_density):
    """``(E, N, 3)``: targets minus the law at scaled coefficients ``theta (4,)``."""
    c = theta * jnp.asarray(_SCALE, theta.dtype)

    def one(x, u, w):
        return aero_filter.drag_accel(x, u, w, mass * c[0], c[1:], mass, air_density)

    per_episode = jax.vmap(one, in_axes=(0, 0, None))
    return targets - jax.vmap(per_episode)(states, inputs, winds)


@functools.partial(jax.jit, static_argnames="dt")
def _nominal_step_means(states, inputs, dt: float):
    """``(E, N, 3)``: the nominal model's mean ``v'`` over each row's step (RK4 over
    ``dt``), the quantity an acceleration label is (``nominal`` holds ``v'`` at the row's
    start, which misses the thrust turning with the body over the step)."""
    return jax.vmap(jax.vmap(lambda x, u: aero_filter.nominal_step_mean(x, u, dt)))(states, inputs)


@functools.partial(jax.jit, static_argnames="winds_only")
def _gauss_newton_step(
    theta, winds, damping, states, inputs, targets, mass, air_density, winds_only=False
):
    """One damped Gauss-Newton step on ``(theta, winds)``, the winds eliminated first
    (``winds_only``: on each episode's wind alone, ``theta`` held). The coefficients stay
    above a twentieth of the default vehicle's: a drag law with negative parasitic drag has
    minima of its own."""
    f = lambda th, w: _residuals(th, w, states, inputs, targets, mass, air_density)  # noqa: E731
    r = f(theta, winds)
    # Jacobians of the residual: shared (E, N, 3, 4), and each episode's own wind (E, N, 3, 3)
    j_th = jax.jacfwd(f, argnums=0)(theta, winds)
    j_w = jax.vmap(
        lambda x, u, t, w: jax.jacfwd(
            lambda we: _residuals(theta, we[None], x[None], u[None], t[None], mass, air_density)[0]
        )(w)
    )(states, inputs, targets, winds)
    a = jnp.einsum("enip,eniq->pq", j_th, j_th)  # (4, 4)
    b = jnp.einsum("enip,eniq->epq", j_th, j_w)  # (E, 4, 3)
    d = jnp.einsum("enip,eniq->epq", j_w, j_w)  # (E, 3, 3)
    g_th = -jnp.einsum("enip,eni->p", j_th, r)
    g_w = -jnp.einsum("enip,eni->ep", j_w, r)
    eye3 = jnp.eye(3, dtype=d.dtype)
    # Levenberg-Marquardt: the diagonals scaled by 1 + damping
    diag = jnp.diagonal(d, axis1=1, axis2=2)  # (E, 3)
    d = d + damping * (jax.vmap(jnp.diag)(diag) + 1e-9 * eye3[None])
    a = a + damping * (jnp.diag(jnp.diag(a)) + 1e-9 * jnp.eye(4, dtype=a.dtype))
    d_inv_bt = jnp.linalg.solve(d, jnp.swapaxes(b, 1, 2))  # (E, 3, 4)
    d_inv_g = jnp.linalg.solve(d, g_w[..., None])[..., 0]  # (E, 3)
    schur = a - jnp.einsum("epq,eqr->pr", b, d_inv_bt)
    rhs = g_th - jnp.einsum("epq,eq->p", b, d_inv_g)
    step_th = jnp.linalg.solve(schur, rhs)
    step_w = d_inv_g - jnp.einsum("eqp,p->eq", d_inv_bt, step_th)
    if winds_only:
        step_th, step_w = jnp.zeros_like(step_th), d_inv_g
    new_th, new_w = jnp.maximum(theta + step_th, _FLOOR), winds + step_w
    return new_th, new_w, jnp.mean(r**2), jnp.mean(f(new_th, new_w) ** 2)


def residual_targets(data):
    """``(states (E, N, 10), inputs (E, N, 4), targets (E, N, 3))`` of a dataset, float32:
    the targets are what the nominal model misses, ``accel`` minus its mean ``v'`` over
    each row's step; ``ValueError`` on too little or non-finite data."""
    if data.num_episodes < 1 or data.steps < 2:
        raise ValueError("identification needs at least one episode of two or more rows")
    states = jnp.asarray(data.states, jnp.float32)
    inputs = jnp.asarray(data.inputs, jnp.float32)
    targets = jnp.asarray(data.accel, jnp.float32) - _nominal_step_means(
        states, inputs, float(data.control_dt)
    )
    finite = [bool(jnp.all(jnp.isfinite(a))) for a in (targets, states, inputs)]
    if not all(finite):
        raise ValueError(
            "the dataset has non-finite states, inputs or labels: clean it before fitting"
        )
    return states, inputs, targets


def _scaled(coeffs: aero_filter.Coefficients) -> jax.Array:
    values = np.array([float(coeffs.rotor_drag), *np.asarray(coeffs.cda, dtype=float)])
    return jnp.asarray(values / _SCALE, jnp.float32)


def episode_winds(
    states, inputs, targets, coefficients: aero_filter.Coefficients, *, steps: int = 10,
    vehicle: QuadParams | None = None,
) -> jax.Array:  # fmt: skip
    """``(E, 3)`` m/s: each episode's constant wind that best explains its ``targets``
    (``residual_targets``) under the law at fixed ``coefficients`` (Gauss-Newton on the
    winds alone, from still air)."""
    vehicle = QuadParams() if vehicle is None else vehicle
    theta = _scaled(coefficients)
    winds = jnp.zeros((states.shape[0], 3), jnp.float32)
    args = (states, inputs, targets, vehicle.mass, vehicle.air_density)
    for _ in range(int(steps)):
        _, winds, _, _ = _gauss_newton_step(theta, winds, 1e-6, *args, winds_only=True)
    return winds


def identify(
    dataset, *, iterations: int = 30, vehicle: QuadParams | None = None, episodes=None,
    start: aero_filter.Coefficients | None = None,
) -> Identified:  # fmt: skip
    """The ``basic`` law's coefficients that best explain ``dataset``'s residuals (least
    squares over every row, one constant wind per episode), by damped Gauss-Newton from
    ``start`` (default: ``vehicle``'s coefficients, a typical 250-330 mm frame's) and each
    episode's wind fitted at it. Not from zero drag: there the winds have no slope (they act
    through the coefficients).
    ``vehicle`` gives the nominal mass and air density (the nominal model's vehicle by
    default); ``episodes`` restricts the fit to those episode indices."""
    vehicle = QuadParams() if vehicle is None else vehicle
    start = aero_filter.Coefficients.of_plant(vehicle) if start is None else start
    if int(iterations) != iterations or iterations < 1:
        raise ValueError(f"iterations must be a positive integer, got {iterations!r}")
    data = dataset if episodes is None else dataset.select(episodes)
    states, inputs, targets = residual_targets(data)
    theta = _scaled(start)
    winds = jnp.zeros((data.num_episodes, 3), jnp.float32)
    damping, cost = 1e-3, None
    before = float(jnp.mean(targets**2))  # what the nominal model leaves
    args = (states, inputs, targets, vehicle.mass, vehicle.air_density)
    # First each episode's wind at the starting coefficients (the joint problem is bilinear
    # in the two; from still air it finds minima where a wind is explained by drag).
    for _ in range(_WIND_STEPS):
        _, winds, _, _ = _gauss_newton_step(theta, winds, 1e-6, *args, winds_only=True)
    for _ in range(int(iterations)):
        new_th, new_w, now, after = _gauss_newton_step(theta, winds, damping, *args)
        if float(after) <= float(now):  # accept, trust more
            theta, winds, cost, damping = new_th, new_w, float(after), max(damping / 3, 1e-6)
        else:  # reject, damp more
            cost, damping = float(now), damping * 10.0
    theta = np.asarray(theta, dtype=float) * _SCALE
    return Identified(
        coefficients=aero_filter.Coefficients.of(theta[0], theta[1:]),
        winds=winds,
        rmse_before=jnp.sqrt(jnp.asarray(before)),
        rmse_after=jnp.sqrt(jnp.asarray(cost)),
        iterations=int(iterations),
    )


def provenance(record: dict) -> dict:
    """What a coefficients file keeps of a ``dataset.provenance`` record: the command, the
    dataset and its checksum (the file's own keys since it has had them)."""
    return {k: record[k] for k in ("command", "dataset", "dataset_sha256")}


def report(found: Identified, dataset=None) -> dict:
    """JSON-ready: the coefficients, the fit, and (for simulated data, whose episodes
    record their wind) how far the fitted winds are from the flown ones."""
    out = {
        **found.coefficients.describe(),
        "residual_rmse_before": float(found.rmse_before),
        "residual_rmse_after": float(found.rmse_after),
        "iterations": found.iterations,
        "episodes": int(found.winds.shape[0]),
    }
    if dataset is not None:
        out["rows"] = int(dataset.num_episodes * dataset.steps)
        out["aero"] = dataset.aero
        flown = np.asarray(dataset.episode_wind)
        if flown.shape == tuple(found.winds.shape) and np.any(flown != 0):
            err = np.asarray(found.winds) - flown
            out["wind_rmse_vs_flown"] = float(np.sqrt(np.mean(err[:, :2] ** 2)))
    return out


def read(path) -> dict:
    """A ``physics-dob.json`` file (``{}`` when absent); ``ValueError`` if unreadable."""
    path = Path(path)
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"cannot read {path}: {err}") from err


def write(path, *, identified: dict | None = None, profile: str | None = None, entry=None):
    """Merge the identified coefficients, or one sensing profile's tuned settings, into
    the ``physics-dob.json`` at ``path`` (atomic; the other parts are kept)."""
    path = Path(path)
    current = read(path) or {"format": FORMAT, "profiles": {}}
    if identified is not None:
        current["identified"] = identified
    if profile is not None:
        if profile not in defaults.SENSING_PROFILES:
            raise ValueError(f"unknown sensing profile {profile!r}")
        current.setdefault("profiles", {})[profile] = entry
    path.parent.mkdir(parents=True, exist_ok=True)
    io_lib.write_text(str(path), json.dumps(current, indent=1, sort_keys=True) + "\n")
    return path
