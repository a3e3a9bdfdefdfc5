"""A global search of the MPC weights: a log-scale grid on the training cells, scored for
tracking and for robustness, before any gradient step.

Gradient tuning (``learn.tuning``) starts at the paper's weights and takes local steps; with
the actuator model the MPC can afford a far smaller input weight, a region those steps never
reach (issue 61). ``search`` flies every candidate of a ``Grid`` (scales on the paper's ``R``
and on ``Q``'s position and velocity entries) over the same cells, in one compiled graph (the
weights are traced), and scores each: the mean tracking RMSE, the largest position error,
how often an input sits on its bound, and whether any episode diverged. ``choose`` picks the
lowest RMSE among the candidates that hold (no divergence, the bounds not ridden), so a weight
that wins on RMSE by riding the bounds is not chosen. A choice on the grid's edge says the best
lies beyond it: ``extend`` flies the choice's neighbours (one step along each axis, both ways)
that were not flown, and goes on from the new choice until every neighbour of it has been
flown (or its rounds run out); the gradient tuning then starts there
(``tuning.tune(..., start=)``).

The training cells all start on their reference, in ``mocap``, at the nominal mass; weights
chosen on them alone won there and lost off them (a start 0.37 m off the reference, the
``onboard`` profile, a payload). ``robust_choice`` therefore reads the candidates again in the
order of their training RMSE and keeps the first that also flies the robustness cells (four
perturbations of the training cells, ``ROBUST_GROUPS``) no worse, group by group, than the
weights of before did.
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

from piwan_jax.control import mpc as mpc_lib
from piwan_jax.model import nominal

# On the paper's weights, log-spaced. A first grid of R 1 to 1/100 and Q's position and
# velocity scales 0.5 to 2 put every family's choice on an edge (R x 1/100 with the
# actuator model, R x 1 without; position x 2, velocity x 0.5), so the grid reaches past them.
R_SCALES = (3.0, 1.0, 0.3, 0.1, 0.03, 0.01, 0.003)  # on R
POSITION_SCALES = (0.5, 1.0, 2.0, 4.0, 8.0)  # on Q's position entries
VELOCITY_SCALES = (0.25, 0.5, 1.0, 2.0)  # on Q's velocity entries
DIVERGED_ERROR = 2.0  # m: a candidate with an episode further off than this diverged
# The largest fraction of steps with an input on its bound that holds. At 5 % the held
# family's choice with the actuator model (4.5 % on the training cells) lost every episode
# at 7 m/s under ``full``; the choices at 1 % hold there, within 0.0002 m on the cells.
SATURATED_MAX = 0.01
BOUND_MARGIN = 0.01  # an input within 1 % of its range of a bound is on it
# ``extend``'s steps: about the grid's own spacing along R (3 to 3.3) and along Q (2)
STEPS = {"r": 3.0, "position": 2.0, "velocity": 2.0}
SAME = 0.2  # a candidate within 20 % of a flown one on every axis counts as flown
SCALE_LIMIT = 1000.0  # scales stay within 1/1000 .. 1000 (the tuning's e^+-7 clip holds them)
# The robustness cells: perturbations of the training cells (their trajectories and winds),
# each a group whose mean RMSE a robust candidate must not make worse than today's weights.
ROBUST_OFFSET = (0.3, 0.2, -0.1)  # m, the start's offset from the reference (0.37 m)
ROBUST_PAYLOAD = 1.2  # mass and inertia over the nominal
# A light vehicle: the thrust moves it 1/0.6 = 1.67x as far as the MPC models, a gain margin
# of 4.4 dB that a stiff design must keep. Added after the stress sweep lost light vehicles
# in strong winds at weights the other groups had passed (docs/results.md).
ROBUST_LIGHT = 0.6
ROBUST_GROUPS = {  # in the order they are flown: the one most often lost first
    "offset": "mocap, every training cell started 0.37 m off its reference",
    "light": "mocap, every training cell at 0.6 x the mass",
    "onboard": "the onboard profile (its rates, delay and noise, seed 0) on every training cell",
    "payload": "mocap, every training cell at 1.2 x the mass",
}


@dataclasses.dataclass(frozen=True)
class Grid:
    """The candidates: every combination of the scales, on the paper's weights."""

    r_scales: tuple[float, ...] = R_SCALES
    position_scales: tuple[float, ...] = POSITION_SCALES
    velocity_scales: tuple[float, ...] = VELOCITY_SCALES

    def __post_init__(self):
        for name in ("r_scales", "position_scales", "velocity_scales"):
            values = tuple(float(v) for v in getattr(self, name))
            if not values or not all(np.isfinite(v) and v > 0 for v in values):
                raise ValueError(f"{name} must be positive numbers, got {values!r}")
            object.__setattr__(self, name, values)

    def candidates(self) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
        """``[(q_scale (10,), r_scale (4,))]``: ``Weights.scaled``'s arguments."""
        return [
            candidate(r, p, v)
            for r, p, v in itertools.product(
                self.r_scales, self.position_scales, self.velocity_scales
            )
        ]


