"""Check the README and the pages under docs/: every table that comes from a JSON record equals
what the record gives, and every relative link resolves.

A table taken from a record is written between two markers, the opening one naming the
record and how the table is made of it::

    <!-- table: docs/records/table2_adaptive.json kind=paper rows=nom,pi-wan,dob,oracle -->
    | model | circle | ...
    <!-- /table -->

``kind`` picks the renderer (the ones the ``piwan`` command prints with where there is one):

* ``paper``: Table I or II in the paper's layout (``prediction.markdown``), ``rows=`` the
  models shown (default all), ``key=`` the rows object (default ``rows``);
* ``matrix``: one sensing profile of the disturbance matrix, ``profile=``, ``rows=``;
  ``checks``: its summary sentences (``tracking.matrix_check_lines``), ``profiles=`` to
  recompute them from the rows for the profiles named (``ideal`` has none recorded);
* ``sweep``: the mean RMSE over a wind sweep's cells, one row per record (records joined
  by ``+``), ``label=`` the rows' labels (``;`` between them, ``_`` for a space);
* ``solvers``: the single-solve comparison of ``bench_mpc``; ``loops``: its batched loops on
  all cores; ``train``: ``bench_train``'s training throughput;
* ``demo``: what ``piwan demo`` printed, from its ``--json`` object;
* ``horizon``: the prediction along the horizon (``evaluate --prediction --horizon``),
  ``flight=`` one flight's; ``ratios``: each look-ahead row over the observer's, pooled and
  on the worst flight (``prediction.horizon_ratio_markdown``);
* ``structure``: ``piwan identify``'s held-out test of the further terms, from its record
  (``identify.structure_markdown``); ``design``: ``piwan train --choose-design``'s table
  (``train_remainder.design_markdown``), ``key=`` where the record holds it.

Every ``piwan ...`` command on the pages (code blocks and inline code) is checked against the
command line's parser too: its subcommand and each of its options must exist.

``python experiments/check_docs.py`` prints one JSON object (pages, tables, the tables that
differ, the links that do not resolve, the commands that do not exist) and exits 1 when
anything is off; ``--write``
rewrites every marked table from its record instead.
"""

from __future__ import annotations

import argparse
import functools
import json
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MARK = re.compile(
    r"<!-- table: (?P<src>\S+)(?P<opts>[^>]*)-->\n(?P<body>.*?)<!-- /table -->\n", re.S
)
LINK = re.compile(r"\]\(([^)\s]+)\)")


def pages(root: Path = ROOT) -> list[Path]:
    """The README and every markdown page under docs/."""
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def _options(text: str) -> dict:
    return dict(item.split("=", 1) for item in text.split())


def _names(opts: dict, key: str, default):
    return tuple(opts[key].split(",")) if key in opts else tuple(default)


def _paper(record: dict, opts: dict) -> str:
    from piwan_jax.evaluation import prediction

    key = opts.get("key", "rows")
    names = _names(opts, "rows", record[key])
    table = dict(record)
    table[key] = {n: record[key][n] for n in names}
    if "change_vs_nom_percent" in record:
        table["change_vs_nom_percent"] = {
            n: v for n, v in record["change_vs_nom_percent"].items() if n in names
        }
    return prediction.markdown(table, key)


