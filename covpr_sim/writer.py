"""Writing a dataset folder: work-unit results, resumption, and the manifest (written last, atomically).

While a dataset is being built, ``<out>/.partial/`` holds one JSON result per finished work unit (its
records and the sha256 of the files it wrote). A unit's files are written before its result, so after a
crash or kill a resumed run redoes exactly the unfinished units, which write the same bytes again. The
final step assembles the JSON-lines files, removes ``.partial`` and renames the manifest into place:

    manifest.json.tmp written  ->  .partial removed  ->  manifest.json renamed into place

so a folder with ``manifest.json`` is complete and clean, and a crash between the last two steps is
finished by the next ``--resume``.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from .errors import UsageError
from .records import (
    DATABASE_JSONL,
    MANIFEST_FILE,
    QUERIES_JSONL,
    Frame,
    Manifest,
    QueryGroup,
    dumps,
    write_atomic,
)

PARTIAL_DIR = ".partial"
SPEC_STAMP = PARTIAL_DIR + "/spec_sha256"


def prepare_output(out: Path, spec_sha: str, resume: bool) -> bool:
    """Check/create the output folder. Returns True when the dataset is already complete.

    A non-empty folder is refused unless ``resume``; resuming a folder made from another spec is refused.
    """
    tmp_manifest = out / (MANIFEST_FILE + ".tmp")
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a folder")
    if out.exists() and any(out.iterdir()):
        if not resume:
            raise UsageError(f"--out: {out} is not empty; pass --resume to continue an interrupted run")
        stamp = out / SPEC_STAMP
        if (out / MANIFEST_FILE).exists():
            existing = json.loads((out / MANIFEST_FILE).read_text())
            if existing.get("spec_sha256") != spec_sha:
                raise UsageError(f"--resume: {out} holds a complete dataset of another spec")
            return True
        if stamp.exists():
            if stamp.read_text().strip() != spec_sha:
                raise UsageError(f"--resume: {out} was started with another spec (or other --set values)")
        elif tmp_manifest.exists():
            if json.loads(tmp_manifest.read_text()).get("spec_sha256") != spec_sha:
                raise UsageError(f"--resume: {out} was started with another spec")
            os.replace(tmp_manifest, out / MANIFEST_FILE)  # crash between cleanup and rename: finish it
            return True
        else:
            raise UsageError(f"--resume: {out} is not an interrupted covpr-sim dataset (no {SPEC_STAMP})")
    (out / PARTIAL_DIR).mkdir(parents=True, exist_ok=True)
    write_atomic(out / SPEC_STAMP, spec_sha + "\n")
    return False


def unit_path(out: Path, unit_id: str) -> Path:
    return out / PARTIAL_DIR / f"{unit_id}.json"


def load_unit(out: Path, unit_id: str) -> dict[str, Any] | None:
    """The saved result of a finished work unit, or None."""
    p = unit_path(out, unit_id)
    if not p.exists():
        return None
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError:
        return None  # cannot happen with atomic writes, but a bad result is simply redone


def save_unit(out: Path, unit_id: str, result: dict[str, Any]) -> None:
    p = unit_path(out, unit_id)
    p.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(p, dumps(result))


def write_bytes(out: Path, rel: str, data: bytes, hashes: dict[str, str]) -> None:
    """Write one dataset file and record its sha256 (computed from memory, not re-read)."""
    p = out / rel
    p.parent.mkdir(parents=True, exist_ok=True)
    with open(p, "wb") as f:
        f.write(data)
    hashes[rel] = hashlib.sha256(data).hexdigest()


def finish(
    out: Path,
    *,
    name: str,
    code_version: str,
    spec: dict[str, Any],
    spec_sha: str,
    seed: int,
    splits: dict[str, tuple[str, ...]],
    database: dict[str, Iterable[Frame]],
    queries: dict[str, Iterable[QueryGroup]],
    files: dict[str, str],
) -> Manifest:
    """Write the JSON-lines files and the manifest; remove the work-unit results."""
    files = dict(files)
    counts: dict[str, dict[str, int]] = {}
    for split in splits:
        db = list(database.get(split, ()))
        qs = list(queries.get(split, ()))
        for rel, recs in ((DATABASE_JSONL.format(split=split), db), (QUERIES_JSONL.format(split=split), qs)):
            text = "".join(dumps(r.to_dict()) + "\n" for r in recs).encode("utf-8")
            write_bytes(out, rel, text, files)
        counts[split] = {
            "scenes": len(splits[split]),
            "database": len(db),
            "queries": len(qs),
            "images": len(db) + sum(len(g.agents) for g in qs),
        }
    manifest = Manifest(name=name, code_version=code_version, spec=spec, spec_sha256=spec_sha, seed=seed,
                        splits=splits, counts=counts, files=files)
    tmp = out / (MANIFEST_FILE + ".tmp")
    write_atomic(tmp, json.dumps(manifest.to_dict(), indent=1, sort_keys=True) + "\n")
    shutil.rmtree(out / PARTIAL_DIR, ignore_errors=True)
    os.replace(tmp, out / MANIFEST_FILE)
    return manifest
