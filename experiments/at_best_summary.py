"""Each controller at its best in the disturbance matrices: its mean and worst ratio to
DOB-MPC and to physics-dob, and pi-wan-physics's targets, met or not.

    python experiments/at_best_summary.py docs/records/matrix_best_basic.json \
        docs/records/matrix_best_full.json --json > docs/records/at_best_summary.json

Reads the JSON of ``piwan evaluate --matrix`` (one per plant law; each may hold several
sensing profiles) and, per law, profile and controller, computes from the cell means:

* the mean ratio to DOB-MPC over the *changing cells* (``tracking._changing``: the Dryden
  gust and the sinusoid on every trajectory, and every cell of ``fast_circle``, whose
  disturbance changes along the horizon), and the worst ratio over every cell;
* the same two against physics-dob, and against the oracle (the floor);
* the smallest reduction against Nom-MPC over every cell, and the cells where the controller
  has the lowest mean of all.

pi-wan-physics's targets (issue 46): at most 0.75x DOB-MPC on the changing cells, no cell
above 1.05x DOB-MPC, at least 60 % below Nom-MPC in every cell, and under ``full`` at most
0.9x physics-dob (the mean over every cell). Prints one JSON object with ``columns`` and
``rows`` (the docs' marked table) beside the numbers. ``--before`` takes the matrices of an
earlier default (one per law, in the same order) and adds ``before``: each controller's mean
RMSE over the changing cells then and now, their ratio and the worst cell's.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from piwan_jax.evaluation import tracking

TARGETS = {"changing_vs_dob": 0.75, "worst_vs_dob": 1.05, "below_nom_percent": 60.0,
           "full_vs_physics_dob": 0.9}  # fmt: skip
TARGETED = "pi-wan-physics"


def _cells(rows: dict) -> list[tuple[str, str]]:
    first = next(iter(rows.values()))
    return [(d, t) for d in first for t in first[d]]


def summarise(record: dict) -> dict:
    """``{profile: {controller: {...}}}`` of one matrix record."""
    out = {}
    for profile, rows in record["rows"].items():
        cells = _cells(rows)
        changing = [c for c in cells if tracking._changing(*c)]
        mean = {n: {c: rows[n][c[0]][c[1]]["mean"] for c in cells} for n in rows}
        entry = {}
        for name in rows:
            row = {}
            for base in ("dob", "physics-dob", "oracle"):
                if base not in mean:
                    continue
                ratio = {c: mean[name][c] / mean[base][c] for c in cells}
                key = base.replace("-", "_")
                row[f"mean_changing_vs_{key}"] = float(np.mean([ratio[c] for c in changing]))
                row[f"mean_vs_{key}"] = float(np.mean(list(ratio.values())))
                worst = max(cells, key=lambda c, r=ratio: r[c])
                row[f"worst_vs_{key}"] = float(ratio[worst])
                row[f"worst_cell_vs_{key}"] = list(worst)
                best = min(cells, key=lambda c, r=ratio: r[c])
                row[f"best_vs_{key}"] = float(ratio[best])
                row[f"best_cell_vs_{key}"] = list(best)
            if "nom" in mean:
                row["below_nom_min_percent"] = float(
                    min(100.0 * (1.0 - mean[name][c] / mean["nom"][c]) for c in cells)
                )
            row["diverged"] = int(sum(rows[name][d][t]["diverged"] for d, t in cells))
            # the cells where this controller has the lowest mean of all (the floor's count)
            row["lowest_cells"] = sum(
                min(mean, key=lambda n, c=c: mean[n][c]) == name for c in cells
            )
            row["cells"] = len(cells)
            entry[name] = row
        out[profile] = entry
    return out


def targets(row: dict, aero: str) -> dict:
    met = {
        "changing_vs_dob": row["mean_changing_vs_dob"] <= TARGETS["changing_vs_dob"],
        "worst_vs_dob": row["worst_vs_dob"] <= TARGETS["worst_vs_dob"],
        "below_nom_percent": row["below_nom_min_percent"] >= TARGETS["below_nom_percent"],
    }
    if aero == "full" and "mean_vs_physics_dob" in row:
        met["full_vs_physics_dob"] = row["mean_vs_physics_dob"] <= TARGETS["full_vs_physics_dob"]
    return met


def compact(out: dict) -> dict:
    """The README's table: a row per controller, a column per law and profile, each cell its
    mean ratio to DOB-MPC on the changing cells with its worst cell's in brackets."""
    columns, cells = ["controller"], {}
    for m in out["matrices"].values():
        for profile, entry in m["summary"].items():
            columns.append(f"{m['aero']}, {profile}")
            for name, row in entry.items():
                cells.setdefault(name, []).append(
                    f"{row['mean_changing_vs_dob']:.2f} ({row['worst_vs_dob']:.2f})"
                )
    rows = [[name, *values] for name, values in cells.items() if name != "dob"]
    return {"columns": columns, "rows": rows}


