"""Records that cross module and process boundaries, and the on-disk dataset layout.

This module is the contract between the simulator (which writes datasets) and every reader (the
training stack, ``validate``, ``export``). It imports only the standard library and numpy.

Conventions (stated once here and in the README; everything else points to this docstring)
------------------------------------------------------------------------------------------
- World frame: right-handed, **Z up**, metres. The floor is the plane z = 0.
- Pose of a camera: position ``(x_m, y_m, z_m)``; ``yaw_rad`` counter-clockwise about +Z measured from +X
  (yaw 0 looks along +X, yaw pi/2 along +Y); ``pitch_rad`` 0 = level, positive looks up. Robots are
  upright: there is no roll.
- Camera body frame (see :mod:`covpr_sim.geometry`): x forward, y left, z up. The renderer's OpenGL
  camera frame (looks along -Z, +Y up) is private to :mod:`covpr_sim.render.renderer`.
- Intrinsics: pinhole, ``width x height`` pixels, horizontal field of view ``hfov_deg``, square pixels,
  principal point at the image centre. Pixel (u, v): u to the right, v down, pixel centres at +0.5.
- Depth: metres along the optical axis (not along the ray), 0 = no hit. On disk: 16-bit PNG in
  millimetres. RGB: 8-bit PNG. Never JPEG.
- Randomness: every stochastic function takes a ``numpy.random.Generator``; seeds derive per scene and
  per item from the spec seed (:func:`derive_seed`), so output never depends on worker count or order.

On-disk layout (docs/architecture.md section 4)
----------------------------------------------
::

    <out>/manifest.json                                  written last, atomically: presence = complete
    <out>/scenes/<scene_id>/scene.json | scene.glb | free_space.npz
    <out>/<split>/database.jsonl                         one Frame per line
    <out>/<split>/queries.jsonl                          one QueryGroup per line
    <out>/<split>/database/<scene_id>/<frame_id>.png
    <out>/<split>/queries/<scene_id>/<query_id>/a<k>.png k = 0 ego, 1..N collaborators
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from .errors import naming

FORMAT_VERSION = 1
SPLITS = ("train", "val", "test")

# --- path templates: the on-disk format as code, in one place ------------------------------------
MANIFEST_FILE = "manifest.json"
SCENE_DIR = "scenes/{scene_id}"
SCENE_JSON = SCENE_DIR + "/scene.json"
SCENE_GLB = SCENE_DIR + "/scene.glb"
FREE_SPACE_NPZ = SCENE_DIR + "/free_space.npz"
DATABASE_JSONL = "{split}/database.jsonl"
QUERIES_JSONL = "{split}/queries.jsonl"
DATABASE_RGB = "{split}/database/{scene_id}/{frame_id}.png"
DATABASE_DEPTH = "{split}/database/{scene_id}/{frame_id}.depth.png"
QUERY_RGB = "{split}/queries/{scene_id}/{query_id}/a{agent}.png"
QUERY_DEPTH = "{split}/queries/{scene_id}/{query_id}/a{agent}.depth.png"


class RecordError(ValueError):
    """A record or file violates the dataset contract. The message names the field and what is allowed."""


# --- small validation helpers -----------------------------------------------------------------------


def _finite(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise RecordError(f"{name}: expected a finite number, got {value!r}")
    return float(value)


def _ident(name: str, value: Any) -> str:
    """Identifiers become path components: letters, digits, '_', '-' and '.' only, not '.' or '..'."""
    if not isinstance(value, str) or not value or value in (".", ".."):
        raise RecordError(f"{name}: expected a non-empty identifier, got {value!r}")
    if not all(c.isalnum() or c in "_-." for c in value):
        raise RecordError(f"{name}: only letters, digits, '_', '-' and '.' are allowed, got {value!r}")
    return value


def check_relpath(name: str, value: Any) -> str:
    """Return ``value`` if it is a relative POSIX path that stays inside the dataset folder."""
    if not isinstance(value, str) or not value:
        raise RecordError(f"{name}: expected a relative path, got {value!r}")
    p = PurePosixPath(value)
    if p.is_absolute() or value.startswith(("/", "\\")) or ":" in p.parts[0] or "\\" in value:
        raise RecordError(f"{name}: absolute paths are not allowed, got {value!r}")
    if any(part == ".." for part in p.parts):
        raise RecordError(f"{name}: path escapes the dataset folder, got {value!r}")
    return value


def resolve_in(root: str | os.PathLike, relpath: str, name: str = "path") -> Path:
    """``root / relpath`` after checking that ``relpath`` cannot escape ``root``."""
    return Path(root) / check_relpath(name, relpath)


def _require(d: Mapping[str, Any], keys: Iterable[str], what: str) -> None:
    if not isinstance(d, Mapping):
        raise RecordError(f"{what}: expected an object, got {type(d).__name__}")
    keys = tuple(keys)
    missing = [k for k in keys if k not in d]
    if missing:
        raise RecordError(f"{what}: missing field(s) {', '.join(missing)}")
    extra = sorted(set(d) - set(keys))
    if extra:
        raise RecordError(f"{what}: unknown field(s) {', '.join(extra)}; allowed: {', '.join(keys)}")


# --- records -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Pose:
    """Camera pose in the world frame (module docstring): metres and radians."""

    x_m: float
    y_m: float
    z_m: float
    yaw_rad: float
    pitch_rad: float = 0.0

    def __post_init__(self) -> None:
        for f in ("x_m", "y_m", "z_m", "yaw_rad", "pitch_rad"):
            object.__setattr__(self, f, _finite(f"pose.{f}", getattr(self, f)))

    @property
    def position(self) -> tuple[float, float, float]:
        """(x_m, y_m, z_m)."""
        return (self.x_m, self.y_m, self.z_m)

    def to_dict(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in ("x_m", "y_m", "z_m", "yaw_rad", "pitch_rad")}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Pose:
        _require(d, ("x_m", "y_m", "z_m", "yaw_rad", "pitch_rad"), "pose")
        return cls(**d)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole camera: ``width x height`` pixels, horizontal FOV ``hfov_deg`` in (0, 180), square pixels."""

    width: int
    height: int
    hfov_deg: float

    def __post_init__(self) -> None:
        for f in ("width", "height"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 8192:
                raise RecordError(f"camera.{f}: expected an integer number of pixels in 1..8192, got {v!r}")
        h = _finite("camera.hfov_deg", self.hfov_deg)
        if not 0.0 < h < 180.0:
            raise RecordError(f"camera.hfov_deg: expected degrees strictly between 0 and 180, got {h!r}")
        object.__setattr__(self, "hfov_deg", h)

    @property
    def fx(self) -> float:
        """Focal length in pixels (fx = fy)."""
        return 0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def fy(self) -> float:
        return self.fx

    @property
    def cx(self) -> float:
        return self.width / 2.0

    @property
    def cy(self) -> float:
        return self.height / 2.0

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.height / (2.0 * self.fy)))

    def matrix(self) -> list[list[float]]:
        """3x3 calibration matrix K (pixels), as nested lists (np.asarray it)."""
        return [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]]

    def to_dict(self) -> dict[str, Any]:
        return {"width": self.width, "height": self.height, "hfov_deg": self.hfov_deg}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CameraIntrinsics:
        _require(d, ("width", "height", "hfov_deg"), "camera")
        return cls(**d)


