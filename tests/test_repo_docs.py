"""The repository stands alone: docs it links exist, no reference to a design file outside it, one ruff
version for CI and the pre-commit hook, and every committed dataset spec loads."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from covpr_sim.spec import load_spec

REPO = Path(__file__).resolve().parent.parent
SKIP_DIRS = {".git", ".venv", "out", "runs", "build", "__pycache__", ".pytest_cache", ".ruff_cache"}
TEXT_SUFFIXES = {".py", ".md", ".toml", ".yaml", ".yml", ".sh", ".txt", ".cfg", ".ini", ""}
# A design document kept outside the repository, as modules once cited it ("<name>.md section N").
EXTERNAL_DESIGN = re.compile(r"\bDESIGN(?:\.md|\s+section)")


def repo_text_files() -> list[Path]:
    out = []
    for p in REPO.rglob("*"):
        rel = p.relative_to(REPO)
        if any(part in SKIP_DIRS or part.endswith(".egg-info") for part in rel.parts):
            continue
        if p.is_file() and p.suffix in TEXT_SUFFIXES:
            out.append(p)
    return out


def test_no_reference_to_a_design_file_outside_the_repository():
    bad = []
    for p in repo_text_files():
        for n, line in enumerate(p.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            if EXTERNAL_DESIGN.search(line):
                bad.append(f"{p.relative_to(REPO)}:{n}: {line.strip()}")
    assert not bad, "point these at docs/architecture.md instead:\n" + "\n".join(bad)


@pytest.mark.parametrize("doc", ["README.md", "CONTRIBUTING.md", "CHANGELOG.md", "docs/architecture.md",
                                 "docs/speed.md", "docs/scans_walkthrough.md", "docs/scenes.md", "docs/simulator.md",
                                 "docs/results.md", "docs/commands.md"])
def test_relative_links_resolve(doc):
    text = (REPO / doc).read_text(encoding="utf-8")
    targets = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text)
    missing = [t for t in targets if "://" not in t and not (REPO / doc).parent.joinpath(t).exists()]
    assert not missing, f"{doc} links to missing files: {missing}"


def test_readme_is_a_front_door():
    """Five minutes for a newcomer (issue 33): at most 150 lines, no prose line over 120 characters, no
    table wider than 8 columns; the two commands and how to reach the CLI after them; one picture; the
    commands, full results, measurements, scans and corrections live in docs/ and CHANGELOG.md."""
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    lines = readme.splitlines()
    assert len(lines) <= 150, f"README.md has {len(lines)} lines"
    long = [ln for ln in lines if len(ln) > 120 and not ln.startswith("|")]
    assert not long, long
    widest = max((len(ln.strip().strip("|").split("|")) for ln in lines if ln.startswith("|")), default=0)
    assert widest <= 8, f"a README table has {widest} columns"
    assert "make demo" in readme and "make test" in readme
    assert "source .venv/bin/activate" in readme and ".venv/bin/covpr-sim" in readme
    pictures = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", readme)
    assert len(pictures) == 1 and (REPO / pictures[0]).is_file(), pictures
    for target in ("(docs/speed.md)", "(CHANGELOG.md)", "(docs/scans_walkthrough.md)", "(docs/reliability.md)",
                   "(docs/results.md)", "(docs/commands.md)"):
        assert target in readme, target
    assert not re.search(r"correction|withdrawn|previous README|older README", readme, re.I)
    speed = (REPO / "docs" / "speed.md").read_text(encoding="utf-8")
    for section in re.split(r"\n## ", speed)[1:]:  # every figure comes with the command that measures it
        assert re.search(r"benchmarks/\w+\.py|make demo|make test", section), section.splitlines()[0]


def test_readme_links_the_developer_docs():
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    assert "(docs/architecture.md)" in readme and "(CONTRIBUTING.md)" in readme


def test_pre_commit_runs_the_ruff_version_pinned_for_ci():
    pyproject = (REPO / "pyproject.toml").read_text(encoding="utf-8")
    dev = re.search(r"^dev\s*=\s*\[(.*?)\]", pyproject, re.M | re.S)
    assert dev, "pyproject.toml: no dev extra"
    pinned = re.findall(r'"ruff==([0-9][^"]*)"', dev.group(1))
    hook = re.findall(r"ruff==([0-9][^\"'\s\]]*)", (REPO / ".pre-commit-config.yaml").read_text(encoding="utf-8"))
    assert len(pinned) == 1, "pyproject.toml: pin ruff to one exact version (ruff==X.Y.Z) in the dev extra"
    assert hook == pinned, f".pre-commit-config.yaml runs ruff {hook}, pyproject's dev extra pins {pinned}"


@pytest.mark.parametrize("path", sorted((REPO / "datasets").glob("*.toml")), ids=lambda p: p.name)
def test_every_committed_spec_loads(path):
    load_spec(path)  # strict: an unknown key or a bad value raises, naming it


@pytest.mark.parametrize("doc, kind", [("README.md", "compact"), ("docs/results.md", "full")])
def test_results_blocks_are_generated_from_the_committed_studies(doc, kind):
    """The results tables of the README (compact) and of docs/results.md (full) are the committed
    studies', by construction: ``covpr bench rebuild DIR --readme FILE`` writes each block, and it must
    equal what the records give."""
    import json

    from covpr.study.report import FULL_BEGIN, README_BEGIN, README_END, readme_summary, study_summary

    marker, make = (README_BEGIN, readme_summary) if kind == "compact" else (FULL_BEGIN, study_summary)
    text = (REPO / doc).read_text()
    head = re.escape(marker.split("{folder}")[0])
    folders = re.findall(head + r"(\S+) ", text)
    assert "docs/results/indoor" in folders  # the study of the strong-descriptor regime
    for folder in folders:
        begin = marker.format(folder=folder)
        start = text.index(begin) + len(begin) + 1
        block = text[start: text.index(README_END, start)]
        results = json.loads((REPO / folder / "results.json").read_text())
        assert block == make(results), folder


def test_readme_block_of_a_gated_study_has_its_gate_targets_and_two_blocks_are_kept_apart():
    import json

    from covpr.study.report import README_BEGIN, README_END, replace_readme_block, study_summary

    results = json.loads((REPO / "docs" / "results" / "gates_covpr_indoor" / "results.json").read_text())
    block = study_summary(results)
    assert "Gated fusion on the single-agent model" in block and "`srf-tau`" in block
    assert "no decided loss (sweep, heading)" in block
    doc = "\n".join([README_BEGIN.format(folder="a"), "old a", README_END, "between",
                      README_BEGIN.format(folder="b"), "old b", README_END, ""])
    doc = replace_readme_block(replace_readme_block(doc, "b", "new b\n"), "a", "new a\n")
    assert doc.split("\n")[1:3] == ["new a", README_END] and "between" in doc and "new b" in doc
    assert "old" not in doc
