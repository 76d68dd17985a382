"""DatasetSpec: what ``covpr-sim generate`` builds, read strictly from TOML (``datasets/*.toml``).

Every field is documented where it is declared; units are in the names (``_m`` metres, ``_deg`` degrees).
The resolved spec (defaults filled in, ``--set`` overrides applied) is stored in the manifest, and its
sha256 identifies the dataset.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

from .config_loader import ConfigError, apply_overrides, from_mapping, load_toml, to_mapping
from .records import CameraIntrinsics, RecordError, dumps


def _check(cond: bool, key: str, allowed: str, value: Any) -> None:
    if not cond:
        raise ConfigError(f"{key}: expected {allowed}, got {value!r}")


def _check_range(key: str, pair: tuple[float, float], lo: float = 0.0) -> None:
    a, b = pair
    _check(a >= lo and b >= a, key, f"[min, max] with {lo} <= min <= max", list(pair))


@dataclass(frozen=True)
class ScenesSpec:
    """Which scenes, and how many per split (splits are disjoint by scene)."""

    family: str = "apartment"
    """A ``scenes`` family (apartment, office, hall), or "mesh" to use the files in ``meshes``."""
    train: int = 1
    """Number of training scenes."""
    val: int = 0
    """Number of validation scenes."""
    test: int = 1
    """Number of test scenes."""
    families: tuple[str, ...] = ()
    """Several procedural families, cycled over the scenes (scene ``i``, counted over train, val, test in
    order, is ``families[i % len]``); empty = every scene is ``family``. A pretraining set that should not
    learn one family's look uses all three."""
    overrides: dict = field(default_factory=dict)
    """Scene spec overrides passed to ``scenes.load_preset`` (e.g. ``{aliasing = 0.5}``)."""
    meshes: tuple[str | tuple[str, ...], ...] = ()
    """External scans when family = "mesh", one entry per scene, assigned to train, val, test in order. An
    entry is a mesh file (.glb/.gltf/.obj/.ply/.stl/.off), a folder (every mesh file in it, one scene), or a
    list of files that together make one scene; relative paths are relative to the spec file."""
    up_axis: Literal["auto", "y", "z"] = "auto"
    """Up axis of the external scans: "auto" tries both and keeps the one that gives a plausible interior
    (see docs/scenes.md); "y" for Y-up files (glTF's own convention), "z" for Z-up ones."""
    max_step_m: float = 0.25
    """Scans: the largest height step between walkable floor regions that still joins them (metres, with
    1 mm tolerance so a riser of exactly the limit joins whatever the file's number format); ramps up to
    25 deg are walkable whatever this is. The default (``scenes.walkable.MAX_STEP_M``) clears ordinary stair
    risers (up to about 0.2 m) and stays below seats and table tops."""
    storey: int | None = None
    """Scans with several storeys: which one to use (0 = lowest); None = the documented rule (the lowest
    storey with at least half the walkable area of the largest)."""
    scan_light_intensity: float = 4.0
    """Scans: intensity (pyrender units, as the presets' light_intensity) of the default ceiling lights,
    one per ~12 m^2 of free space 0.3 m below the ceiling; 0 = ambient and fill light only."""

    def family_of(self, index: int) -> str:
        """The family of scene ``index`` (train, val, test order)."""
        return self.families[index % len(self.families)] if self.families else self.family

    def __post_init__(self) -> None:
        for split in ("train", "val", "test"):
            n = getattr(self, split)
            _check(0 <= n <= 1000, f"scenes.{split}", "a scene count in 0..1000", n)
        _check(self.train + self.val + self.test > 0, "scenes", "at least one scene", 0)
        if self.family == "mesh":
            _check(len(self.meshes) == self.train + self.val + self.test, "scenes.meshes",
                   "one mesh path per scene (train + val + test)", list(self.meshes))
        else:  # the family and its overrides are checked here, before any output exists
            from scenes.errors import SpecError
            from scenes.spec import load_preset

            _check("mesh" not in self.families, "scenes.families", "procedural families only", list(self.families))
            try:
                for fam in self.families or (self.family,):
                    load_preset(fam, self.overrides)
            except SpecError as e:
                msg = str(e)
                if msg.startswith("family:"):
                    raise ConfigError(f"scenes.{msg} (or \"mesh\" with scenes.meshes)") from None
                where = "scenes.overrides: " if msg.startswith("unknown key") else "scenes.overrides."
                raise ConfigError(where + msg) from None
        _check(0.0 <= self.max_step_m <= 1.0, "scenes.max_step_m", "metres in 0..1", self.max_step_m)
        _check(not self.families or self.family != "mesh", "scenes.families", "unset when family = \"mesh\"",
               list(self.families))
        _check(self.storey is None or 0 <= self.storey <= 100, "scenes.storey", "a storey index >= 0 or unset",
               self.storey)
        _check(0.0 <= self.scan_light_intensity <= 100.0, "scenes.scan_light_intensity", "a value in 0..100",
               self.scan_light_intensity)