@dataclass(frozen=True)
class Frame:
    """One rendered image with its pose. ``rgb``/``depth`` are paths relative to the dataset folder."""

    frame_id: str
    scene_id: str
    agent: int
    pose: Pose
    rgb: str
    depth: str | None = None

    def __post_init__(self) -> None:
        _ident("frame_id", self.frame_id)
        _ident("scene_id", self.scene_id)
        if isinstance(self.agent, bool) or not isinstance(self.agent, int) or self.agent < 0:
            raise RecordError(f"agent: expected a non-negative integer, got {self.agent!r}")
        if not isinstance(self.pose, Pose):
            raise RecordError(f"pose: expected a Pose, got {type(self.pose).__name__}")
        check_relpath("rgb", self.rgb)
        if self.depth is not None:
            check_relpath("depth", self.depth)

    def to_dict(self) -> dict[str, Any]:
        return {
            "frame_id": self.frame_id,
            "scene_id": self.scene_id,
            "agent": self.agent,
            "pose": self.pose.to_dict(),
            "rgb": self.rgb,
            "depth": self.depth,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Frame:
        _require(d, ("frame_id", "scene_id", "agent", "pose", "rgb", "depth"), "frame")
        return cls(**{**d, "pose": Pose.from_dict(d["pose"])})


Scalar = bool | int | float | str


@dataclass(frozen=True)
class QueryGroup:
    """A multi-robot query: ``agents[0]`` is the ego robot, ``agents[1:]`` its N collaborators.

    distance_m : (N,) Euclidean ego-to-collaborator camera distance, metres.
    geodesic_m : (N,) path distance through free space, metres (``inf`` is stored as null when unreachable).
    sees       : (N+1, N+1) bool, ``sees[i][j]`` = agent i's camera sees agent j's body (diagonal False).
    overlap    : (N,) fraction in [0, 1] of the ego's visible surface that collaborator n also sees.
    condition  : what was applied at query time, e.g. ``{"distance_bin_m": 5, "occluder": True}``.
    """

    query_id: str
    scene_id: str
    agents: tuple[Frame, ...]
    distance_m: tuple[float, ...]
    geodesic_m: tuple[float, ...]
    sees: tuple[tuple[bool, ...], ...]
    overlap: tuple[float, ...]
    condition: Mapping[str, Scalar] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _ident("query_id", self.query_id)
        _ident("scene_id", self.scene_id)
        agents = tuple(self.agents)
        if not agents:
            raise RecordError("agents: a query group needs at least the ego agent")
        n = len(agents) - 1
        for k, a in enumerate(agents):
            if not isinstance(a, Frame):
                raise RecordError(f"agents[{k}]: expected a Frame")
            if a.scene_id != self.scene_id:
                raise RecordError(f"agents[{k}].scene_id: {a.scene_id!r} differs from the group's {self.scene_id!r}")
        object.__setattr__(self, "agents", agents)
        for name in ("distance_m", "geodesic_m", "overlap"):
            vals = tuple(getattr(self, name))
            if len(vals) != n:
                raise RecordError(f"{name}: expected {n} value(s), one per collaborator, got {len(vals)}")
            if name == "geodesic_m":
                vals = tuple(
                    math.inf if v is None or v == math.inf else _finite(f"{name}[{i}]", v) for i, v in enumerate(vals)
                )
            else:
                vals = tuple(_finite(f"{name}[{i}]", v) for i, v in enumerate(vals))
            if any(v < 0 for v in vals):
                raise RecordError(f"{name}: values must be >= 0, got {vals}")
            if name == "overlap" and any(v > 1 for v in vals):
                raise RecordError(f"overlap: values must lie in [0, 1], got {vals}")
            object.__setattr__(self, name, vals)
        sees = tuple(tuple(bool(x) for x in row) for row in self.sees)
        if len(sees) != n + 1 or any(len(r) != n + 1 for r in sees):
            raise RecordError(f"sees: expected a {n + 1}x{n + 1} boolean matrix")
        object.__setattr__(self, "sees", sees)
        if not isinstance(self.condition, Mapping):
            raise RecordError("condition: expected an object")
        for k, v in self.condition.items():
            if not isinstance(k, str) or not isinstance(v, (bool, int, float, str)):
                raise RecordError(f"condition.{k}: expected a bool, number or string, got {v!r}")
        object.__setattr__(self, "condition", dict(sorted(self.condition.items())))

    @property
    def ego(self) -> Frame:
        return self.agents[0]

    @property
    def collaborators(self) -> tuple[Frame, ...]:
        return self.agents[1:]

    @property
    def num_collaborators(self) -> int:
        return len(self.agents) - 1

    def to_dict(self) -> dict[str, Any]:
        return {
            "query_id": self.query_id,
            "scene_id": self.scene_id,
            "agents": [a.to_dict() for a in self.agents],
            "distance_m": list(self.distance_m),
            "geodesic_m": [None if math.isinf(v) else v for v in self.geodesic_m],
            "sees": [list(r) for r in self.sees],
            "overlap": list(self.overlap),
            "condition": dict(self.condition),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> QueryGroup:
        keys = ("query_id", "scene_id", "agents", "distance_m", "geodesic_m", "sees", "overlap", "condition")
        _require(d, keys, "query group")
        return cls(**{**d, "agents": tuple(Frame.from_dict(a) for a in d["agents"])})


@dataclass(frozen=True)
class Manifest:
    """The dataset's table of contents; its presence means the dataset is complete.

    spec   : the resolved generation spec (plain JSON data).
    splits : split name -> scene ids (disjoint across splits).
    counts : split name -> {"database": int, "queries": int, "images": int}.
    files  : relative path -> sha256 hex of every file in the dataset except the manifest itself.
    """

    name: str
    code_version: str
    spec: Mapping[str, Any]
    spec_sha256: str
    seed: int
    splits: Mapping[str, tuple[str, ...]]
    counts: Mapping[str, Mapping[str, int]]
    files: Mapping[str, str]
    format_version: int = FORMAT_VERSION

    def __post_init__(self) -> None:
        if self.format_version != FORMAT_VERSION:
            raise RecordError(
                f"format_version: this reader understands version {FORMAT_VERSION}, got {self.format_version!r}"
            )
        seen: dict[str, str] = {}
        for split, scene_ids in self.splits.items():
            if split not in SPLITS:
                raise RecordError(f"splits: unknown split {split!r}; allowed: {', '.join(SPLITS)}")
            for sid in scene_ids:
                _ident(f"splits.{split}", sid)
                if sid in seen:
                    raise RecordError(f"splits: scene {sid!r} is in both {seen[sid]!r} and {split!r}")
                seen[sid] = split
        for path in self.files:
            check_relpath(f"files[{path!r}]", path)
        object.__setattr__(self, "splits", {k: tuple(v) for k, v in self.splits.items()})

    def to_dict(self) -> dict[str, Any]:
        return {
            "format_version": self.format_version,
            "name": self.name,
            "code_version": self.code_version,
            "spec": self.spec,
            "spec_sha256": self.spec_sha256,
            "seed": self.seed,
            "splits": {k: list(v) for k, v in self.splits.items()},
            "counts": self.counts,
            "files": dict(sorted(self.files.items())),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Manifest:
        if isinstance(d, Mapping) and d.get("format_version") != FORMAT_VERSION:
            raise RecordError(
                f"format_version: this reader understands version {FORMAT_VERSION}, "
                f"got {d.get('format_version')!r}"
            )
        keys = ("format_version", "name", "code_version", "spec", "spec_sha256", "seed", "splits", "counts", "files")
        _require(d, keys, "manifest")
        return cls(**d)


# --- JSON helpers: canonical bytes so that equal records give byte-identical files -------------------


def dumps(obj: Any) -> str:
    """Canonical JSON: sorted keys, no whitespace variance, no NaN."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False, ensure_ascii=True)


def write_jsonl(path: str | os.PathLike, records: Iterable[Frame | QueryGroup]) -> None:
    with naming(path), open(path, "w", encoding="utf-8", newline="\n") as f:
        for r in records:
            f.write(dumps(r.to_dict()) + "\n")


def iter_jsonl(path: str | os.PathLike, cls: type[Frame] | type[QueryGroup]) -> Iterator[Any]:
    """Yield records of ``cls`` from a JSON-lines file; errors name the file and line."""
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                yield cls.from_dict(json.loads(line))
            except (json.JSONDecodeError, RecordError, TypeError) as e:
                raise RecordError(f"{path}:{lineno}: {e}") from None
            except RecursionError:
                raise RecordError(f"{path}:{lineno}: nested too deeply") from None


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def write_atomic(path: str | os.PathLike, data: bytes | str) -> None:
    """Write to a temporary sibling, fsync, then rename: readers never see a half-written file, and a failed
    write removes its temporary file (its OSError names ``path``, a full disk's too).

    The temporary file has a random name (``NAME.<random>.tmp``) created exclusively (``tempfile.mkstemp``:
    ``O_CREAT | O_EXCL | O_NOFOLLOW``), so a planted ``NAME.tmp`` or any other link is never written through,
    and two writers of one file never share a temporary file. The rename replaces a link at ``path`` itself,
    never its target. The file gets the mode a plain ``open`` would give (0o666 less the umask)."""
    import tempfile

    path = Path(path)
    payload = data.encode("utf-8") if isinstance(data, str) else data
    try:
        fd, name = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    except OSError as e:  # name the file being written, not the random temporary name
        raise OSError(e.errno, e.strerror or str(e), os.fspath(path)) from None
    tmp = Path(name)
    try:
        with naming(path), os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), 0o666 & ~_umask())
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        try:
            os.replace(tmp, path)
        except OSError as e:  # its names are the temporary file's and the target's: say the target's
            raise OSError(e.errno, e.strerror or str(e), os.fspath(path)) from None
    except BaseException:  # a full disk or a kill: leave no temporary file behind
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def _umask() -> int:
    """The process's umask, read without changing it (``/proc/self/status``; elsewhere set and restored)."""
    with contextlib.suppress(OSError, ValueError, StopIteration):
        with open("/proc/self/status", encoding="ascii") as f:
            return int(next(line for line in f if line.startswith("Umask:")).split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def derive_seed(seed: int, *keys: str | int) -> int:
    """A 63-bit seed derived from the spec seed and a path of keys (scene id, item index, purpose).

    Independent of process, worker count and iteration order: ``derive_seed(7, "train", 3, "db")``.
    """
    h = hashlib.sha256(repr((int(seed), *keys)).encode()).digest()
    return int.from_bytes(h[:8], "little") >> 1


# --- reading a whole dataset --------------------------------------------------------------------------


def read_manifest(root: str | os.PathLike) -> Manifest:
    """Load and check ``<root>/manifest.json``. Raises RecordError if missing (= incomplete) or invalid."""
    return read_manifest_with_sha256(root)[0]


def read_manifest_with_sha256(root: str | os.PathLike) -> tuple[Manifest, str]:
    """The checked manifest and the sha256 of its bytes (what identifies a dataset, e.g. for a training run)."""
    path = Path(root) / MANIFEST_FILE
    if not path.is_file():
        from .errors import why_missing

        why = why_missing(path)
        if why is not None and not why.startswith("no such"):  # ELOOP, EACCES: not a missing dataset
            raise RecordError(f"{path}: {why}")
        raise RecordError(f"{root}: no {MANIFEST_FILE}; the dataset is missing or incomplete")
    try:
        raw = path.read_bytes()
        data = json.loads(raw.decode("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RecordError(f"{path}: unreadable manifest ({e})") from None
    except RecursionError:  # arrays or objects nested thousands deep: no manifest this writer wrote
        data = None
    from .config_loader import MAX_NESTING, nesting_depth

    if data is None or nesting_depth(data, MAX_NESTING + 1) > MAX_NESTING + 1:  # the spec inside nests as a spec may
        raise RecordError(f"{path}: unreadable manifest (arrays and objects nest deeper than {MAX_NESTING + 1} "
                          "levels)")
    try:
        return Manifest.from_dict(data), hashlib.sha256(raw).hexdigest()
    except (RecordError, TypeError) as e:
        raise RecordError(f"{path}: {e}") from None


def read_split(root: str | os.PathLike, split: str, manifest: Manifest | None = None, *,
               verify: bool = True) -> tuple[list[Frame], list[QueryGroup]]:
    """Database frames and query groups of one split.

    With ``verify`` (every reader but ``validate``, which reports the same problems in its own words), the
    two record files must match the manifest (``manifest`` or the one in ``root``) first: listed, regular
    files inside the folder, the same sha256, and as many records as its counts say; then the records must
    pass :func:`split_problems` (the images they name are regular files inside the folder, the geometry is
    consistent). The first problem is a RecordError naming the file or record. Cheap: the record files and
    free-space grids are small and images are only looked at (``lstat``), not read.
    """
    root = Path(root)
    rels = (DATABASE_JSONL.format(split=split), QUERIES_JSONL.format(split=split))
    if verify and manifest is None:
        manifest = read_manifest(root)
    if not verify:
        manifest = None
    if manifest is not None:
        linked = LinkCheck(root)
        for rel in rels:
            want = manifest.files.get(rel)
            if want is None:
                raise RecordError(f"{root / rel}: not listed in the manifest")
            if linked(rel):
                raise RecordError(f"{root / rel}: {SYMLINK_PROBLEM}")
            try:
                got = sha256_file(root / rel)
            except OSError as e:
                raise RecordError(f"{root / rel}: unreadable ({e.strerror or e})") from None
            if got != want:
                raise RecordError(f"{root / rel}: sha256 differs from the manifest (modified or truncated); "
                                  "run covpr-sim validate")
    try:
        db = list(iter_jsonl(root / rels[0], Frame))
        qs = list(iter_jsonl(root / rels[1], QueryGroup))
    except OSError as e:
        raise RecordError(f"{e.filename}: unreadable ({e.strerror or e})") from None
    if manifest is not None:
        counts = manifest.counts.get(split, {})
        for rel, key, n in ((rels[0], "database", len(db)), (rels[1], "queries", len(qs))):
            if counts.get(key) != n:
                raise RecordError(f"{root / rel}: {n} records, the manifest counts {counts.get(key)!r}")
        problem = next(split_problems(root, manifest, split, db, qs), None)
        if problem is not None:
            raise RecordError(f"{root}: {problem}; run covpr-sim validate")
    return db, qs


# --- the cheap consistency checks every reader runs (and validate reports) --------------------------------

CAMERA_Z_TOLERANCE_M = 0.05
"""How far a camera may sit from ``camera.height_m`` above the floor under it (metres): the generator puts it
there to 0.1 mm; the slack accepts scan floors a few centimetres uneven in datasets written before cameras
followed the local floor, and no camera under a raised level or a step (10 cm and more)."""

SYMLINK_PROBLEM = "a symbolic link (dataset files must be regular files inside the dataset folder)"


class LinkCheck:
    """``linked(rel)``: is ``root/rel`` or a folder on the way to it (below ``root``) a symbolic link? Folders
    are looked at once (a reader checks every image of a split: one ``lstat`` per image, plus one per folder)."""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        self._dirs: dict[str, bool] = {}

    def __call__(self, rel: str) -> bool:
        parts = rel.split("/")
        for i in range(1, len(parts)):
            d = "/".join(parts[:i])
            if d not in self._dirs:
                self._dirs[d] = (self.root / d).is_symlink() or self._dirs.get("/".join(parts[:i - 1]), False)
            if self._dirs[d]:
                return True
        return (self.root / rel).is_symlink()


def _spec_value(spec: Mapping[str, Any], section: str, key: str) -> Any:
    sec = spec.get(section) if isinstance(spec, Mapping) else None
    return sec.get(key) if isinstance(sec, Mapping) else None


def split_problems(root: str | os.PathLike, manifest: Manifest, split: str, db: list[Frame],
                   groups: list[QueryGroup], *, check_image=None, verify_files: bool = True) -> Iterator[str]:
    """Problems of one split's records, lazily (a reader stops at the first, ``validate`` lists them).

    Geometric consistency: every record's scene is in the split, frame ids are unique, every camera stands
    in its scene's free space (``free_space.npz``) ``camera.height_m`` above the floor under it (its
    ``floor_z_m``, or z = 0 where it has none) within :data:`CAMERA_Z_TOLERANCE_M`; query groups have a team
    size the spec allows, agents numbered 0..N with the ego first, no agent seeing its own body, distances
    that match the poses and a database image within the positive radius of the ego. Spec values a manifest
    does not carry (``camera.height_m``, ``robots.team_size``, ``queries.positive_radius_m``) skip their check.

    Files: ``check_image(rel, depth)`` returns a problem or None for every image a record names (default:
    listed in the manifest, a regular file inside the folder, no symbolic link on the way). With
    ``verify_files`` each scene's ``free_space.npz`` must also be listed, not linked, and have the manifest's
    sha256 (``validate`` checks every file itself, so it passes False). An edit that keeps the geometry
    consistent (a yaw, a pose moved inside free space) is not seen here: ``validate --rerender N`` compares
    re-rendered images with the stored ones.
    """
    root = Path(root)
    linked = LinkCheck(root)

    def default_image(rel: str, depth: bool) -> str | None:
        if rel not in manifest.files:
            return f"{rel}: referenced by a record but not listed in the manifest"
        if linked(rel):
            return f"{rel}: {SYMLINK_PROBLEM}"
        if not (root / rel).is_file():
            return f"{rel}: missing"
        return None

    check_image = check_image or default_image
    height = _spec_value(manifest.spec, "camera", "height_m")
    radius = _spec_value(manifest.spec, "queries", "positive_radius_m")
    teams = _spec_value(manifest.spec, "robots", "team_size")
    teams = set(teams) if isinstance(teams, list | tuple) else None
    free_cache: dict[str, tuple[Any, ...] | None] = {}
    pending: list[str] = []

    def free_space(scene_id: str):
        if scene_id in free_cache:
            return free_cache[scene_id]
        rel = FREE_SPACE_NPZ.format(scene_id=scene_id)
        free_cache[scene_id] = None
        if verify_files:
            if rel not in manifest.files:
                pending.append(f"{rel}: not listed in the manifest")
                return None
            if linked(rel):
                pending.append(f"{rel}: {SYMLINK_PROBLEM}")
                return None
            try:
                if sha256_file(root / rel) != manifest.files[rel]:
                    pending.append(f"{rel}: sha256 differs from the manifest (corrupted or modified)")
                    return None
            except OSError as e:
                pending.append(f"{rel}: unreadable ({e.strerror or e})")
                return None
        import numpy as np

        try:
            with np.load(root / rel) as z:
                free = np.asarray(z["free"], bool)
                floor = np.asarray(z["floor_z_m"], np.float32) if "floor_z_m" in z.files else None
                origin = np.asarray(z["origin_xy_m"], float).reshape(2)
                res = float(z["resolution_m"])
            if free.ndim != 2 or not (math.isfinite(res) and res > 0) or (floor is not None and floor.shape != free.shape):
                raise ValueError("free, origin_xy_m, resolution_m or floor_z_m malformed")
        except Exception as e:  # noqa: BLE001 - any unreadable or malformed grid is one problem, named
            if not verify_files and not (root / rel).is_file():
                return None  # validate has reported the missing file already
            pending.append(f"{rel}: unreadable free space ({type(e).__name__}: {e})")
            return None
        free_cache[scene_id] = (free, origin, res, floor)
        return free_cache[scene_id]

    def cell(grid, x: float, y: float) -> tuple[int, int] | None:
        free, origin, res, _ = grid
        c, r = math.floor((x - origin[0]) / res), math.floor((y - origin[1]) / res)
        return (r, c) if 0 <= r < free.shape[0] and 0 <= c < free.shape[1] else None

    def pose_problem(scene_id: str, pose: Pose) -> str | None:
        grid = free_space(scene_id)
        if grid is None:
            return None
        rc = cell(grid, pose.x_m, pose.y_m)
        if rc is None or not grid[0][rc]:
            return "outside free space"
        if height is None:
            return None
        floor = 0.0 if grid[3] is None else float(grid[3][rc])
        if not math.isfinite(floor) or abs(pose.z_m - (floor + height)) <= CAMERA_Z_TOLERANCE_M:
            return None
        where = ("below the floor under it: under or inside geometry" if pose.z_m <= floor else
                 "under or inside geometry" if pose.z_m < floor + height - CAMERA_Z_TOLERANCE_M else "too high")
        return (f"camera at z = {pose.z_m:g} m, but camera.height_m = {height:g} m above the floor under it "
                f"(z = {floor:.3f} m, free_space.npz) is z = {floor + height:.3f} m ({where})")

    scenes = set(manifest.splits.get(split, ()))
    ids: set[str] = set()
    db_xy: dict[str, list[tuple[float, float]]] = {}
    for f in db:
        msgs = []
        where = f"{split}/database {f.frame_id}"
        if f.scene_id not in scenes:
            msgs.append(f"{where}: scene {f.scene_id!r} is not in split {split!r}")
        elif (why := pose_problem(f.scene_id, f.pose)) is not None:
            msgs.append(f"{where}: {'pose ' if why == 'outside free space' else ''}{why}")
        if f.frame_id in ids:
            msgs.append(f"{where}: duplicate frame id")
        ids.add(f.frame_id)
        msgs += [m for m in (check_image(f.rgb, False), f.depth and check_image(f.depth, True)) if m]
        db_xy.setdefault(f.scene_id, []).append((f.pose.x_m, f.pose.y_m))
        yield from pending
        pending.clear()
        yield from msgs
    import numpy as np

    xy_of = {s: np.asarray(v, dtype=float).reshape(-1, 2) for s, v in db_xy.items()}
    for g in groups:
        msgs = []
        where = f"{split}/queries {g.query_id}"
        if g.scene_id not in scenes:
            msgs.append(f"{where}: scene {g.scene_id!r} is not in split {split!r}")
        if teams is not None and len(g.agents) not in teams:
            msgs.append(f"{where}: {len(g.agents)} agents, spec allows {sorted(teams)}")
        if [a.agent for a in g.agents] != list(range(len(g.agents))):
            msgs.append(f"{where}: agents must be numbered 0..N with the ego first")
        if any(g.sees[i][i] for i in range(len(g.agents))):
            msgs.append(f"{where}: an agent cannot see its own body (sees diagonal)")
        e = g.ego.pose
        for n, a in enumerate(g.collaborators):
            d = math.hypot(a.pose.x_m - e.x_m, a.pose.y_m - e.y_m)
            if abs(d - g.distance_m[n]) > 1e-3:
                msgs.append(f"{where}: distance_m[{n}] = {g.distance_m[n]} but the poses are {d:.4f} m apart")
        if g.scene_id in scenes:
            for a in g.agents:
                why = pose_problem(g.scene_id, a.pose)
                if why == "outside free space":
                    msgs.append(f"{where}: agent {a.agent} outside free space")
                elif why is not None:
                    msgs.append(f"{where}: agent {a.agent} {why}")
            xy = xy_of.get(g.scene_id, np.zeros((0, 2)))
            if radius is not None and (len(xy) == 0 or np.hypot(*(xy - [e.x_m, e.y_m]).T).min() > radius + 1e-6):
                msgs.append(f"{where}: no database image within {radius} m of the ego")
        for a in g.agents:
            msgs += [m for m in (check_image(a.rgb, False), a.depth and check_image(a.depth, True)) if m]
        yield from pending
        pending.clear()
        yield from msgs
