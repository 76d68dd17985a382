"""Image files of the dataset format: RGB as 8-bit PNG, depth as 16-bit PNG in millimetres (0 = no hit).

PNG bytes depend only on the pixels and the fixed compression level, so equal images give equal files.
Every image is encoded in memory and written with plain file I/O, so a failed write (read-only folder, full
disk) raises an OSError naming the file, never a silent ``False`` as ``cv2.imwrite`` returns.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Iterator

import cv2
import numpy as np

# zlib settings, fixed so that files are byte-stable. RGB frames are textured and noisy, so string matching
# finds little: Huffman coding alone encodes a 200 px frame 1.24x faster than the default strategy at
# level 1 (1.81x faster than level 3) with files 10 % (5 %) smaller (benchmarks/png_encode.py). Depth maps
# are smooth, and matching pays off there.
PNG_COMPRESSION = 1
RGB_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION, cv2.IMWRITE_PNG_STRATEGY,
                  cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]
DEPTH_MAX_M = 65.535  # 16-bit millimetres


def encode_rgb_png(rgb: np.ndarray) -> bytes:
    """rgb: (H, W, 3) uint8 -> PNG bytes."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb: expected (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]), RGB_PNG_PARAMS)
    if not ok:
        raise ValueError(f"rgb: OpenCV could not encode a {rgb.shape} image as PNG")
    return buf.tobytes()


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) float metres -> (H, W) uint16 millimetres, 0 = no hit; beyond 65.535 m is stored as no hit."""
    d = np.asarray(depth_m, dtype=np.float64)
    mm = np.rint(d * 1000.0)
    mm[(d <= 0) | (d > DEPTH_MAX_M) | ~np.isfinite(d)] = 0
    return mm.astype(np.uint16)


def encode_depth_png(depth_m: np.ndarray) -> bytes:
    """(H, W) float metres -> 16-bit PNG bytes (millimetres)."""
    ok, buf = cv2.imencode(".png", depth_to_mm(depth_m), [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
    if not ok:
        raise ValueError(f"depth: OpenCV could not encode a {np.shape(depth_m)} depth map as PNG")
    return buf.tobytes()


def encode_jpeg(bgr: np.ndarray, quality: int = 95) -> bytes:
    """(H, W, 3) uint8 BGR (OpenCV order, as cv2.imread returns) -> JPEG bytes (export only: never depth)."""
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError(f"image: OpenCV could not encode a {bgr.shape} image as JPEG")
    return buf.tobytes()


def write_file(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` (parent folders created); an error raises OSError naming the path."""
    from .errors import naming

    os.makedirs(os.path.dirname(os.fspath(path)) or ".", exist_ok=True)
    with naming(path), open(path, "wb") as f:
        f.write(data)



def write_rgb_png(path: str | os.PathLike, rgb: np.ndarray) -> None:
    write_file(path, encode_rgb_png(rgb))


def write_depth_png(path: str | os.PathLike, depth_m: np.ndarray) -> None:
    write_file(path, encode_depth_png(depth_m))


_quiet_lock = threading.Lock()
_quiet_users = [0, 0]  # callers inside quiet_opencv(), the log level to restore


@contextlib.contextmanager
def quiet_opencv() -> Iterator[None]:
    """OpenCV's own log lines off inside the block (``[ WARN:0@..] ... imread_(...): can't open/read file``,
    ``[ERROR:0@..] ... readHeader``): readers give their own one-line error instead."""
    from cv2.utils import logging as cvlog

    with _quiet_lock:
        if _quiet_users[0] == 0:
            _quiet_users[1] = cvlog.getLogLevel()
            cvlog.setLogLevel(cvlog.LOG_LEVEL_SILENT)
        _quiet_users[0] += 1
    try:
        yield
    finally:
        with _quiet_lock:
            _quiet_users[0] -= 1
            if _quiet_users[0] == 0:
                cvlog.setLogLevel(_quiet_users[1])


def imread(path: str | os.PathLike, flags: int = cv2.IMREAD_COLOR) -> np.ndarray | None:
    """``cv2.imread`` without OpenCV's log lines on stderr: the decoded image, or None when the file is
    missing, unreadable or does not decode (the caller names the file in its own error)."""
    try:
        data = np.fromfile(os.fspath(path), np.uint8)
    except OSError:
        return None
    if data.size == 0:
        return None
    with quiet_opencv():
        return cv2.imdecode(data, flags)


def read_rgb(path: str | os.PathLike) -> np.ndarray:
    """(H, W, 3) uint8 RGB; raises ValueError if the file does not decode."""
    img = imread(path, cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: not a readable image")
    return np.ascontiguousarray(img[..., ::-1])


def read_depth(path: str | os.PathLike) -> np.ndarray:
    """(H, W) float32 metres, 0 = no hit."""
    img = imread(path, cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        raise ValueError(f"{path}: not a 16-bit single-channel depth PNG")
    return img.astype(np.float32) / 1000.0
