"""Semantic class ids stored in every mesh node's ``metadata["class_id"]`` (0 = unknown)."""

from __future__ import annotations

CLASS_IDS: dict[str, int] = {
    "unknown": 0, "floor": 1, "wall": 2, "ceiling": 3, "door_frame": 4, "light_fixture": 5,
    "table": 6, "chair": 7, "sofa": 8, "bed": 9, "shelf": 10, "cabinet": 11, "desk": 12, "monitor": 13,
    "plant": 14, "lamp": 15, "rug": 16, "painting": 17, "sign": 18, "whiteboard": 19, "column": 20,
    "partition": 21, "counter": 22, "bench": 23, "poster": 24, "exterior": 25,
}
CLASS_NAMES: dict[int, str] = {v: k for k, v in CLASS_IDS.items()}

# classes that stand on the floor and block robots (rugs are driven over; wall-mounted items are flush)
BLOCKING = frozenset({"table", "chair", "sofa", "bed", "shelf", "cabinet", "desk", "plant", "lamp", "column",
                      "partition", "counter", "bench"})
WALL_MOUNTED = frozenset({"painting", "sign", "whiteboard", "poster"})
