"""Decoded images kept in memory as uint8 tensors, so no epoch decodes a PNG twice.

RGB 8-bit PNGs are decoded with OpenCV (BGR -> RGB) and resized to ``size x size`` (INTER_AREA).
Memory: 3 x size^2 bytes per image (49 KB at 128 px, 120 KB at 200 px; 10k images at 200 px = 1.2 GB).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from covpr_sim.imageio import imread
from covpr_sim.records import RecordError

from ..config import check_fits
from .reader import DatasetSplit


def decode_rgb(path: Path, size: int) -> np.ndarray:
    """One RGB PNG -> (size, size, 3) uint8."""
    img = imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise RecordError(f"{path}: missing or not a readable image")
    if img.shape[0] != size or img.shape[1] != size:
        img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    return img[:, :, ::-1]


def load_images(paths: list[Path], size: int, threads: int = 2) -> torch.Tensor:
    """Decode ``paths`` into one (M, 3, size, size) uint8 tensor (OpenCV releases the GIL: threads help)."""
    out = np.empty((len(paths), size, size, 3), np.uint8)

    def work(i: int) -> None:
        out[i] = decode_rgb(paths[i], size)

    with ThreadPoolExecutor(max_workers=max(1, threads)) as ex:
        list(ex.map(work, range(len(paths))))
    return torch.from_numpy(out).permute(0, 3, 1, 2).contiguous()


@dataclass(frozen=True)
class SplitImages:
    """All images of one split, decoded once.

    database    : (Ndb, 3, S, S) uint8 RGB, row i = split.database[i].
    agents      : (A, 3, S, S) uint8 RGB of every query agent, flattened.
    agent_index : (Q, N_max + 1) int64 row of ``agents`` for query q's agent k, -1 = padding.
    """

    database: torch.Tensor
    agents: torch.Tensor
    agent_index: torch.Tensor

    @property
    def agent_valid(self) -> torch.Tensor:
        """(Q, N_max + 1) bool."""
        return self.agent_index >= 0


def load_split_images(split: DatasetSplit, size: int, threads: int = 2) -> SplitImages:
    """Decode every image of ``split``; refused up front (naming data.image_size) when the cache cannot fit."""
    n = len(split.database) + sum(len(q.agents) for q in split.queries)
    check_fits("data.image_size", f"caching {n} images of {split.split} at {size} px", 3 * size * size * n)
    db = load_images([split.image_path(f) for f in split.database], size, threads)
    paths: list[Path] = []
    index = torch.full((len(split.queries), split.max_agents), -1, dtype=torch.int64)
    for q, group in enumerate(split.queries):
        for k, frame in enumerate(group.agents):
            index[q, k] = len(paths)
            paths.append(split.image_path(frame))
    agents = load_images(paths, size, threads) if paths else torch.zeros(0, 3, size, size, dtype=torch.uint8)
    return SplitImages(db, agents, index)
