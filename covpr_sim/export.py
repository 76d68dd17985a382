"""Export to other codebases' layouts.

``vg``: the folder-and-filename layout of the deep-visual-geo-localization benchmark (Berton et al.) and
the VPR codebases that share it::

    <out>/images/<split>/database/@<east>@<north>@@@@@<frame_id>@@<heading>@<pitch>@@<height>@@<scene_id>@.jpg
    <out>/images/<split>/queries/...   (the ego image of every query group)

Fields follow ``@ UTM_east @ UTM_north @ zone @ letter @ lat @ lon @ pano_id @ tile @ heading @ pitch @ roll
@ height @ timestamp @ note @``. "UTM" east/north are our x/y in metres with each scene shifted by
``SCENE_OFFSET_M`` along x, so that no positive radius used by those codebases (25 m by default) joins two
scenes. Heading/pitch in degrees. Images become JPEG (quality 95), as those loaders glob ``*.jpg``.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import cv2

from .errors import UsageError
from .imageio import encode_jpeg, imread, write_file
from .records import Frame, read_manifest, read_split, resolve_in

SCENE_OFFSET_M = 10_000.0
FORMATS = ("vg",)


def vg_name(frame: Frame, scene_index: int) -> str:
    p = frame.pose
    east = p.x_m + SCENE_OFFSET_M * scene_index
    fields = [f"{east:.4f}", f"{p.y_m:.4f}", "", "", "", "", frame.frame_id, "",
              f"{math.degrees(p.yaw_rad) % 360:.2f}", f"{math.degrees(p.pitch_rad):.2f}", "", f"{p.z_m:.3f}", "",
              frame.scene_id]
    return "@" + "@".join(fields) + "@.jpg"


def export(root: str | os.PathLike, out: str | os.PathLike, fmt: str = "vg", force: bool = False) -> dict[str, int]:
    """Export the dataset at ``root`` to ``out``; returns image counts per split and kind."""
    if fmt not in FORMATS:
        raise UsageError(f"--format: unknown {fmt!r}; allowed: {', '.join(FORMATS)}")
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not force:
        raise UsageError(f"--out: {out} is not empty; pass --force to write into it")
    manifest = read_manifest(root)
    scene_index = {sid: i for i, sid in enumerate(s for ids in manifest.splits.values() for s in ids)}
    counts: dict[str, int] = {}
    for split in manifest.splits:
        db, groups = read_split(root, split, manifest)
        for kind, frames in (("database", db), ("queries", [g.ego for g in groups])):
            folder = out / "images" / split / kind
            folder.mkdir(parents=True, exist_ok=True)
            for f in frames:
                img = imread(resolve_in(root, f.rgb), cv2.IMREAD_COLOR)
                if img is None:
                    raise UsageError(f"{f.rgb}: does not decode; run covpr-sim validate")
                write_file(folder / vg_name(f, scene_index[f.scene_id]), encode_jpeg(img, 95))  # raises on failure
            counts[f"{split}/{kind}"] = len(frames)
    return counts