def candidate(r: float, position: float, velocity: float) -> tuple[tuple, tuple]:
    """``(q_scale (10,), r_scale (4,))`` of one point: ``R`` scaled by ``r``, ``Q``'s position
    entries by ``position`` and its velocity entries by ``velocity``."""
    q = np.ones(10)
    q[nominal.POS] = position
    q[nominal.VEL] = velocity
    return tuple(float(x) for x in q), (float(r),) * 4


def point(row: dict) -> tuple[float, float, float]:
    """``(r, position, velocity)``: the three scales of a row (of ``search``)."""
    q = row["q_scale"]
    return float(row["r_scale"][0]), float(q[nominal.POS][0]), float(q[nominal.VEL][0])


def saturated_fraction(inputs: np.ndarray, bounds: mpc_lib.Bounds) -> float:
    """The fraction of steps ``(..., N, 4)`` at which any input is within ``BOUND_MARGIN`` of
    its range of a bound."""
    low, high = np.asarray(bounds.lower), np.asarray(bounds.upper)
    margin = BOUND_MARGIN * (high - low)
    on = (inputs <= low + margin) | (inputs >= high - margin)
    return float(np.mean(np.any(on, axis=-1)))


def score(result, bounds: mpc_lib.Bounds) -> dict:
    """What a candidate's flights say (``result`` a batch ``FlightResult``): its mean RMSE,
    the largest position error, the saturated fraction, whether it holds."""
    rmse = np.asarray(result.rmse)
    max_error = np.asarray(result.max_error)
    finite = bool(np.all(np.isfinite(np.asarray(result.states))))
    diverged = (not finite) or bool(np.any(~(max_error <= DIVERGED_ERROR)))
    saturated = saturated_fraction(np.asarray(result.inputs), bounds)
    return {
        "rmse": float(np.mean(rmse)) if finite else float("inf"),
        "max_error": float(np.max(max_error)) if finite else float("inf"),
        "saturated_fraction": saturated,
        "fallbacks": int(np.sum(np.asarray(result.fallbacks))),
        "diverged": diverged,
        "holds": (not diverged) and saturated <= SATURATED_MAX,
    }


def search(fly, grid: Grid, bounds: mpc_lib.Bounds) -> list[dict]:
    """Every candidate of ``grid`` flown by ``fly(weights) -> FlightResult`` (the same cells
    each time), scored: one row per candidate, in the grid's order."""
    return fly_each(fly, grid.candidates(), bounds)


def held_again(row: dict) -> dict:
    """``row`` (``score``'s) with ``holds`` read again at today's ``SATURATED_MAX``."""
    return {**row, "holds": (not row["diverged"]) and row["saturated_fraction"] <= SATURATED_MAX}


def fly_each(fly, candidates, bounds: mpc_lib.Bounds) -> list[dict]:
    """``candidates`` (``[(q_scale, r_scale)]``) flown by ``fly`` and scored, in order."""
    rows = []
    for q, r in candidates:
        result = fly(mpc_lib.Weights.scaled(np.asarray(q), np.asarray(r)))
        rows.append({"q_scale": list(q), "r_scale": list(r), **score(result, bounds)})
    return rows


