"""The MPC weights searched globally per controller family, with the actuator model off and on.

    python experiments/search_weights.py --json [--out docs/records/weight_search.json]

For each family (``held`` on DOB-MPC, ``physics`` on physics-dob, ``oracle``) and each setting
of the actuator model, flies every candidate of ``learn.weight_search.Grid`` (scales on the
paper's ``R`` from 3 to 1/300 and on ``Q``'s position and velocity entries) over the training
cells (``tune_weights.py``'s: the five training trajectories in three training-grid winds,
20 s, twin, PID, ``mocap``), and scores each for tracking (mean RMSE) and robustness (the
largest position error, the fraction of steps with an input on its bound, divergence); the
shipped weights (``weights.json``) are scored beside them. ``choose`` takes the lowest RMSE
that holds; ``--tune-steps N`` then runs the gradient tuning from it and scores that too.
``--robust`` then reads the holding candidates again, best training RMSE first, on the
robustness cells (``weight_search.ROBUST_GROUPS``: the training cells started 0.37 m off
their reference, at 0.6 x the mass, under the ``onboard`` profile, and at 1.2 x the mass)
and keeps the first that flies each group no worse than the controller's weights of before
with the actuator model off; where none does, the family keeps its weights of before.
Then each controller of ``--compare`` flies the same cells on each law of ``--compare-aero``
at its family's searched weights, the actuator model off and on, beside what it flies today
(the shipped weights, the model off). Nothing is written to the checkpoints: what the choice
changes is issue 61's to ship. The record carries the docs' tables (``columns``/``rows``,
``compare_table``).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import jax
import numpy as np

import piwan_jax as pw
from piwan_jax.base import defaults, io
from piwan_jax.control import controllers, registry, settings_files
from piwan_jax.learn import tuning, weight_search
from piwan_jax.model import trajectories

FAMILIES = {"held": "dob", "physics": "physics-dob", "oracle": "oracle"}  # searched on
EVAL_WINDS = ((2.0, -3.0), (4.0, 0.0), (6.0, 3.0))  # tune_weights.py's training cells
# searched on its own: its adapted estimate does not hold at the held family's small R
OWN = ("pi-wan-adaptive",)
COMPARE = ("dob", "physics-dob", "pi-wan-physics", "pi-wan-adaptive", "oracle")


def _scales(row: dict) -> str:
    q, r = row["q_scale"], row["r_scale"]
    return f"R x {r[0]:g}, pos x {q[0]:g}, vel x {q[7]:g}"


def _scored(row: dict | None) -> str:
    if row is None:
        return "none holds"
    held = "" if row["holds"] else " (does not hold)"
    return f"{row['rmse']:.4f} / {row['max_error']:.3f} / {row['saturated_fraction']:.1%}{held}"


def tables(record: dict) -> dict:
    """The docs' two tables of a search record: per family and setting the shipped weights,
    the grid's choice and the tuned point with their scores (``columns``/``rows``), and each
    controller at its family's searched weights against today's default
    (``compare_table``)."""
    out = {
        "columns": ["searched (on)", "actuator model", "shipped: RMSE [m] / max [m] / "
                    "saturated", "choice", "its scores", "tuned from it", "held / flown",
                    "choice interior", "robust: offset / light / onboard / payload [m]", "flies"],
        "rows": [],
    }  # fmt: skip
    searched = [(f"{k} ({FAMILIES.get(k, k)})", v) for k, v in record["families"].items()]
    searched += [(f"{k} (its own)", v) for k, v in record.get("own", {}).items()]
    for label, entries in searched:
        for setting, e in entries.items():
            choice = e.get("choice")
            tuned = e.get("tuned")
            n_grid = len(e["rows"]) - e.get("extended_points", 0)
            out["rows"].append([
                label, setting, _scored(e.get("shipped")),
                "none" if choice is None else _scales(choice), _scored(choice),
                "not run" if tuned is None else f"{_scales(tuned)}: {_scored(tuned)}",
                f"{sum(r['holds'] for r in e['rows'])} / {n_grid} + {len(e['rows']) - n_grid}",
                {True: "yes", False: "no (rounds ran out)"}.get(e.get("settled"), "not extended"),
                _robust(e), _flies(e),
            ])  # fmt: skip
    compare = {
        "columns": ["aero", "controller", "before (tuned weights, off) [m]",
                    "searched, off [m]", "searched, on [m]", "on / before", "better"],
        "rows": [],
    }  # fmt: skip
    for aero, rows in record.get("compare", {}).items():
        for name, row in rows.items():
            on, off = row.get("on"), row.get("off")
            kept_before = (
                aero != record["aero"] and on is not None and off is not None
                and not (on["holds"] or off["holds"]) and row["today"]["holds"]
            )  # fmt: skip
            compare["rows"].append([
                aero, name, f"{row['today']['rmse']:.4f}", _said(off), _said(on),
                "-" if on is None else f"{on['rmse'] / row['today']['rmse']:.2f}",
                "off, at the weights of before" if kept_before
                else "-" if on is None or off is None else better(row),
            ])  # fmt: skip
    return {**out, "compare_table": compare}


def _groups(groups: dict) -> str:
    return " / ".join(
        f"{groups[g]['rmse']:.4f}" + ("!" if groups[g]["diverged"] else "")
        for g in weight_search.ROBUST_GROUPS
        if g in groups
    )


def _robust(entry: dict) -> str:
    """The robustness cells' reading of an entry: today's weights' groups, then the choice's
    (or how many were read and none held); ``!`` marks a group that does not hold."""
    robust = entry.get("robust")
    if robust is None:
        return "not read"
    today = f"today {_groups(robust['baseline']['groups'])}"
    pick = robust["choice"]
    if pick is None:
        return f"{today}; none of {len(robust['checked'])} read holds"
    rank = next(i for i, row in enumerate(robust["checked"]) if row["robust_holds"]) + 1
    return (
        f"{today}; {_scales(pick)} (#{rank}, training {pick['rmse']:.4f}) {_groups(pick['robust'])}"
    )


def _flies(entry: dict) -> str:
    pick = weight_search.kept(entry)
    if "robust" in entry:
        return "today's (none robust)" if pick is None else "the robust choice"
    return "tuned" if pick is not None and pick is entry.get("tuned") else "choice"


def _said(row: dict | None) -> str:
    if row is None:
        return "-"
    return f"{row['rmse']:.4f}" + ("" if row["holds"] else " (does not hold)")


def better(row: dict) -> str:
    """``"on"`` where the actuator model flies a compared row no worse and holds, else
    ``"off"`` (both at their searched weights)."""
    on, off = row["on"], row["off"]
    return "on" if on["holds"] and on["rmse"] <= off["rmse"] else "off"


def _searched_entry(name: str, entry: dict, command: str) -> dict | None:
    """A search's entry in ``weights.json``: the point it keeps (``weight_search.kept``)
    as ``params``, with how it was found; ``None`` when nothing held."""
    pick = weight_search.kept(entry)
    if pick is None:
        return None
    brief = ("q_scale", "r_scale", "rmse", "max_error", "saturated_fraction")
    out = {
        "tuned_on": name,
        "params": {"q_scale": pick["q_scale"], "r_scale": pick["r_scale"]},
        "kept": (
            "robust" if "robust" in entry else "tuned" if pick is entry.get("tuned") else "choice"
        ),
        "choice": {k: entry["choice"][k] for k in brief},
        "rmse_training_before_after": [
            entry["shipped"]["rmse"] if "shipped" in entry else None,
            pick["rmse"],
        ],
        "searched_points": len(entry["rows"]),
        "command": command,
    }
    if "robust" in entry:
        reading = entry["robust"]
        out["robust"] = {
            "read": len(reading["checked"]),
            "groups": {g: v["rmse"] for g, v in pick["robust"].items()},
            "today": {g: v["rmse"] for g, v in reading["baseline"]["groups"].items()},
        }
    return out


def weights_file(record: dict, current: dict) -> dict:
    """``weights.json``'s record (``current``: what the file holds) with every search's kept
    point and, per law compared, each compared controller's better actuator-model setting at
    its searched weights. A law's table is replaced whole: a controller not compared there
    has no entry, so ``"best"`` flies it off (its old entry measured other weights)."""
    out = {**current, "families": dict(current.get("families", {}))}
    out["controllers"] = dict(current.get("controllers", {}))
    for part, names in (("families", FAMILIES), ("own", None)):
        for key, entries in record.get(part, {}).items():
            name = names[key] if names else key
            target = out["families" if names else "controllers"]
            target[key] = dict(target.get(key, {}))
            for setting, entry in entries.items():
                written = _searched_entry(name, entry, record["command"])
                if written is not None:
                    target[key][setting] = written
    tables_now = dict(current.get("actuator_model", {}))
    out["laws"] = {}
    for aero, rows in record.get("compare", {}).items():
        table = {}
        for name, row in rows.items():
            if row.get("off") is None or row.get("on") is None:
                continue
            off, on = row["off"]["rmse"], row["on"]["rmse"]
            before = _before(record, name) if aero != record["aero"] else None
            if not (row["off"]["holds"] or row["on"]["holds"]) and before is not None:
                # neither setting holds on this law at the weights searched on the basic
                # plant, and the weights of before did: the law keeps those for it, off
                if row["today"]["holds"]:
                    out["laws"].setdefault(aero, {})[name] = {"off": {
                        "params": before, "why": "no searched weight held on this law",
                        "command": record["command"],
                    }}  # fmt: skip
                    off = row["today"]["rmse"]
            table[name] = {
                "off": off, "on": on, "best": better(row), "today": row["today"]["rmse"],
                "command": record["command"],
            }  # fmt: skip
        tables_now[aero] = table
    out["actuator_model"] = tables_now
    out["actuator_model_no_worse_for_all"] = {
        aero: all(r["on"] <= r["off"] for r in rows.values()) for aero, rows in tables_now.items()
    }
    out.update(cells=record["cells"], sensing=record["sensing"], backend="jax")
    out["rate_loop"] = record.get("rate_loop", "pid")  # a record from before it was kept: pid
    out["machine"] = record["machine"]
    return out


def _before(record: dict, name: str) -> dict | None:
    """The weights ``name`` flew before the search, off (its search entry's ``shipped``)."""
    entry = record.get("own", {}).get(name) or record["families"].get(registry.term_of(name))
    shipped = (entry or {}).get("off", {}).get("shipped")
    if shipped is None:
        return None
    return {"q_scale": shipped["q_scale"], "r_scale": shipped["r_scale"]}


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(",") if v)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--families", default=",".join(FAMILIES))
    parser.add_argument("--settings", default="off,on", help="actuator model: off, on")
    parser.add_argument("--r-scales", type=_floats, default=weight_search.R_SCALES)
    parser.add_argument("--position-scales", type=_floats, default=weight_search.POSITION_SCALES)
    parser.add_argument("--velocity-scales", type=_floats, default=weight_search.VELOCITY_SCALES)
    parser.add_argument("--sensing", choices=defaults.SENSING_PROFILES, default="mocap")
    parser.add_argument("--aero", choices=pw.model.vehicle.AERO, default=defaults.DEFAULT_AERO)
    parser.add_argument("--seconds", type=float, default=None, help="default: 20 s")
    parser.add_argument("--trajectories", default=",".join(trajectories.TRAINING))
    parser.add_argument("--tune-steps", type=int, default=0, help="gradient steps from the choice")
    parser.add_argument(
        "--extend-rounds", type=int, default=4,
        help="rounds of the choice's unflown neighbours flown while it is on the flown set's edge",
    )  # fmt: skip
    parser.add_argument(
        "--robust", type=int, default=-1,
        help="the best K holding candidates read again on the robustness cells (-1: all; "
        "0: not read)",
    )  # fmt: skip
    parser.add_argument(
        "--own", default=",".join(OWN),
        help="controllers searched for weights of their own (not their family's)",
    )  # fmt: skip
    parser.add_argument(
        "--compare", default=",".join(COMPARE),
        help="controllers flown at their family's searched weights beside today's default",
    )  # fmt: skip
    parser.add_argument("--compare-aero", default="basic,full", help="plant laws of --compare")
    parser.add_argument(
        "--models", default=None,
        help="checkpoint root: read, and written by --write (default: the shipped checkpoints)",
    )  # fmt: skip
    parser.add_argument(
        "--write", action="store_true",
        help="write each search's kept point and the actuator model's better setting per "
             "compared controller (both at their searched weights) into the root's weights.json",
    )  # fmt: skip
    parser.add_argument(
        "--from", dest="from_record", default=None,
        help="a record of this script: its families' search is reused, only --compare flown",
    )  # fmt: skip
    parser.add_argument(
        "--out", default=None,
        help="also write the record here (atomic, after each family and each comparison)",
    )  # fmt: skip
    parser.add_argument(
        "--resume", action="store_true",
        help="go on from what --out holds (an interrupted run): its finished parts are kept",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print the record as JSON")
    args = parser.parse_args(argv)
    families = [f for f in args.families.split(",") if f]
    settings = [s for s in args.settings.split(",") if s]
    if not set(families) <= set(FAMILIES) or not set(settings) <= {"off", "on"}:
        parser.error(f"--families takes {', '.join(FAMILIES)}; --settings off, on")
    compare = [c for c in args.compare.split(",") if c]
    own = [c for c in args.own.split(",") if c]
    compare_aero = [a for a in args.compare_aero.split(",") if a]
    if not set(compare_aero) <= set(pw.model.vehicle.AERO):
        parser.error(f"--compare-aero takes {', '.join(pw.model.vehicle.AERO)}")
    unknown = [c for c in compare + own if c not in registry.names()]
    if unknown:
        parser.error(f"--compare, --own: unknown controllers {', '.join(unknown)}")
    trajs = tuple(t for t in args.trajectories.split(",") if t)
    if not set(trajs) <= set(trajectories.TRAINING):
        parser.error("--trajectories must be training trajectories (the rest are for reporting)")
    try:
        grid = weight_search.Grid(args.r_scales, args.position_scales, args.velocity_scales)
    except ValueError as err:
        parser.error(str(err))
    plant = pw.plant.make("jax", aero=args.aero)
    cells = [(n, w) for n in trajs for w in EVAL_WINDS]
    command = "python experiments/search_weights.py " + shlex.join(
        sys.argv[1:] if argv is None else list(argv)
    )
    record = {
        "table": "weight_search",
        "command": command,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, jax {jax.__version__}",
        "cells": [[n, list(w)] for n, w in cells],
        "sensing": args.sensing,
        "aero": args.aero,
        "rate_loop": str(plant.params.rate_loop),
        "grid": {
            "r_scales": list(grid.r_scales),
            "position_scales": list(grid.position_scales),
            "velocity_scales": list(grid.velocity_scales),
        },  # fmt: skip
        "holds_when": (
            f"no episode beyond {weight_search.DIVERGED_ERROR} m and at most "
            f"{weight_search.SATURATED_MAX:.0%} of steps with an input on its bound"
        ),
        "families": {},
        "own": {},
    }
    if args.resume and not args.out:
        parser.error("--resume goes on from --out: give --out")
    done_before = {}
    if args.resume and Path(args.out).is_file():
        try:
            done_before = json.loads(Path(args.out).read_text())
        except ValueError as err:
            parser.error(f"--resume: {args.out} is not a record ({err})")
        same = ("cells", "grid", "sensing", "aero")
        if any(done_before.get(k) != record[k] for k in same):
            parser.error(f"--resume: {args.out} was run on other cells, grid, sensing or law")
        record["families"] = done_before.get("families", {})
        record["own"] = done_before.get("own", {})
        record["compare"] = done_before.get("compare", {})

    def save():
        # after every part, so that an interrupted run loses at most the part it was in
        if args.out:
            io.write_text(args.out, json.dumps({**record, **tables(record)}, indent=1) + "\n")

    start_all = time.perf_counter()
    if args.from_record:
        try:
            earlier = json.loads(Path(args.from_record).read_text())
            record["families"] = earlier["families"]
            record["own"] = earlier.get("own", {})
        except (OSError, ValueError, KeyError) as err:
            parser.error(f"--from {args.from_record}: not a record of this script ({err})")
        if earlier.get("cells") != record["cells"] or earlier.get("aero") != args.aero:
            parser.error(f"--from {args.from_record}: searched on other cells or another law")
        record["families_from"] = {"record": args.from_record, "command": earlier["command"]}
        families = []

    robust_offset = np.zeros(10)
    robust_offset[:3] = weight_search.ROBUST_OFFSET
    n_cells = len(cells)
    robust_cells = {  # group: (sensing, track_many's keywords)
        "offset": ("mocap", {"x0_offsets": [robust_offset] * n_cells}),
        "light": ("mocap", {"mass_scales": [weight_search.ROBUST_LIGHT] * n_cells}),
        "onboard": ("onboard", {}),
        "payload": ("mocap", {"mass_scales": [weight_search.ROBUST_PAYLOAD] * n_cells}),
    }
    assert list(robust_cells) == list(weight_search.ROBUST_GROUPS)
    record["robust_cells"] = dict(weight_search.ROBUST_GROUPS)

    robust_mpc = pw.control.mpc_controller.default_mpc(plant)

    @functools.cache
    def robust_estimator(name, setting, sensing):
        # resolved once per controller, setting and profile: the candidates differ in weights
        return controllers.resolve(
            name, plant, models_dir=args.models, sensing=sensing, actuator_model=setting,
            moment_estimate="off",
        ).estimator()  # fmt: skip

    def robust_group(name, setting, weights, group):
        """The score of ``name`` at ``weights`` on one group of the robustness cells."""
        mpc = robust_mpc
        sensing, extra = robust_cells[group]
        result = pw.closed_loop.track_many(
            name, [n for n, _ in cells], [w for _, w in cells], plant=plant,
            mpc=mpc.replace(weights=weights), estimator=robust_estimator(name, setting, sensing),
            seconds=args.seconds, sensing=sensing, sensing_seeds=[0] * n_cells,
            actuator_model=setting, moment_estimate="off", **extra,
        )  # fmt: skip
        return weight_search.score(result, mpc.bounds)

    baselines = {}  # name: its shipped weights' robustness scores, the actuator model off

    def baseline(name):
        if name not in baselines:
            spec = controllers.resolve(name, plant, models_dir=args.models, actuator_model="off")
            q, r = spec.scales or ((1.0,) * 10, (1.0,) * 4)  # none tuned: the paper's
            weights = pw.control.mpc.Weights.scaled(np.asarray(q), np.asarray(r))
            groups = {g: robust_group(name, "off", weights, g) for g in robust_cells}
            baselines[name] = {"q_scale": list(q), "r_scale": list(r), "groups": groups}
        return baselines[name]

    def searched(name, setting, entry):
        """``entry`` (``{}`` for a new search) searched, extended from its choice and tuned
        from its final choice, each part skipped where a resumed record has it."""
        spec = controllers.resolve(
            name, plant, models_dir=args.models, sensing=args.sensing, actuator_model=setting,
            moment_estimate="off",
        )  # fmt: skip
        est = spec.estimator()
        mpc = pw.control.mpc_controller.default_mpc(plant)

        def fly(weights):
            return pw.closed_loop.track_many(
                name, [n for n, _ in cells], [w for _, w in cells], plant=plant,
                mpc=mpc.replace(weights=weights), estimator=est, seconds=args.seconds,
                sensing=args.sensing, sensing_seeds=[0] * len(cells), actuator_model=setting,
            )  # fmt: skip

        if "rows" not in entry:
            t0 = time.perf_counter()
            entry["rows"] = weight_search.search(fly, grid, mpc.bounds)
            entry["search_wall_s"] = round(time.perf_counter() - t0, 1)
        if "shipped" not in entry and spec.scales is not None:  # today's, on the same cells
            q, r = spec.scales
            shipped = fly(pw.control.mpc.Weights.scaled(np.asarray(q), np.asarray(r)))
            entry["shipped"] = {"q_scale": list(q), "r_scale": list(r),
                                **weight_search.score(shipped, mpc.bounds)}  # fmt: skip
        entry.pop("no_choice", None)
        try:
            if args.extend_rounds > 0 and "extended_rounds" not in entry:
                t0 = time.perf_counter()
                if "tuned" in entry:  # a record from before the extension: tuned from the grid's
                    grid_choice = weight_search.choose(entry["rows"])
                    entry["tuned"].setdefault(
                        "start", [grid_choice["q_scale"], grid_choice["r_scale"]]
                    )
                n_grid = len(entry["rows"])
                entry["rows"], entry["extended_rounds"] = weight_search.extend(
                    fly, entry["rows"], mpc.bounds, rounds=args.extend_rounds
                )
                entry["extended_points"] = len(entry["rows"]) - n_grid
                entry["extend_wall_s"] = round(time.perf_counter() - t0, 1)
            entry["choice"] = weight_search.choose(entry["rows"])
            entry["settled"] = weight_search.settled(entry["rows"])
        except ValueError as err:
            entry["choice"] = None
            entry["no_choice"] = str(err)
        choice, tuned = entry["choice"], entry.get("tuned")
        start = None if choice is None else [choice["q_scale"], choice["r_scale"]]
        if tuned is not None and tuned.get("start", start) != start:
            entry.pop("tuned")  # tuned from an earlier choice: the extension moved it
        if choice is not None and args.tune_steps > 0 and "tuned" not in entry:
            cfg = tuning.TuneConfig(
                steps=args.tune_steps, learn_weights=True, learn_gain=False,
                trajectories=trajs, sensing=args.sensing, actuator_model=setting == "on",
            )  # fmt: skip
            begin = tuning.with_weights(tuning.hand_set(est), *start)
            params, _ = tuning.tune(
                name, cfg, plant=plant, mpc=mpc, estimator=est, progress=False, start=begin
            )
            learned = tuning.describe(params)
            q, r = learned["q_scale"], learned["r_scale"]
            result = fly(pw.control.mpc.Weights.scaled(np.asarray(q), np.asarray(r)))
            entry["tuned"] = {"q_scale": q, "r_scale": r, "steps": args.tune_steps, "start": start,
                              **weight_search.score(result, mpc.bounds)}  # fmt: skip
        if args.robust != 0 and "robust" not in entry and entry["choice"] is not None:
            t0 = time.perf_counter()
            today = baseline(name)
            candidates = entry["rows"] + ([entry["tuned"]] if "tuned" in entry else [])
            pick, checked = weight_search.robust_choice(
                candidates, lambda w, g: robust_group(name, setting, w, g), today["groups"],
                top=None if args.robust < 0 else args.robust,
            )  # fmt: skip
            entry["robust"] = {
                "baseline": today, "top": args.robust, "checked": checked, "choice": pick,
                "wall_s": round(time.perf_counter() - t0, 1),
            }  # fmt: skip
        return entry

    searches = [("families", family, FAMILIES[family]) for family in families]
    searches += [("own", name, name) for name in own]
    for part, key, name in searches:
        for setting in settings:
            entry = record[part].setdefault(key, {}).get(setting, {})
            record[part][key][setting] = searched(name, setting, entry)
            save()
            jax.clear_caches()  # each search's graphs are its own: memory stays bounded
            if not args.json:
                best = weight_search.kept(entry)
                said = "none holds" if best is None else f"{_scales(best)}: {best['rmse']:.4f} m"
                print(f"{key} ({name}), actuator model {setting}: {said}", flush=True)

    def flown(name, on, setting, weights="tuned"):
        result = pw.closed_loop.track_many(
            name, [n for n, _ in cells], [w for _, w in cells], plant=on, seconds=args.seconds,
            models_dir=args.models, sensing=args.sensing, sensing_seeds=[0] * len(cells),
            actuator_model=setting, weights=weights, moment_estimate="off",
        )  # fmt: skip
        bounds = pw.control.mpc_controller.default_mpc(on).bounds
        return weight_search.score(result, bounds)

    # each controller at its family's searched weights (the basic plant's choice on every
    # law, as the shipped weights are) beside what it flies today: the tuned weights, off
    for aero in compare_aero:
        on = pw.plant.make("jax", aero=aero)
        for name in compare:
            if name in record.get("compare", {}).get(aero, {}):
                continue  # resumed: flown already
            chosen = record["own"].get(name) or record["families"].get(registry.term_of(name), {})
            row = {"today": flown(name, on, "off")}
            for setting, entry in chosen.items():
                pick = weight_search.kept(entry)
                if pick is not None:
                    w = pw.control.mpc.Weights.scaled(
                        np.asarray(pick["q_scale"]), np.asarray(pick["r_scale"])
                    )
                    row[setting] = flown(name, on, setting, weights=w)
            record.setdefault("compare", {}).setdefault(aero, {})[name] = row
            save()
            jax.clear_caches()
            if not args.json:
                said = ", ".join(
                    f"{k} {v['rmse']:.4f}" for k, v in row.items() if isinstance(v, dict)
                )
                print(f"{aero} {name}: {said}", flush=True)
    record.update(tables(record))
    record["wall_s"] = round(time.perf_counter() - start_all, 1)  # of this run (resumed: its part)
    if args.write:
        path = settings_files.weights_file(args.models)
        settings_files.write(path, weights_file(record, settings_files.read(path, "weights")))
        record["written"] = str(path)
    save()
    if args.json:
        print(json.dumps(record))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
