"""Reports a screen can hold (issue 33, item 3): report.md's tables are long form (a row per method and
condition, at most 10 columns), its prose lines are wrapped, counts of one are singular, a gain of zero
detectable power is said in words, a smoke run's claims table gives no verdicts, and the README's compact
block (item 2) is one small table with intervals and counts. Checked on a committed study's results.json
(every section of a full study) and on edited copies of it."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path

import pytest

from covpr.study.report import (
    FULL_BEGIN,
    MAX_LINE,
    README_BEGIN,
    README_END,
    SMOKE_VERDICT,
    claims_table,
    grouped_table,
    readme_summary,
    render_report,
    replace_results_blocks,
    scope,
    study_summary,
)

REPO = Path(__file__).resolve().parent.parent
SECTIONS = ("Datasets and how hard they are", "Methods (main dataset)", "Controls", "Cross-evaluation",
            "Distance sweep", "What explains a distance effect", "Relative heading", "Team size",
            "Gated fusion", "Why fusion helps or not", "Collaboration against descriptor quality", "Positive control",
            "Query-time conditions and blank walls", "What a robot sends", "Qualitative retrievals", "Failure cases",
            "The paper's claims on our data", "Training runs", "Stages")


@pytest.fixture(scope="module")
def results():
    # the v1 study: it has every section (the current one leaves heading, team size and the in-study curve out)
    return json.loads((REPO / "docs" / "results" / "indoor_v1" / "results.json").read_text())


def _tables(md: str) -> list[list[str]]:
    out, cur = [], []
    for line in md.splitlines():
        if line.startswith("|"):
            cur.append(line)
        elif cur:
            out.append(cur)
            cur = []
    return out + ([cur] if cur else [])


def _columns(row: str) -> int:
    return len(re.sub(r"\\\|", "", row).strip().strip("|").split("|"))


def test_report_tables_are_long_form_and_prose_is_wrapped(results):
    md = render_report(results)
    for heading in SECTIONS:
        assert f"## {heading}" in md, heading
    tables = _tables(md)
    assert len(tables) > 30
    widest = max(_columns(t[0]) for t in tables)
    assert widest <= 10, [t[0] for t in tables if _columns(t[0]) > 10]
    prose = [ln for ln in md.splitlines() if not ln.startswith(("|", "![", "#"))]
    assert max(map(len, prose)) <= MAX_LINE, max(prose, key=len)
    # long form: the sweep's table has a row per bin and series, each with its recall and gain
    sweep = results["distance_sweep"]
    g = grouped_table(sweep, "bin (m)", 1)
    series = set(sweep["recall"]) | set(sweep["gain"])
    assert len([r for r in g if r.startswith("| ") and "---" not in r]) - 1 == len(sweep["values"]) * len(series)
    assert g[0].count("|") - 1 == 6


def test_one_building_is_singular_and_zero_power_is_said_in_words(results):
    r = copy.deepcopy(results)
    r["datasets"]["control"].update(buildings=1, seeds=1)
    assert "from 1 building, 1 seed," in scope(r, "control")
    claim = r["claims"][1]
    claim.update(buildings=1, seeds=1, verdict="not decided at this size", detectable=0.0)
    text = claims_table(r)
    assert "1 building, 1 seed)" in text and "1 buildings" not in text and "1 seeds" not in text
    assert "0.0 points" not in text and "no group differs" in text
    r["datasets"]["control"]["detectable_gain"]["@1"] = 0.0
    md = render_report(r)
    assert "0.0 pts" not in md and "0.0 points" not in md


def test_a_smoke_run_gives_no_verdicts(results):
    r = copy.deepcopy(results)
    r["preset_resolved"]["bench"]["smoke"] = True
    table = claims_table(r)
    rows = [ln for ln in table.splitlines()[2:] if ln.startswith("|")]
    assert len(rows) == len(r["claims"]) and all(ln.rstrip(" |").endswith(SMOKE_VERDICT) for ln in rows)
    assert "reproduced" not in table and "not decided" not in table
    md = render_report(r)
    assert "**A smoke run**" in md
    assert "no verdicts (a smoke run)" in readme_summary(r)
    assert "reproduced" in claims_table(results)  # the real study keeps its verdicts


def test_readme_block_is_one_small_table_with_intervals_and_counts(results):
    block = readme_summary(results)
    lines = block.splitlines()
    assert max(map(len, lines)) <= 120
    tables = _tables(block)
    assert len(tables) == 1
    head, _, *rows = tables[0]
    assert _columns(head) <= 8 and 3 <= len(rows) <= 8
    assert head.split("|")[1:-1][-2:] == [" groups ", " buildings "]
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert "[" in cells[2] and cells[-2].isdigit() and cells[-1].isdigit(), row
    assert len(lines) < 20
    full = study_summary(results)  # the full block keeps what moved out of the README
    assert "Gated fusion on the single-agent model" in full and "The paper's claims" in full


def test_rebuild_writes_whichever_blocks_a_file_holds(results):
    folder = "docs/results/indoor"
    doc = "\n".join(["intro", README_BEGIN.format(folder=folder), "old", README_END, "between",
                     FULL_BEGIN.format(folder=folder), "old full", README_END, "end", ""])
    new = replace_results_blocks(doc, folder, results)
    assert "old" not in new and "between" in new and new.endswith("end\n")
    assert readme_summary(results) in new and study_summary(results) in new
    only_full = "\n".join([FULL_BEGIN.format(folder=folder), "x", README_END, ""])
    assert replace_results_blocks(only_full, folder, results).count("<!--") == 2
    with pytest.raises(ValueError, match="no results block"):
        replace_results_blocks("nothing here\n", folder, results)


def test_training_curves_have_a_row_per_model_and_epoch_with_the_best_in_bold(tmp_path):
    from covpr.study.bench_report import epoch_curve
    from covpr.study.report import training_curves

    run = tmp_path / "srf_s0"
    run.mkdir()
    (run / "summary.json").write_text(json.dumps({"epochs": [
        {"epoch": 1, "loss": 0.02, "lr": 3e-5, "val_recall@1": 0.78, "val_recall@5": 0.9, "val_recall@10": 0.95,
         "checkpoint": "checkpoints/epoch_001.pt"},
        {"epoch": 2, "loss": 0.01, "lr": 3e-5, "val_recall@1": 0.77, "val_recall@5": 0.91, "val_recall@10": 0.96,
         "checkpoint": "checkpoints/epoch_002.pt"}]}))
    curve = epoch_curve(run)
    assert curve == [{"epoch": 1, "loss": 0.02, "val_recall@1": 0.78, "val_recall@5": 0.9, "val_recall@10": 0.95},
                     {"epoch": 2, "loss": 0.01, "val_recall@1": 0.77, "val_recall@5": 0.91, "val_recall@10": 0.96}]
    assert epoch_curve(tmp_path / "taken") == []  # a model taken as it is
    lines = training_curves({"training": {"srf_s0": {"best_epoch": 1, "curve": curve},
                                          "none_s0": {"best_epoch": None, "curve": []}}})
    rows = [ln for ln in lines if ln.startswith("| `")]
    assert rows == ["| `srf_s0` | **1** | 0.0200 | **0.780** | **0.900** | **0.950** |",
                    "| `srf_s0` | 2 | 0.0100 | 0.770 | 0.910 | 0.960 |"]
    assert training_curves({"training": {"x": {"label": "none"}}}) == []  # a study recorded before the curves
