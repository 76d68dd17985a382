"""The study's analysis, report and merge on per-query files written in the test: a known effect is found,
verdicts do not move with the bootstrap seed, no p-value is 0, bold needs the test and the interval, and
damaged or inconsistent per-query files are refused (one line, exit 2, nothing written)."""

import gzip
import json
import shutil

import pytest
from synthetic_study import KS, write_study

from covpr.cli import main
from covpr.errors import UsageError
from covpr.study.analysis import build_results
from covpr.study.merge import merge_runs
from covpr.study.per_query import Study
from covpr.study.report import claims_table


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory):
    return write_study(tmp_path_factory.mktemp("study") / "run")


def _p_values(node):
    if isinstance(node, dict):
        for k, v in node.items():
            if k in ("p_value", "p_adjusted"):
                yield v
            else:
                yield from _p_values(v)
    elif isinstance(node, list):
        for v in node:
            yield from _p_values(v)


@pytest.mark.slow  # about 10 s of bootstraps: runs in `make test-scale` (CI runs it too)
def test_known_step_is_found_and_verdicts_are_stable_across_bootstrap_seeds(study_dir):
    study = Study.load(study_dir / "per_query", KS)
    methods = ("single", "avg", "reorder", "srf")
    docs = [build_results(study, methods, 2000, bootstrap_seed=s) for s in range(20)]
    claims = {c["name"]: c for c in docs[0]["claims"]}
    assert claims["gain_shrinks_with_distance"]["verdict"] == "reproduced"        # +0.25 near, 0 far
    assert claims["gain_shrinks_with_distance"]["buildings"] == 9
    assert claims["positive_control"]["verdict"] == "reproduced"
    assert docs[0]["positive_control"]["values"] == [True]
    assert docs[0]["datasets"]["gibson_like"]["scheme"] == "buildings"
    assert docs[0]["datasets"]["gibson_like"]["buildings"] == 12
    for d in docs[1:]:
        assert [c["verdict"] for c in d["claims"]] == [c["verdict"] for c in docs[0]["claims"]]
        for a, b in zip(d["distance_sweep"]["gain"]["srf"]["@1"], docs[0]["distance_sweep"]["gain"]["srf"]["@1"],
                        strict=True):
            assert a["decided"] == b["decided"]
    near = docs[0]["distance_sweep"]["gain"]["srf"]["@1"]
    assert near[0]["decided"] == 1 and near[-1]["decided"] == 0
    assert all(p > 0 for p in _p_values(docs[0]))
    fam = docs[0]["distance_sweep"]["family"]
    assert fam["size"] == 6 * 3 and fam["adjustment"] == "holm"


def test_gate_targets_on_a_known_study(tmp_path):
    """srf-range fuses exactly the near groups: SRF's gain there, single's hits elsewhere, so every target
    is met; srf-tau loses 20% of the far groups' hits: its far bins are decided losses."""
    from covpr.study.report import render_report

    run = write_study(tmp_path / "run", gates=True)
    study = Study.load(run / "per_query", KS)
    doc = build_results(study, ("single", "avg", "reorder", "srf", "srf-tau", "srf-range"), 1000)
    good, bad = doc["gated"]["methods"]["srf-range"], doc["gated"]["methods"]["srf-tau"]
    assert all(good["targets"].values()), good["targets"]
    assert good["losses"]["distance_sweep"]["decided_losses"] == []
    assert good["near_vs_srf"]["mean"] == 0 and good["far_gain"]["mean"] == 0
    assert [c["mean"] for c in good["fused_by_distance"]["rate"]] == [1, 0, 0, 0, 0, 0]
    assert good["fused_by_distance"]["values"] == [1, 2, 3, 5, 8, 12]
    assert bad["targets"]["no_decided_loss"] is False and bad["targets"]["far_within_margin"] is False
    assert set(bad["losses"]["distance_sweep"]["decided_losses"]) <= {3, 5, 8, 12}
    assert len(bad["losses"]["distance_sweep"]["decided_losses"]) >= 2
    assert bad["far_gain"]["ci95"][1] < 0
    from covpr.study.merge import assemble_results

    full = assemble_results([json.loads((run / "study.json").read_text())], run / "per_query")
    assert full["gated"]["methods"]["srf-range"]["targets"] == good["targets"]
    text = render_report(full)
    assert "## Gated fusion" in text and "| `srf-range` | met | met | met | met | met |" in text


def test_a_small_dataset_is_never_bold_when_test_and_interval_disagree(tmp_path):
    from covpr.study.report import fmt

    rec = {"mean": 0.08, "ci95": [0.01, 0.17], "n": 12, "p_value": 0.12, "decided": 0}
    assert not fmt(rec, signed=True, p=True).startswith("**")
    assert fmt({**rec, "p_value": 0.01, "decided": 1}, signed=True, p=True).startswith("**")


