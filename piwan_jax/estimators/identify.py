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
(``settings_files.physics_file``), with the command and the dataset's checksum; the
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
# A further term is kept when leaving it out raises the held-out mean squared residual by
# more than this fraction of the nominal model's (what the data hold to be explained).
# Measured (docs/results.md): on the simulated plants' training data a term the law lacks
# explains at most 8e-5 of it (the thrust gain, mimicking some of the rotors' lag); the terms
# the ``full`` law has, and those Neural-Fly's flights keep, 1.8e-3 to 5.5e-3; the mark
# sits between, in ratio.
TERM_GAIN = 3e-4


@struct.dataclass
class Identified:
    """What ``identify`` found."""

    coefficients: aero_filter.Coefficients
    winds: jax.Array  # (E, 3) m/s, each episode's wind (the nuisance parameters)
    rmse_before: jax.Array  # () m/s^2, the residual the nominal model leaves (per component)
    rmse_after: jax.Array  # () m/s^2, what the fitted law leaves
    iterations: int = struct.field(pytree_node=False, default=0)
    # each tested further term: its fit with every candidate, its standard error, the
    # held-out test and whether it was kept (``identify``)
    terms: dict = struct.field(pytree_node=False, default_factory=dict)


def _scale(structured: bool) -> np.ndarray:
    """The unknowns' units: the four drags', then (``structured``) the further terms'."""
    return np.concatenate([_SCALE, aero_filter.TERM_SCALE]) if structured else _SCALE


def _mask(terms) -> jax.Array:
    """``(3,)`` 1 at the further terms ``terms`` (indices into ``aero_filter.TERMS``) fitted,
    0 at those held at zero: traced, so every subset shares one graph."""
    return jnp.zeros(len(aero_filter.TERMS), jnp.float32).at[jnp.asarray(terms, int)].set(1.0)


def _residuals(theta, winds, states, inputs, targets, mass, air_density, mask=None):
    """``(E, N, 3)``: targets minus the law at scaled coefficients ``theta``: the drags
    ``(4,)``, then with ``mask`` ``(3,)`` the further terms (those masked out held at 0)."""
    c = theta * jnp.asarray(_scale(mask is not None), theta.dtype)
    extra = None if mask is None else c[4:] * mask.astype(theta.dtype)

    def one(x, u, w):
        return aero_filter.drag_accel(x, u, w, mass * c[0], c[1:4], mass, air_density, extra)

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
    theta, winds, damping, states, inputs, targets, mass, air_density, winds_only=False,
    mask=None,
):  # fmt: skip
    """One damped Gauss-Newton step on ``(theta, winds)``, the winds eliminated first
    (``winds_only``: on each episode's wind alone, ``theta`` held). The drags stay above a
    twentieth of the default vehicle's (a drag law with negative parasitic drag has minima
    of its own); the further terms (``mask``) are signed, a masked-out one does not move.
    Also returns the undamped reduced normal matrix of ``theta`` (its inverse times the
    residual's variance is the estimate's covariance)."""
    f = lambda th, w: _residuals(th, w, states, inputs, targets, mass, air_density, mask)  # noqa: E731
    r = f(theta, winds)
    # Jacobians of the residual: shared (E, N, 3, P), and each episode's own wind (E, N, 3, 3)
    j_th = jax.jacfwd(f, argnums=0)(theta, winds)
    j_w = jax.vmap(
        lambda x, u, t, w: jax.jacfwd(
            lambda we: _residuals(
                theta, we[None], x[None], u[None], t[None], mass, air_density, mask
            )[0]
        )(w)
    )(states, inputs, targets, winds)
    a = jnp.einsum("enip,eniq->pq", j_th, j_th)  # (P, P)
    if mask is not None:  # a term held at zero: a unit diagonal, a zero step
        a = a + jnp.diag(jnp.concatenate([jnp.zeros(4, a.dtype), 1.0 - mask.astype(a.dtype)]))
    b = jnp.einsum("enip,eniq->epq", j_th, j_w)  # (E, P, 3)
    d = jnp.einsum("enip,eniq->epq", j_w, j_w)  # (E, 3, 3)
    g_th = -jnp.einsum("enip,eni->p", j_th, r)
    g_w = -jnp.einsum("enip,eni->ep", j_w, r)
    eye3 = jnp.eye(3, dtype=d.dtype)
    reduced = jnp.linalg.solve(d + 1e-9 * eye3[None], jnp.swapaxes(b, 1, 2))
    information = a - jnp.einsum("epq,eqr->pr", b, reduced)
    # Levenberg-Marquardt: the diagonals scaled by 1 + damping
    diag = jnp.diagonal(d, axis1=1, axis2=2)  # (E, 3)
    d = d + damping * (jax.vmap(jnp.diag)(diag) + 1e-9 * eye3[None])
    n = a.shape[0]
    a = a + damping * (jnp.diag(jnp.diag(a)) + 1e-9 * jnp.eye(n, dtype=a.dtype))
    d_inv_bt = jnp.linalg.solve(d, jnp.swapaxes(b, 1, 2))  # (E, 3, P)
    d_inv_g = jnp.linalg.solve(d, g_w[..., None])[..., 0]  # (E, 3)
    schur = a - jnp.einsum("epq,eqr->pr", b, d_inv_bt)
    rhs = g_th - jnp.einsum("epq,eq->p", b, d_inv_g)
    step_th = jnp.linalg.solve(schur, rhs)
    step_w = d_inv_g - jnp.einsum("eqp,p->eq", d_inv_bt, step_th)
    if winds_only:
        step_th, step_w = jnp.zeros_like(step_th), d_inv_g
    new_th = theta + step_th
    new_th, new_w = new_th.at[:4].set(jnp.maximum(new_th[:4], _FLOOR)), winds + step_w
    return new_th, new_w, jnp.mean(r**2), jnp.mean(f(new_th, new_w) ** 2), information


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


