"""The study's portable per-query files, the one input of the analysis.

Two kinds of files, gzipped JSON lines written byte-reproducibly (gzip mtime 0, sorted keys):

- ``groups_<dataset>.jsonl.gz``: one :class:`GroupInfo` per test query group (its id, its building, and what
  the analyses split on: distance and heading bins, team size, view overlap, same room, visibility, the ego
  view's median depth, query-time conditions). The same for every seed of a study.
- ``hits_s<seed>.jsonl.gz``: one line per (dataset, group, trained model, evaluated method) with hit@1/5/10
  (0/1) and the seed. ``trained`` names the model by its role in the study (``none`` = single-agent,
  ``avg``, ``srf``, ``none-ft`` = single-agent trained as long as the fusion models, ``srf-far`` = SRF
  trained with distant collaborators, ``gem-none`` ...); ``method`` is the evaluation method, optionally
  with a suffix: ``srf@first2`` (only the first 2 collaborators used), ``srf|pca256-int8`` (collaborators'
  descriptors compressed as shared).

:meth:`Study.load` checks what it reads, so a damaged or hand-edited file cannot give a wrong number: every
row's seed is its file's, every hit is 0 or 1 and no larger K loses a hit (hit@1 = 1 with hit@5 = 0 is
refused), every series of a dataset holds each of its groups exactly once for every seed (``@first<n>``
series: the same subset for every seed), and a truncated gzip, a garbage line or a row without a field is one
clear error. A row edited into another valid row is caught by the hashes instead: the run records the sha256
of every file it wrote here (:data:`RECORD_KEY` of its ``study.json``, :func:`per_query_sha256`) and merge and
rebuild compute nothing from a file that does not match (:func:`check_recorded`).
"""

from __future__ import annotations

import errno
import gzip
import hashlib
import io
import json
import os
import re
import stat
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import UsageError
from .layout import CURVE_TRAINED, GROUPS_FILE, HITS_FILE, VALUES_FILE

SUBSET_MARK = "@first"
"""Methods ``<method>@first<n>`` are evaluated on the largest groups only: their rows cover that subset."""
SUBSET_METHODS = ("collab",)
"""Methods with rows only for the groups that have a collaborator."""


def covers_a_subset(method: str) -> bool:
    return SUBSET_MARK in method or method in SUBSET_METHODS


def write_jsonl_gz(path: str | Path, rows: Iterable[Mapping[str, Any]]) -> None:
    """Rows as sorted-key JSON lines, gzipped with mtime 0 (the same rows give the same bytes); atomic."""
    from covpr_sim.records import write_atomic

    raw = "".join(json.dumps(r, sort_keys=True, separators=(",", ":")) + "\n" for r in rows).encode()
    buf = io.BytesIO()
    with gzip.GzipFile(fileobj=buf, mode="wb", mtime=0, compresslevel=9) as f:
        f.write(raw)
    write_atomic(Path(path), buf.getvalue())


def read_jsonl_gz(path: str | Path) -> list[dict[str, Any]]:
    """The rows of a gzipped JSON-lines file; a truncated or corrupt file or a line that is not a JSON
    object is a :class:`UsageError` naming the file (and the line)."""
    path = Path(path)
    try:
        with gzip.open(path, "rt", encoding="utf-8") as f:
            text = f.read()
    except (OSError, EOFError, zlib.error, UnicodeDecodeError) as e:
        raise UsageError(f"{path}: not a readable gzip file ({type(e).__name__}: {e})") from None
    rows = []
    for i, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            raise UsageError(f"{path}: line {i} is not JSON") from None
        if not isinstance(row, dict):
            raise UsageError(f"{path}: line {i} is not a JSON object")
        rows.append(row)
    return rows


