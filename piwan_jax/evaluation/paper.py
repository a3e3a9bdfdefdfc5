"""The paper's published Tables I and II, and which of their claims our records reproduce.

The paper (Wang, Wang, Niu and Wang, *PI-WAN*) prints two simulation tables, on AirSim with
a CasADi MPC: Table I, the one-step prediction RMSE of ``v'`` [m/s^2] "at various wind
speeds", and Table II, the tracking RMSE [m] at 5 m/s x-wind with wind-free references and
its weights ``Q = diag(10, 10, 10, 5, 5, 5, 5, 1, 1, 1)``, ``R = diag(0.1, 0.2, 0.2, 0.2)``.
Its Table III (Nom-MPC 0.2689 m against PI-WAN-MPC 0.1927 m on a real vehicle in a fan's
wind) is a real flight, which no simulation here reproduces.

``verdict`` reads our records of the same tables (``piwan evaluate --prediction``; ``piwan
evaluate --tracking`` in the paper's setup and with our aware references) and says, claim by
claim, what the paper found, what we measure, and whether it holds here.
"""

from __future__ import annotations

# Table I of the paper: prediction RMSE [m/s^2], the unseen pair (the trained five beside).
PAPER_TABLE_I = {
    "nom": {"warped_ellipse": 2.3234, "lemniscate_e": 0.7551},
    "tcn": {"warped_ellipse": 0.6804, "lemniscate_e": 0.4759},
    "pi-mlp": {"warped_ellipse": 1.3890, "lemniscate_e": 1.0782},
    "pi-tcn": {"warped_ellipse": 0.6776, "lemniscate_e": 0.2370},
    "pi-wan": {"warped_ellipse": 0.4785, "lemniscate_e": 0.2007},
}
# Table II of the paper: tracking RMSE [m] at 5 m/s x-wind, the unseen pair.
PAPER_TABLE_II = {
    "nom": {"warped_ellipse": 0.1270, "lemniscate_e": 0.0995},
    "tcn": {"warped_ellipse": 0.1200, "lemniscate_e": 0.0852},
    "pi-mlp": {"warped_ellipse": 0.1204, "lemniscate_e": 0.1273},
    "pi-tcn": {"warped_ellipse": 0.1112, "lemniscate_e": 0.0893},
    "pi-wan": {"warped_ellipse": 0.0747, "lemniscate_e": 0.0592},
}
PAPER_TABLE_III = {"nom": 0.2689, "pi-wan": 0.1927}  # m, real flights: not reproduced
UNSEEN = ("warped_ellipse", "lemniscate_e")
# A cut reproduces when ours is no more than this many percentage points short of the
# paper's on each of the unseen pair (a larger cut reproduces too).
TOLERANCE_POINTS = 10.0
LEARNED = ("tcn", "pi-mlp", "pi-tcn", "pi-wan")


def _means(rows: dict) -> dict:
    """``{model: {trajectory: mean}}`` of a record's rows (the paper's are plain numbers)."""
    return {
        m: {t: float(v["mean"]) if isinstance(v, dict) else float(v) for t, v in cells.items()}
        for m, cells in rows.items()
    }


def cuts(rows: dict, model: str = "pi-wan") -> dict:
    """``{trajectory: % below Nom}`` of ``model`` on the unseen pair (positive: lower)."""
    m = _means(rows)
    return {t: 100.0 * (1.0 - m[model][t] / m["nom"][t]) for t in UNSEEN}


def ratios(rows: dict, model: str = "pi-wan", base: str = "dob") -> dict:
    """``{trajectory: model's RMSE over base's}`` on every trajectory the rows hold."""
    m = _means(rows)
    return {t: m[model][t] / m[base][t] for t in m[base]}


def ranking(rows: dict) -> dict:
    """``{trajectory: the learned models from best to worst}`` on the unseen pair."""
    m = _means(rows)
    present = [v for v in LEARNED if v in m]
    return {t: sorted(present, key=lambda v: m[v][t]) for t in UNSEEN}