@dataclass(frozen=True)
class CameraSpec:
    """The robots' cameras (all robots share one camera model)."""

    width: int = 200
    """Image width in pixels."""
    height: int = 200
    """Image height in pixels."""
    hfov_deg: float = 90.0
    """Horizontal field of view in degrees, strictly between 0 and 180."""
    height_m: float = 1.0
    """Camera height above the floor, metres."""
    pitch_deg: float = 0.0
    """Camera pitch, degrees (positive looks up)."""

    def __post_init__(self) -> None:
        try:
            CameraIntrinsics(self.width, self.height, self.hfov_deg)
        except RecordError as e:
            raise ConfigError(str(e)) from None
        _check(0.1 <= self.height_m <= 2.5, "camera.height_m", "metres in 0.1..2.5", self.height_m)
        _check(-60 <= self.pitch_deg <= 60, "camera.pitch_deg", "degrees in -60..60", self.pitch_deg)

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(self.width, self.height, self.hfov_deg)


@dataclass(frozen=True)
class RobotsSpec:
    """The robot team."""

    team_size: tuple[int, ...] = (2,)
    """Robots per query group (ego + collaborators): one number, or a list cycled over the groups."""
    radius_m: float = 0.25
    """Robot footprint radius, metres: cameras keep this clearance from walls and furniture."""
    bodies: bool = True
    """Render the other robots' bodies so that robots can see each other."""

    def __post_init__(self) -> None:
        _check(len(self.team_size) > 0 and all(1 <= t <= 8 for t in self.team_size), "robots.team_size",
               "robots per group in 1..8 (1 = the ego alone)", list(self.team_size))
        _check(0.05 <= self.radius_m <= 1.0, "robots.radius_m", "metres in 0.05..1.0", self.radius_m)


@dataclass(frozen=True)
class DatabaseSpec:
    """Single-robot database images with known poses."""

    mode: Literal["grid", "trajectory"] = "grid"
    """"grid": a lattice over the free space; "trajectory": poses along random paths through it."""
    spacing_m: float = 1.0
    """Grid spacing, or the step between trajectory poses, metres."""
    headings: int = 4
    """Headings per grid position (evenly spaced, with a per-scene random offset); ignored for trajectories."""
    trajectories: int = 4
    """Number of random trajectories per scene (mode = "trajectory")."""
    trajectory_length_m: float = 30.0
    """Length of each trajectory, metres."""

    def __post_init__(self) -> None:
        _check(0.2 <= self.spacing_m <= 10, "database.spacing_m", "metres in 0.2..10", self.spacing_m)
        _check(1 <= self.headings <= 36, "database.headings", "an integer in 1..36", self.headings)
        _check(1 <= self.trajectories <= 100, "database.trajectories", "an integer in 1..100", self.trajectories)
        _check(self.trajectory_length_m > 0, "database.trajectory_length_m", "a positive length", self.trajectory_length_m)


