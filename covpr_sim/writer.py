"""Writing a dataset folder: work-unit results, resumption, and the manifest (written last, atomically).

While a dataset is being built, ``<out>/.partial/`` holds the spec stamp (``.partial/spec_sha256``) and one
JSON result per finished work unit (its records and the sha256 of the files it wrote). A unit's files are
written before its result, so after a crash or kill a resumed run redoes exactly the unfinished units, which
write the same bytes again. The final step runs in this order::

    JSON-lines files written -> manifest.json.tmp written -> unit results removed -> spec stamp removed
        -> .partial removed -> manifest.json.tmp renamed to manifest.json

A folder is therefore always in exactly one of these states (:func:`folder_state`), and each is either
resumable or complete, never "complete with leftovers":

- ``empty``: nothing yet (or no folder);
- ``building``: the stamp, no ``manifest.json.tmp``: ``--resume`` continues the unfinished units;
- ``finishing``: ``manifest.json.tmp`` (written only once every file is in place), with or without what is
  left of ``.partial``: ``--resume`` finishes the cleanup in the same order and renames the manifest;
- ``complete``: ``manifest.json``, nothing else of the build left.

Anything else (files but no stamp and no manifest) is not an interrupted covpr-sim dataset and is refused.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from .errors import UsageError, naming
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
TMP_MANIFEST = MANIFEST_FILE + ".tmp"


def folder_state(out: Path) -> str:
    """``empty``, ``building``, ``finishing``, ``complete`` or ``foreign`` (see the module docstring)."""
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        return "empty"
    if (out / MANIFEST_FILE).exists():
        return "complete" if not (out / PARTIAL_DIR).exists() and not (out / TMP_MANIFEST).exists() else "foreign"
    if (out / TMP_MANIFEST).is_file():
        return "finishing"
    if (out / SPEC_STAMP).is_file():
        return "building"
    return "foreign"


def _spec_of(path: Path) -> str | None:
    try:
        return json.loads(path.read_text(encoding="utf-8")).get("spec_sha256")
    except (OSError, ValueError, AttributeError):
        return None


def prepare_output(out: Path, spec_sha: str, resume: bool) -> bool:
    """Check/create the output folder. Returns True when the dataset is complete (already, or after finishing
    an interrupted final step).

    A non-empty folder is refused unless ``resume``; resuming a folder made from another spec is refused.
    """
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out: {out} exists and is not a folder")
    state = folder_state(out)
    if state != "empty" and not resume:
        raise UsageError(f"--out: {out} is not empty; pass --resume to continue an interrupted run")
    if state == "complete":
        if _spec_of(out / MANIFEST_FILE) != spec_sha:
            raise UsageError(f"--resume: {out} holds a complete dataset of another spec")
        return True
    if state == "finishing":
        stamp = out / SPEC_STAMP
        if _spec_of(out / TMP_MANIFEST) != spec_sha or (stamp.is_file() and stamp.read_text().strip() != spec_sha):
            raise UsageError(f"--resume: {out} was started with another spec (or other --set values)")
        complete(out)  # the crash came during the final cleanup: finish it in order
        return True
    if state == "building":
        if (out / SPEC_STAMP).read_text().strip() != spec_sha:
            raise UsageError(f"--resume: {out} was started with another spec (or other --set values)")
        return False
    if state == "foreign" and (out / MANIFEST_FILE).exists():
        raise UsageError(f"--resume: {out} holds {MANIFEST_FILE} beside build leftovers ({PARTIAL_DIR} or "
                         f"{TMP_MANIFEST}), which this writer never leaves; run covpr-sim validate")
    if state == "foreign":
        raise UsageError(f"--resume: {out} is not an interrupted covpr-sim dataset (no {SPEC_STAMP})")
    try:
        (out / PARTIAL_DIR).mkdir(parents=True, exist_ok=True)
        write_atomic(out / SPEC_STAMP, spec_sha + "\n")
    except OSError as e:
        raise UsageError(f"--out: cannot write into {out} ({e.strerror or type(e).__name__})") from None
    return False


def complete(out: Path) -> None:
    """The last steps after ``manifest.json.tmp`` is written: unit results, then the stamp, then ``.partial``
    itself are removed, then the manifest is renamed into place. Rerunnable from any point (resume)."""
    part = out / PARTIAL_DIR
    stamp = out / SPEC_STAMP
    if part.is_dir():
        for p in sorted(part.rglob("*"), key=lambda q: len(q.parts), reverse=True):  # files before folders
            if p == stamp:
                continue
            if p.is_dir() and not p.is_symlink():
                p.rmdir()
            else:
                p.unlink()
        if stamp.exists():
            stamp.unlink()
        part.rmdir()
    os.replace(out / TMP_MANIFEST, out / MANIFEST_FILE)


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
    with naming(p), open(p, "wb") as f:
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
    write_atomic(out / TMP_MANIFEST, json.dumps(manifest.to_dict(), indent=1, sort_keys=True) + "\n")
    complete(out)
    return manifest