def _reproduces(ours: dict, paper: dict) -> bool:
    return all(ours[t] >= paper[t] - TOLERANCE_POINTS for t in UNSEEN)


def verdict(table1: dict, table2_paper: dict, table2_aware: dict) -> list[dict]:
    """The paper's claims against our records: a list of ``{"claim", "paper", "ours",
    "holds"}`` (``ours`` a dict of the numbers measured; ``holds`` ``True``, ``False`` or
    ``None`` where the paper has nothing to compare). ``table1``: ``evaluate --prediction``'s
    record (its ``rows_wind_average``, the paper's "various wind speeds", decides; the 5 m/s
    row is reported beside it); ``table2_paper``: ``evaluate --tracking --reference paper
    --weights paper``; ``table2_aware``: the same with aware references."""
    t2 = {"paper references": table2_paper, "aware references": table2_aware}
    for name, record in t2.items():
        if record.get("reference") != name.split()[0]:
            raise ValueError(
                f"the {name} Table II record has reference {record.get('reference')!r}"
            )
    out = []
    paper_cut = cuts(PAPER_TABLE_I)
    wind_cut, five_cut = cuts(table1["rows_wind_average"]), cuts(table1["rows"])
    out.append({
        "claim": "Table I: PI-WAN cuts the unseen pair's one-step error against Nom",
        "paper": paper_cut,
        "ours": {"wind average": wind_cut, "5 m/s": five_cut},
        "holds": _reproduces(wind_cut, paper_cut),
    })  # fmt: skip
    first = {"Table I": ranking(table1["rows_wind_average"])}
    first.update({f"Table II, {k}": ranking(r["rows"]) for k, r in t2.items()})
    out.append({
        "claim": "PI-WAN ranks first of the four learned models on the unseen pair",
        "paper": {"Table I": ranking(PAPER_TABLE_I), "Table II": ranking(PAPER_TABLE_II)},
        "ours": first,
        "holds": all(order[t][0] == "pi-wan" for order in first.values() for t in UNSEEN),
    })  # fmt: skip
    paper_ii = cuts(PAPER_TABLE_II)
    ours_ii = {k: cuts(r["rows"]) for k, r in t2.items()}
    out.append({
        "claim": "Table II: PI-WAN-MPC cuts the unseen pair's tracking error against Nom-MPC",
        "paper": paper_ii,
        "ours": ours_ii,
        "holds": _reproduces(ours_ii["paper references"], paper_ii),
    })  # fmt: skip
    tcn = {k: cuts(r["rows"], "tcn") for k, r in t2.items()}
    out.append({
        "claim": "TCN-MPC (no physics-informed loss) still beats Nom-MPC on the unseen pair",
        "paper": cuts(PAPER_TABLE_II, "tcn"),
        "ours": tcn,
        "holds": all(tcn["paper references"][t] > 0 for t in UNSEEN),
    })  # fmt: skip
    observer = {k: ratios(r["rows"]) for k, r in t2.items() if "dob" in r["rows"]}
    out.append({
        "claim": "the observer (DOB-MPC, not in the paper) against PI-WAN-MPC: times lower",
        "paper": None,
        "ours": observer,
        "holds": None,
    })  # fmt: skip
    scale = {
        k: {t: _means(r["rows"])["nom"][t] / PAPER_TABLE_II["nom"][t] for t in UNSEEN}
        for k, r in t2.items()
    }
    out.append({
        "claim": "the absolute scale: Nom-MPC's tracking error here over the paper's",
        "paper": PAPER_TABLE_II["nom"],
        "ours": scale,
        "holds": None,
    })  # fmt: skip
    out.append({
        "claim": "Table III: PI-WAN-MPC on a real vehicle in a fan's wind",
        "paper": PAPER_TABLE_III,
        "ours": None,
        "holds": None,
    })  # fmt: skip
    return out