@dataclass(frozen=True)
class QueriesSpec:
    """Multi-robot query groups: an ego robot and its collaborators."""

    train: int = 20
    """Query groups in the training split (spread evenly over its scenes)."""
    val: int = 0
    """Query groups in the validation split."""
    test: int = 20
    """Query groups in the test split."""
    positive_radius_m: float = 1.5
    """The ego must have at least one database image within this distance."""
    distance_m: tuple[float, float] = (0.5, 1.0)
    """[d_min, d_max]: ego-to-collaborator distance, metres (ignored where distance_bins_m is set)."""
    distance_bins_m: tuple[float, ...] = ()
    """Sweep: groups cycle through these distances (metres); each collaborator stands within
    bin_halfwidth_m of its group's bin, and the group's condition records ``distance_bin_m``."""
    bin_halfwidth_m: float = 0.25
    """Half-width of a distance bin, metres."""
    measure: Literal["euclidean", "geodesic"] = "euclidean"
    """How the collaborator distance is measured: straight line, or path length through free space."""
    visibility: Literal["any", "visible", "occluded"] = "any"
    """"visible": the ego sees every collaborator's body; "occluded": the ego sees none of them."""
    heading: Literal["same", "random", "shared"] = "same"
    """Collaborator heading: the ego's plus jitter, uniform, or facing the point the ego looks at."""
    heading_jitter_deg: float = 15.0
    """Uniform jitter, +- degrees, for heading = "same" and "shared"."""
    heading_bins_deg: tuple[float, ...] = ()
    """Relative-heading study: groups cycle through these yaw differences (degrees in 0..180, e.g.
    ``[0, 45, 90, 135, 180]``); each collaborator looks ``bin +- heading_bin_halfwidth_deg`` away from the
    ego's heading (turned left or right at random), ``heading`` and ``heading_jitter_deg`` are then unused,
    and the group's condition records ``heading_bin_deg``. With ``distance_bins_m`` too, the heading bin
    cycles once per full cycle of distance bins."""
    heading_bin_halfwidth_deg: float = 10.0
    """Half-width of a heading bin, degrees."""
    min_overlap: float = 0.0
    """Every collaborator must see at least this fraction of the ego's view (``overlap``); placement retries
    otherwise (0 = no requirement; the positive control asks 0.5)."""
    min_view_depth_m: float = 0.0
    """Front views: the ego view's median depth (over pixels that hit a surface) must be at least this,
    metres; placement retries otherwise (0 = no requirement). Every group records the value it got as
    ``condition.ego_view_depth_m``, so blank-wall views can be analysed either way."""
    max_tries: int = 200
    """Placement attempts per query group before the scene is declared unable to host the request."""

    def __post_init__(self) -> None:
        for split in ("train", "val", "test"):
            n = getattr(self, split)
            _check(0 <= n <= 1_000_000, f"queries.{split}", "a count >= 0", n)
        _check(self.positive_radius_m > 0, "queries.positive_radius_m", "a positive radius", self.positive_radius_m)
        _check_range("queries.distance_m", self.distance_m)
        _check(all(b > 0 for b in self.distance_bins_m), "queries.distance_bins_m", "positive distances",
               list(self.distance_bins_m))
        _check(0 < self.bin_halfwidth_m <= 2, "queries.bin_halfwidth_m", "metres in (0, 2]", self.bin_halfwidth_m)
        _check(0 <= self.heading_jitter_deg <= 180, "queries.heading_jitter_deg", "degrees in 0..180",
               self.heading_jitter_deg)
        _check(all(0 <= b <= 180 for b in self.heading_bins_deg), "queries.heading_bins_deg",
               "yaw differences in degrees, 0..180", list(self.heading_bins_deg))
        _check(0 <= self.heading_bin_halfwidth_deg <= 45, "queries.heading_bin_halfwidth_deg", "degrees in 0..45",
               self.heading_bin_halfwidth_deg)
        _check(0 <= self.min_overlap <= 1, "queries.min_overlap", "a fraction in [0, 1]", self.min_overlap)
        _check(0 <= self.min_view_depth_m <= 20, "queries.min_view_depth_m", "metres in 0..20",
               self.min_view_depth_m)
        _check(1 <= self.max_tries <= 100_000, "queries.max_tries", "an integer in 1..100000", self.max_tries)

    def distance_range(self, group_index: int) -> tuple[tuple[float, float], float | None]:
        """([lo, hi] metres, bin or None) for the group with this index."""
        if self.distance_bins_m:
            b = self.distance_bins_m[group_index % len(self.distance_bins_m)]
            return (max(b - self.bin_halfwidth_m, 0.0), b + self.bin_halfwidth_m), b
        return self.distance_m, None

    def heading_bin(self, group_index: int) -> float | None:
        """The relative-heading bin (degrees) of the group with this index, or None without heading bins."""
        if not self.heading_bins_deg:
            return None
        step = max(len(self.distance_bins_m), 1)
        return self.heading_bins_deg[(group_index // step) % len(self.heading_bins_deg)]


@dataclass(frozen=True)
class AppearanceSpec:
    """Changes between database time and query time, each applied with its own probability per group."""

    light_prob: float = 0.0
    """Probability that a group's lighting differs from the database's."""
    light_scale: tuple[float, float] = (0.6, 1.4)
    """Range of the overall light intensity factor."""
    light_tint: float = 0.15
    """Maximum per-channel deviation of the light colour from white."""
    move_prob: float = 0.0
    """Probability that a group sees the scene with furniture and objects moved."""
    move_fraction: float = 0.3
    """Fraction of furniture items moved in the moved variant of a scene."""
    move_shift_m: float = 0.3
    """Largest furniture shift, metres."""
    move_rotate_deg: float = 20.0
    """Largest furniture rotation, degrees."""
    move_max_size_m: float = 1.5
    """Scans: the largest horizontal extent (metres) of a separable object standing on the floor that the
    moved variant may move (procedural scenes move their furniture items instead)."""
    occluder_prob: float = 0.0
    """Probability, per agent, of a person-sized obstacle standing in front of its camera."""
    occluder_distance_m: tuple[float, float] = (0.8, 2.0)
    """Range of the occluder's distance in front of the camera, metres."""
    ego_degrade: Literal["none", "dark", "blur"] = "none"
    """Positive control: degrade the ego's image only (the collaborators see clearly), in image space after
    rendering: "dark" scales it by ``ego_degrade_strength`` (a brightness factor, e.g. 0.08), "blur" blurs it
    with a Gaussian of ``ego_degrade_strength`` x width pixels (e.g. 0.05). Groups record
    ``condition.ego_degraded``."""
    ego_degrade_prob: float = 0.0
    """Probability that a group's ego image is degraded (so one dataset holds both conditions)."""
    ego_degrade_strength: float = 0.08
    """The degradation's strength (see ego_degrade)."""

    def __post_init__(self) -> None:
        for name in ("light_prob", "move_prob", "occluder_prob", "move_fraction"):
            v = getattr(self, name)
            _check(0.0 <= v <= 1.0, f"appearance.{name}", "a probability in [0, 1]", v)
        _check_range("appearance.light_scale", self.light_scale, lo=0.05)
        _check(0 <= self.light_tint <= 0.5, "appearance.light_tint", "a value in [0, 0.5]", self.light_tint)
        _check(0 <= self.move_shift_m <= 2, "appearance.move_shift_m", "metres in [0, 2]", self.move_shift_m)
        _check(0 < self.move_max_size_m <= 10, "appearance.move_max_size_m", "metres in (0, 10]",
               self.move_max_size_m)
        _check(0 <= self.move_rotate_deg <= 180, "appearance.move_rotate_deg", "degrees in [0, 180]",
               self.move_rotate_deg)
        _check_range("appearance.occluder_distance_m", self.occluder_distance_m, lo=0.3)
        _check(0.0 <= self.ego_degrade_prob <= 1.0, "appearance.ego_degrade_prob", "a probability in [0, 1]",
               self.ego_degrade_prob)
        _check(0.0 < self.ego_degrade_strength <= 1.0, "appearance.ego_degrade_strength", "a value in (0, 1]",
               self.ego_degrade_strength)


@dataclass(frozen=True)
class DatasetSpec:
    """A whole dataset: scenes, camera, robots, database, queries, appearance change, seed."""

    name: str = "dataset"
    """Dataset name (recorded in the manifest)."""
    seed: int = 0
    """Root seed: every scene and item derives its own seed from it."""
    depth: bool = False
    """Also write 16-bit depth PNGs (millimetres) next to every RGB image."""
    scenes: ScenesSpec = field(default_factory=ScenesSpec)
    camera: CameraSpec = field(default_factory=CameraSpec)
    robots: RobotsSpec = field(default_factory=RobotsSpec)
    database: DatabaseSpec = field(default_factory=DatabaseSpec)
    queries: QueriesSpec = field(default_factory=QueriesSpec)
    appearance: AppearanceSpec = field(default_factory=AppearanceSpec)

    def __post_init__(self) -> None:
        _check(0 <= self.seed < 2**63, "seed", "an integer in 0..2^63-1", self.seed)
        min_sep = 2 * self.robots.radius_m
        if max(self.robots.team_size) > 1:
            hi = (max(self.queries.distance_bins_m) + self.queries.bin_halfwidth_m
                  if self.queries.distance_bins_m else self.queries.distance_m[1])
            _check(hi > min_sep, "queries.distance_m", f"a maximum above 2 x robots.radius_m = {min_sep:g} m "
                   "(robot bodies cannot overlap)", hi)
        for split in ("train", "val", "test"):
            nq, ns = getattr(self.queries, split), getattr(self.scenes, split)
            _check(nq == 0 or ns > 0, f"queries.{split}", f"0 when scenes.{split} = 0", nq)

    def to_data(self) -> dict[str, Any]:
        return to_mapping(self)

    def sha256(self) -> str:
        return hashlib.sha256(dumps(self.to_data()).encode()).hexdigest()

    def scene_ids(self) -> dict[str, tuple[str, ...]]:
        """Split -> scene ids, e.g. ``{"train": ("train_000", ...), ...}`` (disjoint by construction)."""
        return {s: tuple(f"{s}_{i:03d}" for i in range(getattr(self.scenes, s)))
                for s in ("train", "val", "test") if getattr(self.scenes, s) > 0}


def load_spec(path: str | os.PathLike, overrides: Sequence[str] = ()) -> DatasetSpec:
    """Read ``path`` strictly, apply ``--set`` overrides, check every value (mesh files must exist,
    relative to the spec file's folder). Relative mesh paths stay as written; an absolute one is rewritten
    relative to the spec's folder (:func:`relative_meshes`), so the manifest records no machine path above
    the folders they share and a spec with relative paths keeps its sha256 and bytes."""
    data = apply_overrides(load_toml(path, "dataset spec"), overrides)
    spec = from_mapping(DatasetSpec, data)
    base = os.path.dirname(os.path.abspath(path))
    if any(os.path.isabs(p) for m in spec.scenes.meshes for p in ((m,) if isinstance(m, str) else m)):
        spec = replace(spec, scenes=replace(spec.scenes, meshes=relative_meshes(spec.scenes.meshes, base)))
    for m in spec.scenes.meshes:
        for p in resolve_mesh(base, m):
            _check(os.path.exists(p), "scenes.meshes", "paths of existing mesh files or folders", m)
    if spec.scenes.meshes:
        check_scans_disjoint(spec.scenes, base)
    return spec


def check_scans_disjoint(scenes_spec: ScenesSpec, base_dir: str | os.PathLike) -> None:
    """ConfigError (exit 2, one line naming both entries) when one building serves two splits of
    ``scenes.meshes``: test results would leak from training otherwise.

    A building is identified by its content, not its bytes: two entries in different splits are refused
    when they share a file (the same resolved path, a symbolic link or a spelling such as ``./a.glb``
    included), and when their geometry is the same building (:mod:`scenes.scan_identity`: the triangles'
    vertex cells once turned upright by the spec's up axis and aligned by their bounding box), so a GLB and
    its folder of OBJ parts, a copy with a comment added, a re-export or a translated or moved file are
    refused as well. Every entry of a spec with two or more populated splits is read once for this."""
    from scenes.errors import SpecError
    from scenes.external import mesh_files
    from scenes.scan_identity import first_same_building, scan_identity

    def spec_error(e: SpecError) -> ConfigError:
        msg = str(e)
        return ConfigError("scenes.meshes: " + (msg[len("mesh: "):] if msg.startswith("mesh: ") else msg))

    bounds = {"train": scenes_spec.train, "val": scenes_spec.val, "test": scenes_spec.test}
    splits = [s for s, n in bounds.items() for _ in range(n)]
    seen: dict[str, tuple[str, str]] = {}  # real path -> (split, as written)
    shown_of: list[str] = []
    for entry, split in zip(scenes_spec.meshes, splits, strict=True):
        try:
            files = mesh_files(resolve_mesh(base_dir, entry))
        except SpecError as e:
            raise spec_error(e) from None
        shown_of.append(entry if isinstance(entry, str) else ", ".join(entry))
        for f in files:
            shown = os.path.relpath(f, base_dir).replace(os.sep, "/")
            real = os.path.realpath(f)
            if real in seen and seen[real][0] != split:
                other, first = seen[real]
                raise ConfigError(f"scenes.meshes: {first!r} ({other}) and {shown!r} ({split}) are the same file: "
                                  f"{split} results would leak from {other} (hint: use another scan for {split})")
            seen.setdefault(real, (split, shown))
    if len({s for s, n in bounds.items() if n > 0}) < 2:
        return
    ids = []
    for entry in scenes_spec.meshes:
        try:
            ids.append(scan_identity(resolve_mesh(base_dir, entry), scenes_spec.up_axis))
        except SpecError as e:
            raise spec_error(e) from None
    hit = first_same_building(ids, splits)
    if hit is not None:
        i, j, share = hit
        raise ConfigError(f"scenes.meshes: {shown_of[i]!r} ({splits[i]}) and {shown_of[j]!r} ({splits[j]}) are the "
                          f"same building ({100 * share:.0f}% of their vertex cells shared once upright and aligned): "
                          f"{splits[j]} results would leak from {splits[i]} (hint: use another scan for {splits[j]})")


def relative_meshes(meshes: Sequence[str | Sequence[str]], base_dir: str | os.PathLike) -> tuple:
    """``scenes.meshes`` with every absolute path rewritten relative to ``base_dir`` (the spec's folder,
    ``..`` parts where the scan lies outside it, "/" as separator); relative paths unchanged. A path with no
    relative form (another drive on Windows) stays absolute."""
    def rel(p: str) -> str:
        if not os.path.isabs(p):
            return p
        try:
            return os.path.relpath(p, base_dir).replace(os.sep, "/")
        except ValueError:
            return p

    return tuple(rel(m) if isinstance(m, str) else tuple(rel(p) for p in m) for m in meshes)


def resolve_mesh(base_dir: str | os.PathLike, mesh: str | Sequence[str]) -> tuple[str, ...]:
    """A spec's mesh entry (a path, or a list of paths for one scene), resolved against the spec's folder."""
    paths = (mesh,) if isinstance(mesh, str) else tuple(mesh)
    return tuple(p if os.path.isabs(p) else os.path.normpath(os.path.join(base_dir, p)) for p in paths)


def spec_from_data(data: dict[str, Any]) -> DatasetSpec:
    """Rebuild a resolved spec (e.g. from a manifest)."""
    return from_mapping(DatasetSpec, data)

