"""The positive control's dataset knobs on a tiny dataset: the ego image alone is degraded (and recorded),
every collaborator sees at least ``queries.min_overlap`` of the ego's view, and the spec loads."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from covpr_sim.cli import main as sim_main
from covpr_sim.spec import load_spec

pytestmark = [pytest.mark.gl, pytest.mark.e2e]
REPO = Path(__file__).resolve().parents[1]
SPEC = REPO / "datasets" / "positive_control.toml"


def _sharpness(path: Path) -> float:
    g = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE).astype(np.float32)
    return float(cv2.Laplacian(g, cv2.CV_32F).var())


def test_ego_only_is_degraded_and_collaborators_share_the_view(tmp_path):
    spec = load_spec(SPEC)
    assert spec.queries.min_overlap >= 0.5 and spec.queries.distance_m[1] <= 1.0 and spec.scenes.test >= 12
    out = tmp_path / "pc"
    sets = ["scenes.test=1", "queries.test=8", "camera.width=64", "camera.height=64", "database.spacing_m=2.0",
            "appearance.ego_degrade_prob=0.5"]
    assert sim_main(["generate", str(SPEC), "--out", str(out), *[x for s in sets for x in ("--set", s)]]) == 0
    rows = [json.loads(x) for x in (out / "test" / "queries.jsonl").read_text().splitlines()]
    flags = [r["condition"]["ego_degraded"] for r in rows]
    assert True in flags and False in flags
    for r, degraded in zip(rows, flags, strict=True):
        assert min(r["overlap"]) >= 0.5
        ego, mate = (out / a["rgb"] for a in r["agents"])
        ratio = _sharpness(ego) / max(_sharpness(mate), 1e-6)
        assert (ratio < 0.2) if degraded else (ratio > 0.2), (r["query_id"], ratio)