def sha256_file(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


RECORD_KEY = "per_query_sha256"
"""The field of a run's ``study.json`` that records ``{file name: sha256}`` of every file of its ``per_query/``."""


def per_query_names(folder: str | Path) -> list[str]:
    """The names of the per-query files in ``folder`` (groups, hits and values files), sorted."""
    pats = [re.compile(re.escape(t).replace(re.escape("{role}"), r"[^/]+").replace(re.escape("{seed}"), r"\d+"))
            for t in (GROUPS_FILE, HITS_FILE, VALUES_FILE)]
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(p.name for p in folder.iterdir() if any(q.fullmatch(p.name) for q in pats))


def per_query_sha256(folder: str | Path) -> dict[str, str]:
    """``{name: sha256}`` of every per-query file of ``folder``: what a run records when it writes them."""
    return {n: sha256_file(Path(folder) / n) for n in per_query_names(folder)}


def read_plain(path: str | Path) -> bytes:
    """The bytes of ``path`` when it is a regular file reached without following a link at its last
    component (``O_NOFOLLOW``); a link, a folder or a device is a :class:`UsageError` naming it."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | getattr(os, "O_NONBLOCK", 0))
    except OSError as e:
        why = "a symbolic link" if e.errno == errno.ELOOP else (e.strerror or type(e).__name__)
        raise UsageError(f"{path}: cannot be read as a plain file ({why})") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise UsageError(f"{path}: not a regular file")
        with os.fdopen(fd, "rb") as f:
            fd = -1
            return f.read()
    finally:
        if fd >= 0:
            os.close(fd)


def check_recorded(folder: str | Path, records: Sequence[Mapping[str, Any]], where: str,
                   names: Sequence[str] | None = None) -> bool:
    """Compare the per-query files of ``folder`` with what the runs recorded (their :data:`RECORD_KEY`
    tables; the same name in two runs must have one hash): every recorded file in ``names`` (default: all)
    must be there as a plain file with its sha256, and, when every run recorded its files, no unrecorded
    per-query file may lie beside them (:func:`~covpr.study.per_query.Study.load` would read it). Returns
    False when some run recorded nothing (written before the hashes were: its files cannot be checked).
    ``where`` starts every message ("bench merge: ")."""
    folder = Path(folder)
    want: dict[str, str] = {}
    complete = True
    for rec in records:
        table = rec.get(RECORD_KEY)
        if table is None:
            complete = False
            continue
        if not isinstance(table, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in table.items()):
            raise UsageError(f"{where}{RECORD_KEY} must be a table of file name -> sha256")
        for name, sha in table.items():
            if Path(name).name != name or name in ("", ".", ".."):
                raise UsageError(f"{where}{RECORD_KEY}: {name!r} is not a file name of per_query/")
            if want.setdefault(name, sha) != sha:
                raise UsageError(f"{where}{RECORD_KEY}: the runs record {name} with two different hashes")
    for name in sorted(want if names is None else [n for n in names if n in want]):
        got = hashlib.sha256(read_plain(folder / name)).hexdigest() if (folder / name).exists() or \
            (folder / name).is_symlink() else None
        if got is None:
            raise UsageError(f"{where}{folder / name} is missing (its run recorded it)")
        if got != want[name]:
            raise UsageError(f"{where}{folder / name} is not the file its run recorded (sha256 {got[:12]}, "
                             f"recorded {want[name][:12]}): edited or replaced after the run")
    if complete and names is None:
        extra = [n for n in per_query_names(folder) if n not in want]
        if extra:
            raise UsageError(f"{where}{folder / extra[0]} is not recorded by any run")
    return complete


@dataclass(frozen=True)
class GroupInfo:
    """What the analyses know of one test query group (None: not recorded by the dataset).

    scene: its building (the unit the intervals resample); distance_m: largest ego-to-collaborator
    distance, metres; overlap: mean over collaborators of the fraction of the ego's view each also sees;
    ego_sees: the ego sees every collaborator's body; ego_view_depth_m: median depth of the ego view, metres.
    """

    group: str
    scene: str
    agents: int
    distance_m: float | None = None
    distance_bin_m: float | None = None
    heading_bin_deg: float | None = None
    team_size: int | None = None
    overlap: float | None = None
    same_room: bool | None = None
    ego_sees: bool | None = None
    ego_view_depth_m: float | None = None
    occluder: bool | None = None
    light_changed: bool | None = None
    moved: bool | None = None
    ego_degraded: bool | None = None

    @classmethod
    def from_query_group(cls, q) -> GroupInfo:
        c = q.condition
        n = len(q.agents)

        def flag(k):
            return None if k not in c else bool(c[k])

        return cls(q.query_id, q.scene_id, n, max(q.distance_m) if q.distance_m else None,
                   c.get("distance_bin_m"), c.get("heading_bin_deg"), int(c.get("team_size", n)),
                   float(np.mean(q.overlap)) if q.overlap else None, flag("same_room"),
                   bool(all(q.sees[0][1:])) if n > 1 else None, c.get("ego_view_depth_m"),
                   flag("occluder"), flag("light_changed"), flag("moved"), flag("ego_degraded"))

    @classmethod
    def from_row(cls, row: Mapping[str, Any], where: str) -> GroupInfo:
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(row) - names)
        missing = [n for n in ("group", "scene", "agents") if n not in row]
        if unknown or missing:
            raise UsageError(f"{where}: {'unknown field ' + unknown[0] if unknown else 'no field ' + missing[0]}")
        if not isinstance(row["group"], str) or not isinstance(row["scene"], str):
            raise UsageError(f"{where}: group and scene must be strings")
        return cls(**row)


def groups_of_split(split) -> list[dict[str, Any]]:
    """The ``groups_<dataset>.jsonl.gz`` rows of a :class:`~covpr.data.reader.DatasetSplit`."""
    return [asdict(GroupInfo.from_query_group(q)) for q in split.queries]


def hit_rows(dataset: str, seed: int, trained: str, method: str, group_ids: Sequence[str], hits: np.ndarray,
             ks: Sequence[int]) -> list[dict[str, Any]]:
    """(Q, len_K) hits -> the lines of ``hits_s<seed>.jsonl.gz``."""
    return [{"dataset": dataset, "seed": int(seed), "trained": trained, "method": method, "group": g,
             **{f"hit@{k}": int(bool(h[j])) for j, k in enumerate(ks)}} for g, h in zip(group_ids, hits, strict=True)]


@dataclass
class Study:
    """Per-query hits of several seeds. ``groups[dataset]`` fixes each dataset's group order; ``hits[dataset]
    [(trained, method)]`` is (S, Q, len_K) bool over ``seeds``."""

    ks: tuple[int, ...]
    seeds: tuple[int, ...]
    groups: dict[str, tuple[GroupInfo, ...]]
    hits: dict[str, dict[tuple[str, str], np.ndarray]] = field(default_factory=dict)
    values: dict[str, dict[tuple[str, str], np.ndarray]] = field(default_factory=dict)
    """``values[dataset][(trained, name)]``: (S, Q) float per-query numbers (nan where not recorded)."""

    @classmethod
    def load(cls, folder: str | Path, ks: Sequence[int], seeds: Sequence[int] | None = None) -> Study:
        """Read and check every ``groups_*.jsonl.gz`` and ``hits_s*.jsonl.gz`` of ``folder`` (only the hits of
        ``seeds`` when given)."""
        folder = Path(folder)
        ks = tuple(int(k) for k in ks)
        groups: dict[str, tuple[GroupInfo, ...]] = {}
        prefix, suffix = GROUPS_FILE.split("{role}")
        for p in sorted(folder.glob(GROUPS_FILE.format(role="*"))):
            name = p.name[len(prefix):-len(suffix)]
            gs = tuple(GroupInfo.from_row(r, f"{p} line {i}") for i, r in enumerate(read_jsonl_gz(p), 1))
            if len({g.group for g in gs}) != len(gs):
                raise UsageError(f"{p}: a group id is listed twice")
            groups[name] = gs
        pattern = re.compile(re.escape(HITS_FILE).replace(re.escape("{seed}"), r"(\d+)"))
        per_seed: dict[int, tuple[Path, list[dict[str, Any]]]] = {}
        for p in sorted(folder.glob(HITS_FILE.format(seed="*"))):
            m = pattern.fullmatch(p.name)
            if m and (seeds is None or int(m.group(1)) in seeds):
                per_seed[int(m.group(1))] = (p, read_jsonl_gz(p))
        seeds = tuple(sorted(per_seed))
        index = {d: {g.group: i for i, g in enumerate(gs)} for d, gs in groups.items()}
        keys = ("dataset", "seed", "trained", "method", "group", *[f"hit@{k}" for k in ks])
        order = sorted(range(len(ks)), key=lambda j: ks[j])
        by_k = list(zip(order[:-1], order[1:], strict=True))  # (smaller K, next larger K): hits may only grow with K
        acc: dict[str, dict[tuple[str, str], dict[int, np.ndarray]]] = {d: {} for d in groups}
        seen: dict[str, dict[tuple[str, str], dict[int, np.ndarray]]] = {d: {} for d in groups}
        for s, (path, rows) in per_seed.items():
            for i, r in enumerate(rows, 1):
                where = f"{path} line {i}"
                missing = [k for k in keys if k not in r]
                if missing:
                    raise UsageError(f"{where}: no field {missing[0]!r}")
                if r["seed"] != s or isinstance(r["seed"], bool):
                    raise UsageError(f"{where}: seed {r['seed']!r} in the file of seed {s} (a renamed file?)")
                d = r["dataset"]
                if d not in index:
                    raise UsageError(f"{where}: dataset {d!r} has no {GROUPS_FILE.format(role=d)}")
                gi = index[d].get(r["group"]) if isinstance(r["group"], str) else None
                if gi is None:
                    raise UsageError(f"{where}: group {r['group']!r} is not in {GROUPS_FILE.format(role=d)}")
                vals = [r[f"hit@{k}"] for k in ks]
                if any(v not in (0, 1) or isinstance(v, float) for v in vals):
                    raise UsageError(f"{where}: hit values must be 0 or 1, got {vals}")
                if any(vals[a] > vals[b] for a, b in by_k):
                    a, b = next((a, b) for a, b in by_k if vals[a] > vals[b])
                    raise UsageError(f"{where}: hit@{ks[a]} = 1 but hit@{ks[b]} = 0, which cannot be (a place among "
                                     f"the top {ks[a]} is among the top {ks[b]})")
                key = (str(r["trained"]), str(r["method"]))
                arr = acc[d].setdefault(key, {}).setdefault(s, np.zeros((len(groups[d]), len(ks)), bool))
                got = seen[d].setdefault(key, {}).setdefault(s, np.zeros(len(groups[d]), bool))
                if got[gi]:
                    raise UsageError(f"{where}: group {r['group']!r} of {key[0]}/{key[1]} is listed twice")
                got[gi] = True
                arr[gi] = [bool(v) for v in vals]
        hits: dict[str, dict[tuple[str, str], np.ndarray]] = {}
        for d, series in acc.items():
            hits[d] = {}
            for key, by in series.items():
                if key[0].startswith(CURVE_TRAINED) and any(s not in by for s in seeds):
                    continue  # an epoch that some seeds' single-agent runs, stopped earlier, never reached
                for s in seeds:
                    if s not in by:
                        raise UsageError(f"{folder}: {HITS_FILE.format(seed=s)} has no rows of {d} {key[0]}/{key[1]} "
                                         "that the other seeds have")
                    n = int(seen[d][key][s].sum())
                    if not covers_a_subset(key[1]) and n != len(groups[d]):
                        raise UsageError(f"{folder}: {HITS_FILE.format(seed=s)}: {d} {key[0]}/{key[1]} has {n} of "
                                         f"the {len(groups[d])} groups of {GROUPS_FILE.format(role=d)}")
                    if not np.array_equal(seen[d][key][s], seen[d][key][seeds[0]]):
                        raise UsageError(f"{folder}: {HITS_FILE.format(seed=s)}: {d} {key[0]}/{key[1]} holds other "
                                         f"groups than {HITS_FILE.format(seed=seeds[0])}")
                hits[d][key] = np.stack([by[s] for s in seeds])
        return cls(ks, seeds, groups, hits, _load_values(folder, seeds, groups, index))

    def has(self, dataset: str, trained: str, method: str) -> bool:
        return (trained, method) in self.hits.get(dataset, {})

    def get(self, dataset: str, trained: str, method: str, k: int) -> np.ndarray:
        """(S, Q) 0/1 hits at K."""
        return self.hits[dataset][(trained, method)][:, :, self.ks.index(k)].astype(np.float32)

    def column(self, dataset: str, name: str) -> np.ndarray:
        """(Q,) object array of one GroupInfo field."""
        return np.array([getattr(g, name) for g in self.groups[dataset]], dtype=object)

    def buildings(self, dataset: str) -> np.ndarray:
        """(Q,) the building (scene id) of every group: the clusters of the bootstrap."""
        return np.array([g.scene for g in self.groups[dataset]], dtype=object)


def _load_values(folder: Path, seeds: Sequence[int], groups: Mapping[str, Sequence[GroupInfo]],
                 index: Mapping[str, Mapping[str, int]]) -> dict[str, dict[tuple[str, str], np.ndarray]]:
    """The optional ``values_s<seed>.jsonl.gz`` files, checked like the hits."""
    out: dict[str, dict[tuple[str, str], np.ndarray]] = {}
    for si, s in enumerate(seeds):
        p = folder / VALUES_FILE.format(seed=s)
        if not p.is_file():
            continue
        for i, r in enumerate(read_jsonl_gz(p), 1):
            where = f"{p} line {i}"
            for k in ("dataset", "seed", "trained", "group", "name", "value"):
                if k not in r:
                    raise UsageError(f"{where}: no field {k!r}")
            if r["seed"] != s:
                raise UsageError(f"{where}: seed {r['seed']!r} in the file of seed {s} (a renamed file?)")
            d = r["dataset"]
            gi = index.get(d, {}).get(r["group"]) if isinstance(r["group"], str) else None
            if gi is None:
                raise UsageError(f"{where}: group {r['group']!r} is not in {GROUPS_FILE.format(role=d)}")
            v = r["value"]
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise UsageError(f"{where}: value must be a number, got {v!r}")
            arr = out.setdefault(d, {}).setdefault((str(r["trained"]), str(r["name"])),
                                                   np.full((len(seeds), len(groups[d])), np.nan))
            arr[si, gi] = float(v)
    return out


__all__ = ["RECORD_KEY", "GroupInfo", "Study", "check_recorded", "groups_of_split", "hit_rows", "per_query_names",
           "per_query_sha256", "read_jsonl_gz", "read_plain", "sha256_file", "write_jsonl_gz"]