def _matrix(record: dict, opts: dict) -> str:
    rows = record["rows"][opts["profile"]]
    names = _names(opts, "rows", record["controllers"])
    lines = [
        "| disturbance | trajectory | " + " | ".join(names) + " |",
        "|" + " --- |" * (len(names) + 2),
    ]
    for d in record["disturbances"]:
        for t in record["trajectories"]:
            cells = []
            for n in names:
                cell = rows[n][d][t]
                text = f"{cell['mean']:.3f} ± {cell['std']:.3f}"
                cells.append(text + (f" ({cell['diverged']} div.)" if cell["diverged"] else ""))
            lines.append(f"| {d} | {t} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _checks(record: dict, opts: dict) -> str:
    from piwan_jax.evaluation import tracking as evaluate

    if "profiles" in opts:  # recomputed from the rows, e.g. for ideal, which none records
        wanted = opts["profiles"].split(",")
        checked = sorted({e["controller"] for _, e in evaluate._check_entries(record)})
        checks: dict = {}
        for name in checked:
            for profile, entry in evaluate.matrix_checks(record, name, wanted).items():
                checks.setdefault(profile, {})[name] = entry
        record = {**record, "checks": checks}
    return "\n\n".join(evaluate.matrix_check_lines(record))


def _sweep(records: list[dict], opts: dict) -> str:
    names = _names(opts, "rows", records[0]["rmse"])
    labels = opts.get("label", "").split(";")
    lines = ["| references, sensing | " + " | ".join(names) + " |"]
    lines.append("|" + " --- |" * (len(names) + 1))
    for i, record in enumerate(records):
        label = labels[i] if i < len(labels) and labels[i] else record["reference"]
        label = label.replace("_", " ")
        means = []
        for n in names:
            values = [v for plane in record["rmse"][n] for row in plane for v in row]
            means.append(f"{sum(values) / len(values):.3f}")
        lines.append(f"| {label} | " + " | ".join(means) + " |")
    return "\n".join(lines)


def _solvers(record: dict, opts: dict) -> str:
    paper, tight = record["cases"]["paper"], record["cases"]["tight"]
    cols = [
        ("jax", "JAX iLQR (1 Gauss-Newton iteration / step)"),
        ("acados_rti", "acados SQP-RTI"),
        ("acados_sqp", "acados SQP"),
        ("casadi_sqp", "CasADi SQP + qrqp"),
        ("casadi_ipopt", "CasADi IPOPT"),
    ]
    cols = [(k, label) for k, label in cols if k in paper]

    def gap(case, k):
        return "0" if k == "casadi_ipopt" else f"{100 * case[k]['cost_gap_vs_ipopt']:+.4g} %"

    lines = ["| | " + " | ".join(label for _, label in cols) + " |"]
    lines.append("|" + " --- |" * (len(cols) + 1))
    rounds = record.get("setup", {}).get("interleaved_rounds_single_solve", 1)
    lines.append(
        f"| median solve [ms], `paper` case, median of {rounds} interleaved runs | "
        + " | ".join(f"{paper[k]['solve_ms']:.3f}" for k, _ in cols)
        + " |"
    )
    runs = [", ".join(f"{v:.3f}" for v in paper[k].get("solve_ms_runs", [])) for k, _ in cols]
    lines.append("| the runs [ms] | " + " | ".join(runs) + " |")
    lines.append(
        "| closed-loop cost gap vs IPOPT, `paper` | "
        + " | ".join(gap(paper, k) for k, _ in cols)
        + " |"
    )
    lines.append(
        "| closed-loop cost gap vs IPOPT, `tight` | "
        + " | ".join(gap(tight, k) for k, _ in cols)
        + " |"
    )
    return "\n".join(lines)


def _loops(record: dict, opts: dict) -> str:
    loops = record["closed_loop_steps_per_s_all_cores"]
    batches = list(next(iter(next(iter(loops["steps_per_s"].values())).values())))
    lines = [f"| control steps/s, {loops['devices']} devices | " + " | ".join(batches) + " |"]
    lines.append("|" + " --- |" * (len(batches) + 1))
    for name, solvers in loops["steps_per_s"].items():
        for solver, rates in solvers.items():
            cells = [f"{rates[b] / 1000:.1f}k" for b in batches]
            lines.append(f"| {name}, {solver} solver | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _train(record: dict, opts: dict) -> str:
    lines = ["| | samples/s | XLA's FLOP per step |", "| --- | --- | --- |"]
    lines.append(
        f"| JAX, the library's TCN | {record['jax_samples_per_s'] / 1000:.1f}k | "
        f"{record['flops_per_step'] / 1e6:.0f} M |"
    )
    lines.append(
        f"| JAX, the textbook TCN | {record['jax_full_sequence_samples_per_s'] / 1000:.1f}k | "
        f"{record['full_sequence_flops_per_step'] / 1e6:.0f} M |"
    )
    for setting, rate in record.get("torch_by_setting", {}).items():
        lines.append(f"| PyTorch, {setting} | {rate / 1000:.1f}k | |")
    return "\n".join(lines)


def _demo(record: dict, opts: dict) -> str:
    from piwan_jax.cli import fly

    return "```\n" + "\n".join(fly.demo_lines(record)) + "\n```"


def _rows(record: dict, opts: dict) -> str:
    """A record that carries its own table: ``columns`` and ``rows`` of formatted cells (of
    ``record[key]`` where the record carries several)."""
    record = record[opts["key"]] if "key" in opts else record
    lines = ["| " + " | ".join(record["columns"]) + " |", "|" + " --- |" * len(record["columns"])]
    lines += ["| " + " | ".join(row) + " |" for row in record["rows"]]
    return "\n".join(lines)


def _horizon(record: dict, opts: dict) -> str:
    """``evaluate --prediction --horizon``'s table (``prediction.horizon_markdown``), overall
    or of one ``flight=``."""
    from piwan_jax.evaluation import prediction

    return prediction.horizon_markdown(record["horizon"], opts.get("flight"))


def _ratios(record: dict, opts: dict) -> str:
    from piwan_jax.evaluation import prediction

    return prediction.horizon_ratio_markdown(record["horizon"], opts.get("base", "dob"))


def _structure(record: dict, opts: dict) -> str:
    from piwan_jax.estimators import identify

    return identify.structure_markdown(record[opts["key"]] if "key" in opts else record)


def _design(record: dict, opts: dict) -> str:
    from piwan_jax.learn import train_remainder

    return train_remainder.design_markdown(record[opts["key"]] if "key" in opts else record)


RENDERERS = {
    "rows": _rows,
    "horizon": _horizon,
    "ratios": _ratios,
    "structure": _structure,
    "design": _design,
    "demo": _demo,
    "checks": _checks,
    "paper": _paper,
    "matrix": _matrix,
    "solvers": _solvers,
    "loops": _loops,
    "train": _train,
}


def _pair(records: list[dict], opts: dict) -> str:
    """Two disturbance matrices cell by cell, ``first -> second`` (means), for the
    controllers both flew, and the cells where the oracle is not the lowest of either."""
    first, second = (r["rows"][opts["profile"]] for r in records)
    names = [n for n in _names(opts, "rows", records[0]["controllers"]) if n in second]
    lines = [
        "| disturbance | trajectory | " + " | ".join(names) + " |",
        "|" + " --- |" * (len(names) + 2),
    ]
    for d in records[0]["disturbances"]:
        for t in records[0]["trajectories"]:
            cells = [f"{first[n][d][t]['mean']:.3f} → {second[n][d][t]['mean']:.3f}" for n in names]
            lines.append(f"| {d} | {t} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def render(src: str, opts: dict, root: Path = ROOT) -> str:
    """The table ``src`` (one record, or several joined by ``+`` for ``kind=sweep`` and
    ``kind=pair``) gives."""
    records = [json.loads((root / part).read_text()) for part in src.split("+")]
    kind = opts.get("kind", "paper")
    if kind == "sweep":
        return _sweep(records, opts)
    if kind == "pair":
        return _pair(records, opts)
    if kind not in RENDERERS:
        raise ValueError(
            f"unknown table kind {kind!r}: choose sweep, pair or {', '.join(RENDERERS)}"
        )
    return RENDERERS[kind](records[0], opts)


def check_tables(page: Path, root: Path = ROOT, write: bool = False) -> tuple[int, list[str]]:
    """``(tables, differing)`` of one page; with ``write`` the page is rewritten."""
    text = page.read_text()
    differing, count = [], 0

    def one(m):
        nonlocal count
        count += 1
        missing = [part for part in m["src"].split("+") if not (root / part).is_file()]
        if missing:
            differing.append(f"{page.relative_to(root)}: {m['src']}: no record {missing}")
            return m.group(0)
        want = render(m["src"], _options(m["opts"]), root).strip() + "\n"
        if m["body"] != want:
            differing.append(f"{page.relative_to(root)}: {m['src']}{m['opts'].rstrip()}")
        return f"<!-- table: {m['src']}{m['opts']}-->\n{want}<!-- /table -->\n"

    new = MARK.sub(one, text)
    if write and new != text:
        page.write_text(new)
    return count, differing


def broken_links(page: Path, root: Path = ROOT) -> list[str]:
    """Relative links of ``page`` whose target does not exist (web links and anchors are not
    checked)."""
    out = []
    for target in LINK.findall(page.read_text()):
        if re.match(r"^[a-z]+:", target) or target.startswith("#"):
            continue
        path = target.split("#", 1)[0]
        if path and not (page.parent / path).exists():
            out.append(f"{page.relative_to(root)}: {target}")
    return out


FENCE = re.compile(r"```[^\n]*\n(.*?)```", re.S)
INLINE = re.compile(r"`(piwan [^`]+)`")
OPTION = re.compile(r"^\[?(--[A-Za-z0-9][A-Za-z0-9-]*)")


def commands(text: str) -> list[str]:
    """Every ``piwan ...`` command of a page: the lines of its code blocks (a backslash
    continues one) and its inline code spans, each without its ``#`` comment."""
    found = []
    for block in FENCE.findall(text):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.strip().removeprefix("$ ")
            if line.startswith("piwan "):
                found.append(line)
    found += INLINE.findall(FENCE.sub("", text).replace("\n", " "))
    return [" ".join(re.split(r"\s#", c)[0].split()) for c in found]


@functools.lru_cache(maxsize=1)
def _parser_options():
    """``(top-level options, {subcommand: its parser})`` of ``piwan_jax.cli``'s parser,
    built once for every page."""
    from piwan_jax.cli import build_parser

    parser = build_parser()
    subs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    return parser._option_string_actions, subs


def unknown_commands(page: Path, root: Path = ROOT) -> list[str]:
    """The ``piwan`` commands of ``page`` whose subcommand or an option the command line's
    parser does not have (in-process: ``piwan_jax.cli.build_parser``). The options before
    the subcommand are the top-level ones; a placeholder in capitals (``piwan COMMAND``) names
    no subcommand; values are not checked."""
    top, subs = _parser_options()
    out = []
    for cmd in commands(page.read_text()):
        tokens = cmd.split()[1:]
        while tokens and tokens[0] in top:  # the top-level options and their values
            action = top[tokens.pop(0)]
            del tokens[: 1 if action.nargs is None else 0]
        if not tokens or re.fullmatch(r"[A-Z_]+:?", tokens[0]):
            continue
        name, rest = tokens[0], tokens[1:]
        if name not in subs:
            out.append(f"{page.relative_to(root)}: `{cmd}`: no subcommand {name!r}")
            continue
        known = subs[name]._option_string_actions
        for token in rest:
            m = OPTION.match(token)
            if m and m.group(1) not in known:
                out.append(f"{page.relative_to(root)}: `{cmd}`: {name} has no {m.group(1)}")
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object (default)")
    parser.add_argument("--write", action="store_true", help="rewrite the marked tables")
    parser.add_argument("--root", default=str(ROOT), help="the repository to check")
    args = parser.parse_args(argv)
    root = Path(args.root)
    result = {"pages": [], "tables": 0, "differing": [], "broken_links": [], "commands": 0,
              "unknown_commands": []}  # fmt: skip
    for page in pages(root):
        count, differing = check_tables(page, root, write=args.write)
        result["pages"].append(str(page.relative_to(root)))
        result["tables"] += count
        result["differing"] += [] if args.write else differing
        result["broken_links"] += broken_links(page, root)
        result["commands"] += len(commands(page.read_text()))
        result["unknown_commands"] += unknown_commands(page, root)
    result["ok"] = not (result["differing"] or result["broken_links"] or result["unknown_commands"])
    print(json.dumps(result))
    return 0 if result["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