def _scaled(coeffs: aero_filter.Coefficients, structured: bool = False) -> jax.Array:
    values = [float(coeffs.rotor_drag), *np.asarray(coeffs.cda, dtype=float)]
    if structured:
        given = coeffs.terms
        values += [0.0] * len(aero_filter.TERMS) if given is None else list(np.asarray(given))
    return jnp.asarray(np.asarray(values) / _scale(structured), jnp.float32)


def _coefficients(theta, terms: tuple[int, ...]) -> aero_filter.Coefficients:
    """The coefficients at ``theta``, with the further terms ``terms`` only."""
    c = np.asarray(theta, dtype=float) * _scale(len(theta) > 4)
    names = {aero_filter.TERMS[i]: float(c[4 + i]) for i in terms}
    return aero_filter.Coefficients.of(c[0], c[1:4], names)


def _winds(theta, winds, args, steps: int, mask=None):
    """``(winds (E, 3), mean squared residual at them)``: Gauss-Newton on the winds alone."""
    cost = None
    for _ in range(int(steps)):
        _, winds, _, cost, _ = _gauss_newton_step(
            theta, winds, 1e-6, *args, winds_only=True, mask=mask
        )
    return winds, cost


def episode_winds(
    states, inputs, targets, coefficients: aero_filter.Coefficients, *, steps: int = 10,
    vehicle: QuadParams | None = None,
) -> jax.Array:  # fmt: skip
    """``(E, 3)`` m/s: each episode's constant wind that best explains its ``targets``
    (``residual_targets``) under the law at fixed ``coefficients`` (Gauss-Newton on the
    winds alone, from still air)."""
    vehicle = QuadParams() if vehicle is None else vehicle
    structured = coefficients.terms is not None
    mask = _mask(range(len(aero_filter.TERMS))) if structured else None
    winds = jnp.zeros((states.shape[0], 3), jnp.float32)
    args = (states, inputs, targets, vehicle.mass, vehicle.air_density)
    return _winds(_scaled(coefficients, structured), winds, args, steps, mask)[0]