def unflown_neighbours(rows: list[dict], row: dict) -> list[tuple[tuple, tuple]]:
    """The points one ``STEPS`` step from ``row`` along any of the three axes, either way
    (the 26 of its 3 x 3 x 3 block), that no row of ``rows`` has flown (within ``SAME``) and
    that stay within ``SCALE_LIMIT``."""
    here = np.log(point(row))
    steps = np.log([STEPS["r"], STEPS["position"], STEPS["velocity"]])
    flown = np.log([point(r) for r in rows])  # (M, 3)
    out = []
    for offset in itertools.product((-1, 0, 1), repeat=3):
        if offset == (0, 0, 0):
            continue
        there = here + np.asarray(offset) * steps
        if np.any(np.abs(there) > np.log(SCALE_LIMIT)):
            continue
        if np.any(np.all(np.abs(flown - there) <= np.log1p(SAME), axis=1)):
            continue
        out.append(candidate(*np.exp(there)))
    return out


def extend(fly, rows: list[dict], bounds: mpc_lib.Bounds, rounds: int = 4) -> tuple[list, int]:
    """``rows`` with the chosen row's unflown neighbours flown, from each new choice in turn,
    until every neighbour of the choice has been flown or ``rounds`` rounds ran: ``(rows, the
    rounds run)``. A ``ValueError`` (``choose``'s) when nothing of ``rows`` holds."""
    rows = list(rows)
    for done in range(rounds):
        new = unflown_neighbours(rows, choose(rows))
        if not new:
            return rows, done
        rows += fly_each(fly, new, bounds)
    return rows, rounds


def settled(rows: list[dict]) -> bool:
    """Whether every neighbour of ``rows``' choice was flown: the choice is interior."""
    return not unflown_neighbours(rows, choose(rows))


def choose(rows: list[dict]) -> dict:
    """The lowest-RMSE row that holds; a ``ValueError`` when none does."""
    held = [row for row in rows if row["holds"]]
    if not held:
        raise ValueError(
            "no candidate of the grid holds (every one diverged or rode its bounds): widen "
            "the grid towards the paper's weights"
        )
    return min(held, key=lambda row: row["rmse"])


def kept(entry: dict) -> dict | None:
    """What a family flies after its search (``entry`` with ``choice`` and, where tuned,
    ``tuned``): where the robustness cells were read (``robust`` in ``entry``) their choice
    (``None`` when no candidate read held there); else the tuned point where it holds and
    flies the training cells no worse than the grid's choice (the rule ``tune_weights``
    keeps learned weights by), else the choice; ``None`` when nothing held."""
    if "robust" in entry:
        return entry["robust"]["choice"]
    choice, tuned = entry.get("choice"), entry.get("tuned")
    if tuned is not None and tuned["holds"] and (choice is None or tuned["rmse"] <= choice["rmse"]):
        return tuned
    return choice


def robust_holds(groups: dict, baseline: dict) -> bool:
    """Whether a candidate's robustness scores (``{group: score}``) diverge in no group of
    ``baseline`` (today's weights' scores on the same groups) and fly each no worse. The
    bounds are not counted here: a perturbed vehicle on its rate bounds is at its own
    limits (today's weights ride them at 0.6 x the mass too), not winning on the bounds."""
    return all(
        g in groups and not groups[g]["diverged"] and groups[g]["rmse"] <= baseline[g]["rmse"]
        for g in baseline
    )


def robust_choice(rows: list[dict], fly_group, baseline: dict, top: int | None = None):
    """The first of ``rows``' holding candidates (the ``top`` best, all by default), in the
    order of their training RMSE, that ``robust_holds`` against ``baseline``:
    ``(the row or None, the rows read, each with the groups it flew)``.
    ``fly_group(weights, group) -> score`` flies one group; a candidate's groups are flown in
    ``baseline``'s order and its reading stops at the first it loses, so a weight that loses
    the first group costs one group's flights."""
    ranked = sorted((row for row in rows if row["holds"]), key=lambda row: row["rmse"])
    checked = []
    for row in ranked[:top]:
        weights = mpc_lib.Weights.scaled(np.asarray(row["q_scale"]), np.asarray(row["r_scale"]))
        groups = {}
        for group in baseline:
            groups[group] = fly_group(weights, group)
            if not robust_holds({group: groups[group]}, {group: baseline[group]}):
                break
        ok = robust_holds(groups, baseline)
        checked.append({**row, "robust": groups, "robust_holds": ok})
        if ok:
            return checked[-1], checked
    return None, checked