def before_and_now(before: dict, now: dict, aero: str) -> list[list[str]]:
    """Rows ``[aero, profile, controller, changing then [m], now [m], now / then, worst cell
    now / then, diverged then -> now]`` of two matrix records of the same cells."""
    rows = []
    for profile, table in now["rows"].items():
        then = before["rows"].get(profile, {})
        for name, cells_now in table.items():
            if name not in then:
                continue
            cells = _cells({name: cells_now})
            changing = [c for c in cells if tracking._changing(*c)]
            a = {c: then[name][c[0]][c[1]]["mean"] for c in cells}
            b = {c: cells_now[c[0]][c[1]]["mean"] for c in cells}
            mean_a = float(np.mean([a[c] for c in changing]))
            mean_b = float(np.mean([b[c] for c in changing]))
            div = [sum(t[name][d][tr]["diverged"] for d, tr in cells) for t in (then, table)]
            rows.append([
                aero, profile, name, f"{mean_a:.4f}", f"{mean_b:.4f}", f"{mean_b / mean_a:.2f}",
                f"{max(b[c] / a[c] for c in cells):.2f}", f"{div[0]} -> {div[1]}",
            ])  # fmt: skip
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("matrices", nargs="+", help="JSON records of piwan evaluate --matrix")
    parser.add_argument(
        "--before", default=None,
        help="comma-separated matrices of an earlier default, one per law in the same order",
    )  # fmt: skip
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    befores = [] if args.before is None else [p for p in args.before.split(",") if p]
    if befores and len(befores) != len(args.matrices):
        parser.error("--before takes one matrix per matrix given, in the same order")
    out = {"matrices": {}, "targets": TARGETS, "columns": [], "rows": []}
    out["columns"] = [
        "aero", "sensing", "controller", "actuator model", "changing / DOB", "worst / DOB",
        "changing / physics-dob", "worst / physics-dob", "changing / oracle",
        "below Nom (min)", "targets met",
    ]  # fmt: skip
    records = {}
    for path in args.matrices:
        with open(path) as f:
            record = records[path] = json.load(f)
        aero = record.get("aero", "basic")
        summary = summarise(record)
        am = record.get("actuator_model")
        for profile, entry in summary.items():
            for name, row in entry.items():
                if name == TARGETED:
                    row["targets_met"] = targets(row, aero)
                setting = am.get(name) if isinstance(am, dict) else am
                row["actuator_model"] = bool(setting)
                met = row.get("targets_met")
                out["rows"].append([
                    aero, profile, name, "on" if setting else "off",
                    f"{row.get('mean_changing_vs_dob', float('nan')):.3f}",
                    f"{row.get('worst_vs_dob', float('nan')):.3f}",
                    f"{row.get('mean_changing_vs_physics_dob', float('nan')):.3f}",
                    f"{row.get('worst_vs_physics_dob', float('nan')):.3f}",
                    f"{row.get('mean_changing_vs_oracle', float('nan')):.3f}",
                    f"{row.get('below_nom_min_percent', float('nan')):.0f} %",
                    "-" if met is None else f"{sum(met.values())}/{len(met)}"
                    + ("" if all(met.values()) else " (missed: " + ", ".join(
                        k for k, v in met.items() if not v) + ")"),
                ])  # fmt: skip
        out["matrices"][path] = {"aero": aero, "command": record.get("command"),
                                 "summary": summary}  # fmt: skip
    out["compact"] = compact(out)
    if befores:
        out["before"] = {
            "matrices": befores,
            "columns": ["aero", "sensing", "controller", "changing cells, before [m]",
                        "now [m]", "now / before", "worst cell, now / before", "diverged"],
            "rows": [],
        }  # fmt: skip
        for then_path, now_path in zip(befores, args.matrices, strict=True):
            now = records[now_path]
            with open(then_path) as f:
                out["before"]["rows"] += before_and_now(json.load(f), now, now.get("aero", "basic"))
    print(json.dumps(out) if args.json else "\n".join(" | ".join(r) for r in out["rows"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