def _fit(args, theta, episodes: int, iterations: int, mask=None):
    """``(theta, winds, cost, information)``: damped Gauss-Newton from ``theta`` and each
    episode's wind fitted at it first (the joint problem is bilinear in the two; from still
    air it finds minima where a wind is explained by drag)."""
    winds = _winds(theta, jnp.zeros((episodes, 3), jnp.float32), args, _WIND_STEPS, mask)[0]
    damping, cost, information = 1e-3, None, None
    for _ in range(int(iterations)):
        new_th, new_w, now, after, info = _gauss_newton_step(
            theta, winds, damping, *args, mask=mask
        )
        information = info
        if float(after) <= float(now):  # accept, trust more
            theta, winds, cost, damping = new_th, new_w, float(after), max(damping / 3, 1e-6)
        else:  # reject, damp more
            cost, damping = float(now), damping * 10.0
    return theta, winds, cost, information


def _folds(data) -> np.ndarray:
    """``(E,)`` 0 or 1: two halves of the episodes for the held-out test, whole flights (or
    trajectories: the episodes' names) on one side, alternating in name order; by episode
    where every episode has the same name."""
    names = list(data.names) if len(data.names) == data.num_episodes else []
    groups = sorted(set(names))
    if len(groups) < 2:
        return np.arange(data.num_episodes) % 2
    return np.array([groups.index(n) % 2 for n in names])


def _heldout(args, fold, start, iterations: int, terms) -> float:
    """The mean squared residual on each half of the episodes under the coefficients (with
    the further terms ``terms``) fitted on the other, each held-out episode's wind fitted at
    them (a nuisance, as in the fit), over both halves."""
    states, inputs, targets, mass, air_density = args
    mask = _mask(terms)
    total, count = 0.0, 0
    for side in (0, 1):
        fit_idx, test_idx = np.flatnonzero(fold != side), np.flatnonzero(fold == side)
        part = lambda idx: (states[idx], inputs[idx], targets[idx], mass, air_density)  # noqa: E731
        theta = _fit(part(fit_idx), _scaled(start, True), len(fit_idx), iterations, mask)[0]
        test = part(test_idx)
        start_w = jnp.zeros((len(test_idx), 3), jnp.float32)
        _, cost = _winds(theta, start_w, test, 10, mask)  # the last step's, at its winds
        size = int(test[2].size)
        total, count = total + float(cost) * size, count + size
    return total / count


def identify(
    dataset, *, iterations: int = 30, vehicle: QuadParams | None = None, episodes=None,
    start: aero_filter.Coefficients | None = None, terms=aero_filter.TERMS,
) -> Identified:  # fmt: skip
    """The law's coefficients that best explain ``dataset``'s residuals (least squares over
    every row, one constant wind per episode), by damped Gauss-Newton from ``start``
    (default: ``vehicle``'s coefficients, a typical 250-330 mm frame's) and each episode's
    wind fitted at it. Not from zero drag: there the winds have no slope (they act through
    the coefficients).

    ``terms``: the further terms of the structure to test (``aero_filter.TERMS``; ``()``:
    ``basic``'s two drags alone). Each is kept only where a held-out fit says the data
    excite it: with every candidate fitted on one half of the episodes (``_folds``: whole
    flights or trajectories) and scored on the other, both ways, a term stays if leaving
    it out raises the held-out mean squared residual by more than ``TERM_GAIN`` of the
    nominal model's; the others
    stay at their prior, zero (with none kept the fit is exactly the two drags'), and
    ``Identified.terms`` reports the test.
    ``vehicle`` gives the nominal mass and air density (the nominal model's vehicle by
    default); ``episodes`` restricts the fit to those episode indices."""
    vehicle = QuadParams() if vehicle is None else vehicle
    start = aero_filter.Coefficients.of_plant(vehicle) if start is None else start
    if int(iterations) != iterations or iterations < 1:
        raise ValueError(f"iterations must be a positive integer, got {iterations!r}")
    unknown = sorted(set(terms) - set(aero_filter.TERMS))
    if unknown:
        choose = ", ".join(aero_filter.TERMS)
        raise ValueError(f"unknown structure terms {unknown}: choose of {choose}")
    data = dataset if episodes is None else dataset.select(episodes)
    states, inputs, targets = residual_targets(data)
    before = float(jnp.mean(targets**2))  # what the nominal model leaves
    args = (states, inputs, targets, vehicle.mass, vehicle.air_density)
    candidates = tuple(i for i, t in enumerate(aero_filter.TERMS) if t in terms)
    kept, tests = _select(data, args, start, iterations, candidates)
    mask = _mask(kept) if kept else None
    theta0 = _scaled(start, bool(kept))
    theta, winds, cost, _ = _fit(args, theta0, data.num_episodes, iterations, mask)
    return Identified(
        coefficients=_coefficients(theta, kept),
        winds=winds,
        rmse_before=jnp.sqrt(jnp.asarray(before)),
        rmse_after=jnp.sqrt(jnp.asarray(cost)),
        iterations=int(iterations),
        terms=tests,
    )


