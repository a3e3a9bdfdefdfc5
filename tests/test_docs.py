"""The front door: the README and the pages under docs/ link to what exists, their generated
tables equal the JSON records they name, and the README stays short."""

import json
import shutil
from pathlib import Path

import pytest

from experiments import check_docs

ROOT = Path(__file__).resolve().parents[1]


def test_every_relative_link_in_the_readme_and_docs_resolves():
    pages = check_docs.pages(ROOT)
    assert ROOT / "README.md" in pages and len(pages) >= 6  # README + the five pages at least
    broken = [link for page in pages for link in check_docs.broken_links(page, ROOT)]
    assert broken == []


def test_the_readme_is_short_and_points_to_every_page():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 300
    for page in ("architecture", "sensing", "results", "benchmarks", "development"):
        assert f"](docs/{page}.md)" in text, page


def test_every_generated_table_equals_its_record_and_a_tampered_one_is_found(tmp_path, capsys):
    assert check_docs.main(["--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["ok"] and result["tables"] >= 15 and result["differing"] == []
    # A copy of the repository's pages with one number changed and one link broken.
    root = tmp_path / "repo"
    shutil.copytree(ROOT / "docs", root / "docs")
    (root / "checkpoints").mkdir()
    for name in ("weights.json", "physics-dob.json"):  # the README's sentences read them too
        shutil.copy(ROOT / "checkpoints" / name, root / "checkpoints" / name)
    readme = (ROOT / "README.md").read_text()
    summary = json.loads((ROOT / "docs/records/at_best_summary.json").read_text())
    cell = dict((r[0], r[1]) for r in summary["compact"]["rows"])["physics-dob"]
    ratio, worst = cell.split(" ", 1)
    changed = f"{float(ratio) + 0.1:.2f} {worst}"
    tampered = readme.replace(f"| physics-dob | {cell}", f"| physics-dob | {changed}", 1)
    assert tampered != readme  # the README's table holds that cell
    (root / "README.md").write_text(tampered + "\n[gone](docs/no-such-page.md)\n")
    assert check_docs.main(["--json", "--root", str(root)]) == 1
    result = json.loads(capsys.readouterr().out)
    assert result["differing"] == [
        "README.md: docs/records/at_best_summary.json kind=rows key=compact"
    ]
    assert result["broken_links"] == ["README.md: docs/no-such-page.md"]
    # --write puts the record's numbers back.
    assert check_docs.main(["--json", "--root", str(root), "--write"]) == 1  # the link stays
    capsys.readouterr()
    assert f"| physics-dob | {cell}" in (root / "README.md").read_text()


def test_checks_recomputed_for_a_profile_equal_the_recorded_ones():
    """``kind=checks profiles=...`` recomputes the summary from the rows: for a profile the
    matrix recorded it equals the record's, and ``ideal`` (never recorded) gets its own."""
    src = "docs/records/matrix_pi_wan_physics_full_actuator.json"
    recorded = check_docs.render(src, {"kind": "checks"}).split("\n\n")
    mocap = check_docs.render(src, {"kind": "checks", "profiles": "mocap"}).split("\n\n")
    assert mocap == [line for line in recorded if " under mocap:" in line] and len(mocap) == 2
    ideal = check_docs.render(src, {"kind": "checks", "profiles": "ideal"}).split("\n\n")
    assert len(ideal) == 2 and all(" under ideal: worst ratio" in line for line in ideal)


def test_every_command_on_the_pages_exists_and_a_made_up_one_is_found(tmp_path):
    """Each ``piwan ...`` line of the README and docs/ (code blocks, continued lines, inline
    code) names a subcommand and options the parser has, checked in-process."""
    pages = check_docs.pages(ROOT)
    assert sum(len(check_docs.commands(p.read_text())) for p in pages) >= 100
    assert [c for p in pages for c in check_docs.unknown_commands(p, ROOT)] == []
    page = tmp_path / "page.md"
    page.write_text(
        "Run `piwan tune --steps 3` or\n\n```bash\npiwan track --controller dob \\\n"
        "  --no-such-flag 1   # a comment --ignored\npiwan --processes 2 --process-id 0 "
        "--coordinator h:1 sweep --out runs/x\npiwan COMMAND --help\n```\n"
    )
    assert check_docs.commands(page.read_text())[0] == (
        "piwan track --controller dob --no-such-flag 1"
    )
    found = check_docs.unknown_commands(page, tmp_path)
    assert found == [
        "page.md: `piwan track --controller dob --no-such-flag 1`: track has no --no-such-flag",
        "page.md: `piwan tune --steps 3`: no subcommand 'tune'",
    ]


def test_an_unmarked_table_a_dead_anchor_and_a_missing_path_are_found(tmp_path):
    """A table with a number that no record marker holds fails unless the line before it
    says where its numbers come from, and that is refused on the results page; a link to a
    heading that does not exist and a named module that does not exist fail too."""
    (tmp_path / "docs").mkdir()
    page = tmp_path / "docs" / "notes.md"
    page.write_text(
        "# Notes\n\n## The gains\n\n| a | b |\n| --- | --- |\n| x | 1.5 |\n\n"
        "<!-- unrecorded: the gains of piwan_jax/model/vehicle.py -->\n"
        "| a | b |\n| --- | --- |\n| y | 2 |\n\n"
        "| words | only |\n| --- | --- |\n| no | digits |\n\n"
        "[ok](#the-gains) [gone](#no-such-heading) `piwan_jax/no_such_module.py`\n"
    )
    unmarked, unrecorded = check_docs.unmarked_tables(page, tmp_path)
    assert unmarked == ["docs/notes.md:5: | a | b |"]
    assert unrecorded == ["docs/notes.md:10: the gains of piwan_jax/model/vehicle.py"]
    results = tmp_path / "docs" / "results.md"
    results.write_text(page.read_text())
    assert len(check_docs.unmarked_tables(results, tmp_path)[0]) == 2  # no excuse taken there
    assert check_docs.broken_links(page, tmp_path) == [
        "docs/notes.md: #no-such-heading (no such heading)"
    ]
    (tmp_path / "piwan_jax").symlink_to(ROOT / "piwan_jax")  # the gains' module exists
    assert check_docs.missing_paths(page, tmp_path) == [
        "docs/notes.md: piwan_jax/no_such_module.py"
    ]


def test_the_sentences_are_the_records_numbers():
    """The prose kinds print the record's figures: the summary's ratios, the targets it
    misses, Table II's cut and the horizon's ratios, each as the record gives it."""
    summary = json.loads((ROOT / "docs/records/at_best_summary.json").read_text())
    cells = check_docs._summary_cells(summary)
    text = check_docs.render("docs/records/at_best_summary.json", {"kind": "at_best_text"})
    pd_ = cells[("basic", "onboard")]["physics-dob"]["mean_changing_vs_dob"]
    assert f"{pd_:.2f}x" in text
    pwp = cells[("full", "mocap")]["pi-wan-physics"]
    missed = [k for k, v in pwp["targets_met"].items() if not v]
    assert missed  # the record misses one: the sentence must name it with its number
    key = {"changing_vs_dob": "mean_changing_vs_dob", "full_vs_physics_dob": "mean_vs_physics_dob",
           "worst_vs_dob": "worst_vs_dob"}[missed[0]]  # fmt: skip
    assert f"full mocap {pwp[key]:.3f}x" in text  # a miss is named
    table2 = json.loads((ROOT / "docs/records/table2_pid.json").read_text())
    text = check_docs.render("docs/records/table2_pid.json", {"kind": "table2_text"})
    assert f"{table2['change_vs_nom_percent']['pi-wan']['lemniscate_e']:+.1f} %" in text
    text = check_docs.render("docs/records/neural_fly_horizon.json", {"kind": "horizon_text"})
    assert "physics-dob meets every target" in text and "pi-wan-physics misses 0.2 s" in text


def test_no_sentence_on_the_pages_keeps_a_placeholder():
    """Every prose marker on the pages renders with each of its fields filled."""
    prose = {"at_best_text", "actuator_text", "stress_text", "table2_text", "horizon_text",
             "horizon_best", "cost_text", "readme", "who_wins", "paper_verdict",
             "actuator_count", "ceiling_text", "demo_times"}  # fmt: skip
    found = 0
    for page in check_docs.pages(ROOT):
        for m in check_docs.MARK.finditer(page.read_text()):
            opts = check_docs._options(m["opts"])
            if opts.get("kind") in prose:
                found += 1
                assert "{" not in check_docs.render(m["src"], opts), (page, m["src"])
    assert found >= 8


def test_the_front_doors_sentences_read_their_records():
    """The README's who-wins sentences, the paper's verdict and the actuator count carry the
    records' figures; the count the command's help quotes is the weights file's."""
    from piwan_jax.cli import common
    from piwan_jax.evaluation import paper

    table2 = json.loads((ROOT / "docs/records/table2_pid.json").read_text())
    rows = table2["rows"]
    below = [rows["pi-wan"][t]["mean"] / rows["dob"][t]["mean"] for t in rows["dob"]]
    src = ("docs/records/at_best_summary.json+docs/records/table2_pid.json+"
           "docs/records/table2_paper.json+checkpoints/physics-dob.json+"
           "docs/records/neural_fly_horizon.json")  # fmt: skip
    text = check_docs.render(src, {"kind": "who_wins"})
    assert f"{min(below):.1f}-{max(below):.1f}x" in text and "open-loop prediction" in text
    assert "(input held)" not in text and "the input held at its value of now" in text
    verdict = check_docs.render(
        "docs/records/table1_pid.json+docs/records/table2_paper.json+docs/records/table2_pid.json",
        {"kind": "paper_verdict"},
    )
    assert "-79.4 % / -73.4 %" in verdict  # the paper's Table I cut, from its numbers
    weights = json.loads((ROOT / "checkpoints/weights.json").read_text())
    worse, pairs = check_docs.actuator_worse(weights)
    assert common.ACTUATOR_WORSE == f"{worse} of {pairs}"
    # the verdict's cuts are the records' own: PI-WAN's in the paper's setup
    paper_setup = json.loads((ROOT / "docs/records/table2_paper.json").read_text())
    cut = paper.cuts(paper_setup["rows"])
    change = paper_setup["change_vs_nom_percent"]["pi-wan"]
    assert all(abs(cut[t] + change[t]) < 1e-9 for t in paper.UNSEEN)


def test_the_paper_verdict_refuses_a_table_of_the_other_reference():
    from piwan_jax.evaluation import paper

    table1 = json.loads((ROOT / "docs/records/table1_pid.json").read_text())
    aware = json.loads((ROOT / "docs/records/table2_pid.json").read_text())
    with pytest.raises(ValueError, match="paper references"):
        paper.verdict(table1, aware, aware)
    claims = paper.verdict(table1, json.loads((ROOT / "docs/records/table2_paper.json")
                                              .read_text()), aware)  # fmt: skip
    assert [c["holds"] for c in claims][:4] == [False, False, True, False]
