"""``covpr-sim validate``: is a dataset folder complete and intact? Returns a list of problems (empty = ok).

Checks, in order: the manifest (format version, paths inside the folder, scene-disjoint splits); every
listed file exists as a regular file inside the folder (not a symbolic link) with its sha256, and nothing
unlisted lies beside them; the JSON-lines records parse, their counts match the manifest and they point at
listed images; every image decodes with the spec's size (depth: 16-bit); every camera stands in its scene's free space,
``camera.height_m`` above the floor under it (the scene's ``free_space.npz`` ``floor_z_m``, or z = 0 where
it has none), within ``CAMERA_Z_TOLERANCE_M``: a camera at the main floor's height over a raised level is
under or inside geometry; query groups are well formed (team size, agent order, distances that match the
poses, an ego positive within the positive radius).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .records import (  # noqa: F401 - CAMERA_Z_TOLERANCE_M re-exported: it was defined here
    CAMERA_Z_TOLERANCE_M,
    MANIFEST_FILE,
    SYMLINK_PROBLEM,
    RecordError,
    read_manifest,
    read_split,
    sha256_file,
    split_problems,
)
from .spec import spec_from_data

MAX_PROBLEMS = 50


def _linked(root: Path, rel: str) -> bool:
    """Is ``root/rel`` or any folder on the way to it (below ``root``) a symbolic link?"""
    p = root
    for part in rel.split("/"):
        p = p / part
        if p.is_symlink():
            return True
    return False


def validate(root: str | os.PathLike, check_images: bool = True) -> list[str]:
    root = Path(root)
    try:
        manifest = read_manifest(root)
    except RecordError as e:
        return [str(e)]
    problems: list[str] = []

    def bad(msg: str) -> bool:
        problems.append(msg)
        return len(problems) >= MAX_PROBLEMS

    try:
        spec = spec_from_data(dict(manifest.spec))
    except (RecordError, ValueError) as e:
        return [f"manifest.spec: {e}"]

    # files: listed ones exist and match; nothing unlisted
    real_root = root.resolve()
    for rel, sha in manifest.files.items():
        p = root / rel
        if _linked(root, rel) or (p.exists() and not p.resolve().is_relative_to(real_root)):
            if bad(f"{rel}: {SYMLINK_PROBLEM}"):
                return problems
        elif not p.is_file():
            if bad(f"{rel}: missing"):
                return problems
        elif sha256_file(p) != sha:
            if bad(f"{rel}: sha256 differs from the manifest (corrupted or modified)"):
                return problems
    listed = set(manifest.files) | {MANIFEST_FILE}
    for dirpath, _, names in os.walk(root):
        for n in names:
            rel = os.path.relpath(os.path.join(dirpath, n), root).replace(os.sep, "/")
            if rel not in listed and bad(f"{rel}: not listed in the manifest"):
                return problems

    intr = spec.camera.intrinsics

    def check_image(rel: str, depth: bool) -> str | None:
        if rel not in manifest.files:
            return f"{rel}: referenced by a record but not listed in the manifest"
        if not check_images or not (root / rel).is_file():
            return None
        import cv2

        from .imageio import imread

        img = imread(root / rel, cv2.IMREAD_UNCHANGED)
        if img is None:
            return f"{rel}: does not decode as an image"
        want = (intr.height, intr.width) if depth else (intr.height, intr.width, 3)
        if img.shape != want or img.dtype != (np.uint16 if depth else np.uint8):
            return f"{rel}: expected {'x'.join(map(str, want))} {'uint16' if depth else 'uint8'}, got {img.shape} {img.dtype}"
        return None

    for split in manifest.splits:
        try:
            db, groups = read_split(root, split, verify=False)
        except (RecordError, OSError) as e:
            if bad(f"{split}: {e}"):
                return problems
            continue
        counts = manifest.counts.get(split, {})
        if counts.get("database") != len(db) or counts.get("queries") != len(groups):
            bad(f"{split}: {len(db)} database frames and {len(groups)} query groups, manifest says "
                f"{counts.get('database')} and {counts.get('queries')}")
        # the same checks every reader runs (records.split_problems), here listed rather than raised
        for msg in split_problems(root, manifest, split, db, groups, check_image=check_image, verify_files=False):
            if bad(msg):
                return problems
    return problems