def _rewrite_hits(path, edit):
    rows = [json.loads(x) for x in gzip.open(path, "rt")]
    rows = edit(rows)
    with gzip.open(path, "wt") as f:
        f.write("".join(json.dumps(r) + "\n" for r in rows))


@pytest.mark.parametrize("damage,message", [
    (lambda p: _rewrite_hits(p, lambda rows: rows[::2]), "groups of"),
    (lambda p: _rewrite_hits(p, lambda rows: [{**r, "hit@1": 7} for r in rows]), "must be 0 or 1"),
    (lambda p: _rewrite_hits(p, lambda rows: rows + rows[:1]), "listed twice"),
    (lambda p: _rewrite_hits(p, lambda rows: [{k: v for k, v in r.items() if k != "group"} for r in rows]),
     "no field 'group'"),
    (lambda p: p.write_bytes(p.read_bytes()[:200]), "not a readable gzip"),
    (lambda p: p.write_bytes(gzip.compress(b"{not json\n")), "not JSON"),
    (lambda p: p.rename(p.with_name("hits_s7.jsonl.gz")), "a renamed file"),
])
def test_damaged_per_query_files_are_refused(tmp_path, damage, message):
    run = write_study(tmp_path / "run", seeds=(0,))
    damage(run / "per_query" / "hits_s0.jsonl.gz")
    with pytest.raises(UsageError, match=message):
        Study.load(run / "per_query", KS)


def test_quality_curve_epochs_are_kept_where_every_seed_reached_them(tmp_path):
    """Runs stop on their own plateau: seed 0's single-agent run has epochs 1 and 2, seed 1's only epoch 1.
    The merged curve keeps epoch 1; a series other than the curve missing from one seed is still refused."""
    run = write_study(tmp_path / "run", seeds=(0, 1))

    def curve(epochs):
        return lambda rows: rows + [{**r, "trained": f"none@e{e}"} for e in epochs for r in rows
                                    if r["trained"] == "none" and r["method"] in ("single", "srf")]
    _rewrite_hits(run / "per_query" / "hits_s0.jsonl.gz", curve((1, 2)))
    _rewrite_hits(run / "per_query" / "hits_s1.jsonl.gz", curve((1,)))
    study = Study.load(run / "per_query", KS)
    assert study.has("gibson_like", "none@e1", "srf") and not study.has("gibson_like", "none@e2", "srf")
    _rewrite_hits(run / "per_query" / "hits_s1.jsonl.gz", lambda rows: [r for r in rows if r["method"] != "avg"])
    with pytest.raises(UsageError, match="that the other seeds have"):
        Study.load(run / "per_query", KS)


def test_merge_checks_what_it_merges_and_writes_nothing_when_refused(tmp_path, capsys):
    a, b = write_study(tmp_path / "a", seeds=(0,)), write_study(tmp_path / "b", seeds=(1,))
    merged = json.loads(merge_runs([a, b], tmp_path / "m").with_name("results.json").read_text())
    assert merged["seeds"] == [0, 1] and merged["claims"]
    # a run whose hits lack half the groups of one series: refused before --out is touched
    _rewrite_hits(b / "per_query" / "hits_s1.jsonl.gz", lambda rows: [r for i, r in enumerate(rows)
                                                                       if r["method"] != "srf" or i % 2])
    assert main(["bench", "merge", str(a), str(b), "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "groups of" in err and err.count("\n") == 1 and not (tmp_path / "x").exists()
    # --out is one of the inputs (with --force it used to delete the input first)
    shutil.rmtree(b)
    write_study(b, seeds=(1,))
    assert main(["bench", "merge", str(a), str(b), "--out", str(a), "--force"]) == 2
    assert "input run" in capsys.readouterr().err and (a / "per_query" / "hits_s0.jsonl.gz").is_file()
    # a study.json that is a list, or lacks a key
    (b / "study.json").write_text("[1, 2]")
    assert main(["bench", "merge", str(a), str(b), "--out", str(tmp_path / "y")]) == 2
    assert "expected a JSON object" in capsys.readouterr().err
    meta = json.loads((a / "study.json").read_text())
    del meta["training"]
    (b / "study.json").write_text(json.dumps(meta))
    assert main(["bench", "merge", str(a), str(b), "--out", str(tmp_path / "y")]) == 2
    assert "no field 'training'" in capsys.readouterr().err


def test_rebuild_reproduces_the_merged_document_and_the_claims_table(tmp_path):
    a, b = write_study(tmp_path / "a", seeds=(0,)), write_study(tmp_path / "b", seeds=(1,))
    merge_runs([a, b], tmp_path / "m")
    before = json.loads((tmp_path / "m" / "results.json").read_text())
    assert main(["bench", "rebuild", str(tmp_path / "m")]) == 0
    after = json.loads((tmp_path / "m" / "results.json").read_text())
    assert after["claims"] == before["claims"] and after["distance_sweep"] == before["distance_sweep"]
    assert claims_table(after) in (tmp_path / "m" / "report.md").read_text()