def _select(data, args, start, iterations: int, candidates: tuple[int, ...]):
    """``(kept term indices, {name: test record})``: the held-out test of ``identify``, and
    each candidate's value and standard error with every candidate fitted on all episodes."""
    if not candidates:
        return (), {}
    if data.num_episodes < 2:
        why = "one episode: no held-out half to test on"
        return (), {aero_filter.TERMS[i]: {"kept": False, "why": why} for i in candidates}
    nominal = float(jnp.mean(args[2] ** 2))  # the nominal model's mean squared residual
    fold = _folds(data)
    every = _heldout(args, fold, start, iterations, candidates)
    theta, _, cost, information = _fit(
        args, _scaled(start, True), data.num_episodes, iterations, _mask(candidates)
    )
    # the Gauss-Newton covariance: the residual's variance times the inverse information
    cov = cost * np.linalg.inv(np.asarray(information, dtype=float))
    scale = _scale(True)
    kept, tests = [], {}
    for i in candidates:
        without = tuple(c for c in candidates if c != i)
        gain = (_heldout(args, fold, start, iterations, without) - every) / nominal
        name = aero_filter.TERMS[i]
        tests[name] = {
            "fitted": float(theta[4 + i]) * scale[4 + i],
            "std": float(np.sqrt(max(cov[4 + i, 4 + i], 0.0))) * scale[4 + i],
            # the held-out mean squared residual's rise without the term, as a fraction of
            # the nominal model's
            "heldout_gain": gain,
            "kept": bool(gain > TERM_GAIN),
        }
        if gain > TERM_GAIN:
            kept.append(i)
    return tuple(kept), tests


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
    if found.terms:
        out["structure"] = found.terms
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


def structure_markdown(record: dict) -> str:
    """The held-out test of the structure's further terms in an ``identify`` record
    (``report``'s ``structure``): each term fitted with every candidate, its standard error,
    what leaving it out costs on the held-out half, and the value it is flown with."""
    tests = record.get("structure") or {}
    kept = record.get("terms") or {}
    lines = [
        "| term | unit | fitted with all | std | held-out gain | kept | flown with |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, t in tests.items():
        if "fitted" not in t:
            lines.append(f"| {name} | {aero_filter.TERM_UNITS[name]} | - | - | - | no | 0 |")
            continue
        flown = f"{kept[name]:.4g}" if name in kept else "0 (prior)"
        lines.append(
            f"| {name} | {aero_filter.TERM_UNITS[name]} | {t['fitted']:.4g} | {t['std']:.2g} | "
            f"{t['heldout_gain']:.2e} | {'yes' if t['kept'] else 'no'} | {flown} |"
        )
    return "\n".join(lines)
