"""What a robot sends: compressed descriptors for what collaborators share, and what the link can carry.

Share grammar (``covpr eval --share SPEC``; :func:`parse_share`)::

    SPEC  := "none" | STAGE ["+ego"]
    STAGE := "pca" DIM ["-" CODE] | CODE
    CODE  := "fp32" | "fp16" | "int8" | "sign"

- ``none``: collaborators send their full float32 descriptor (4 D bytes); nothing changes.
- ``pcaDIM``: project onto the first DIM principal components (with whitening) of the **training database's**
  descriptors, ``z = (y - mean) P^T / std`` (DIM values), then code them (default ``fp32``).
- codes, per value: ``fp32`` 4 bytes, ``fp16`` 2 bytes (IEEE half, relative error <= 2^-11 in its normal
  range), ``int8`` 1 byte with a per-dimension scale fit on the training database
  (``q = round(127 z_d / scale_d)`` clipped to +-127, ``scale_d = max |z_d|`` over the training database, so
  ``|error| <= scale_d / 254`` inside that range), ``sign`` 1 bit (``z_d >= 0``; decoded as
  ``+-mean |z_d|`` of the training database; packed 8 per byte). Without ``pca`` the codes apply to the D raw
  values (the int8 scale and sign magnitude are then fit per raw dimension).
- ``+ego``: the ego's own descriptor goes through the same codec; by default the ego keeps its full descriptor.

Bytes per message (:attr:`ShareCodec.bytes_per_message`) are the descriptor payload only: ``values x bytes
per value`` (``ceil(values / 8)`` for sign), no headers, ids or poses. The codec's parameters (mean,
components, scales) are fixed after fitting and known to every robot, so they are not sent.

Decoding un-whitens, back-projects to D and L2-normalises (:meth:`ShareCodec.decode`), so fusion, re-ordering
and ranking run unchanged on D-dimensional unit vectors: **fusion runs on the decompressed collaborators'
descriptors**, against the full database. Because decoding returns to the original space, whitening changes
only what the quantisers see (an equal variance per component); retrieval itself is not whitened.

:func:`fit_codecs` fits several specs on one training database with one PCA; :func:`compress_collaborators`
applies a codec to a split's :class:`~covpr.evaluation.descriptors.Descriptors` (the benchmark's entry point);
:func:`message_bytes` gives a spec's size without fitting; :func:`team_budget` says how often every robot of a
team can share on one link, :func:`link_budget` tabulates that per spec and team size.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from ..errors import UsageError
from .descriptors import Descriptors, embed

CODES = ("fp32", "fp16", "int8", "sign")
BYTES_PER_VALUE = {"fp32": 4.0, "fp16": 2.0, "int8": 1.0, "sign": 0.125}
GRAMMAR = "none, CODE or pcaDIM[-CODE], optionally +ego; CODE one of fp32, fp16, int8, sign (e.g. pca256-int8)"
_SPEC = re.compile(r"^(?:pca(?P<dim>[0-9]+)(?:-(?P<code1>[a-z0-9]+))?|(?P<code2>[a-z0-9]+))(?P<ego>\+ego)?$")


@dataclass(frozen=True)
class ShareSpec:
    """A parsed share spec. pca_dim: components kept (None = no PCA); code: one of :data:`CODES`;
    ego: the ego's descriptor is compressed too."""

    text: str
    pca_dim: int | None
    code: str
    ego: bool = False

    @property
    def is_none(self) -> bool:
        return self.text == "none"

    @property
    def needs_fit(self) -> bool:
        """PCA, int8 scales and sign magnitudes are fit on a training database; fp32 / fp16 alone are not."""
        return self.pca_dim is not None or self.code in ("int8", "sign")


def parse_share(text: str, flag: str = "--share") -> ShareSpec:
    """Parse the grammar of the module docstring; bad input is a :class:`UsageError` naming ``flag``."""
    t = text.strip().lower()
    if t == "none":
        return ShareSpec("none", None, "fp32")
    m = _SPEC.match(t)
    code = (m.group("code1") or m.group("code2") or "fp32") if m else None
    if m is None or code not in CODES:
        raise UsageError(f"{flag}: cannot read {text!r}; expected {GRAMMAR}")
    dim = m.group("dim")
    if dim is not None and (len(dim.lstrip("0")) > 7 or int(dim) <= 0):  # int() of 4,300+ digits raises
        raise UsageError(f"{flag}: {text[:40]!r}{'...' if len(text) > 40 else ''}: the PCA dimension must be an "
                         "integer in 1..9999999")
    return ShareSpec(t, None if dim is None else int(dim), code, bool(m.group("ego")))


@dataclass(frozen=True)
class PCA:
    """PCA with whitening fit on (M, D) descriptors. mean (D,), components (k, D) orthonormal rows in
    decreasing variance, std (k,) per-component standard deviation (whitening divides by it)."""

    mean: np.ndarray
    components: np.ndarray
    std: np.ndarray

    @property
    def dim(self) -> int:
        return int(self.components.shape[0])

    def project(self, x: np.ndarray) -> np.ndarray:
        """(M, D) -> (M, k) whitened coefficients."""
        return ((x - self.mean) @ self.components.T / self.std).astype(np.float32)

    def reconstruct(self, z: np.ndarray) -> np.ndarray:
        """(M, k) whitened coefficients -> (M, D), in the original space (not normalised)."""
        return ((z * self.std) @ self.components + self.mean).astype(np.float32)

    def truncate(self, dim: int) -> PCA:
        """The first ``dim`` components (the same as fitting ``dim`` directly)."""
        return PCA(self.mean, self.components[:dim], self.std[:dim])


def fit_pca(x: np.ndarray, dim: int, name: str = "pca") -> PCA:
    """PCA of ``x`` (M, D) float rows, exact, in float64: the eigendecomposition of the smaller of the Gram
    matrix ``Xc Xc^T`` (M x M) and the scatter matrix ``Xc^T Xc`` (D x D) of the centred data (the same
    components as a thin SVD, several times faster for descriptor-sized matrices). ``dim`` must not exceed
    the rank bound ``min(M - 1, D)``."""
    x = np.asarray(x, np.float32)
    m, d = x.shape
    limit = min(m - 1, d)
    if dim > limit:
        raise UsageError(f"{name}: {dim} components asked for, but {m} training descriptors of dimension {d} "
                         f"give at most {limit}")
    t = torch.from_numpy(x).to(torch.float64)
    mean = t.mean(0)
    xc = t - mean
    if m <= d:
        lam, u = torch.linalg.eigh(xc @ xc.T)  # ascending
        lam, u = lam.flip(0)[:dim].clamp(min=0.0), u.flip(1)[:, :dim]
        sing = lam.sqrt()
        comps = (xc.T @ u / sing.clamp(min=1e-12)).T  # (dim, D): V_k = Xc^T U_k / s_k
    else:
        lam, v = torch.linalg.eigh(xc.T @ xc)
        lam, comps = lam.flip(0)[:dim].clamp(min=0.0), v.flip(1)[:, :dim].T
        sing = lam.sqrt()
    std = sing / math.sqrt(max(m - 1, 1))
    std = torch.clamp(std, min=max(float(std[0]) * 1e-6, 1e-12))  # a zero-variance component stays finite
    return PCA(mean.numpy().astype(np.float32), comps.numpy().astype(np.float32), std.numpy().astype(np.float32))


@dataclass(frozen=True, eq=False)
class ShareCodec:
    """A fitted codec for ``spec``: pca (None without PCA); scale (k,) int8 scales; magnitude (k,) sign
    magnitudes; k = pca.dim or D."""

    spec: ShareSpec
    input_dim: int
    pca: PCA | None
    scale: np.ndarray | None
    magnitude: np.ndarray | None

    @property
    def values(self) -> int:
        """Numbers per message."""
        return self.pca.dim if self.pca is not None else self.input_dim

    @property
    def bytes_per_message(self) -> int:
        return math.ceil(self.values * BYTES_PER_VALUE[self.spec.code])

    def _coefficients(self, x: np.ndarray) -> np.ndarray:
        return self.pca.project(x) if self.pca is not None else np.asarray(x, np.float32)

    def encode(self, x: np.ndarray) -> np.ndarray:
        """(M, D) unit descriptors -> (M, bytes_per_message) uint8: exactly the bytes a robot sends."""
        z = self._coefficients(np.asarray(x, np.float32))
        code = self.spec.code
        if code == "fp32":
            out = z.astype("<f4")
        elif code == "fp16":
            out = z.astype("<f2")
        elif code == "int8":
            out = np.clip(np.rint(127.0 * z / self.scale), -127, 127).astype(np.int8)
        else:
            return np.packbits(z >= 0, axis=1)
        return np.ascontiguousarray(out).view(np.uint8).reshape(len(z), -1)

    def decode(self, msg: np.ndarray) -> np.ndarray:
        """(M, bytes_per_message) uint8 -> (M, D) float32 unit descriptors in the original space."""
        msg = np.ascontiguousarray(msg, np.uint8)
        code, k = self.spec.code, self.values
        if code == "fp32":
            z = msg.view("<f4").astype(np.float32)
        elif code == "fp16":
            z = msg.view("<f2").astype(np.float32)
        elif code == "int8":
            z = msg.view(np.int8).astype(np.float32) * (self.scale / 127.0)
        else:
            bits = np.unpackbits(msg, axis=1, count=k).astype(np.float32)
            z = (2.0 * bits - 1.0) * self.magnitude
        y = self.pca.reconstruct(z) if self.pca is not None else z
        n = np.linalg.norm(y, axis=1, keepdims=True)
        return (y / np.maximum(n, 1e-12)).astype(np.float32)

    def roundtrip(self, x: np.ndarray) -> np.ndarray:
        """decode(encode(x)): what the receiver reconstructs, (M, D) float32 unit rows."""
        return self.decode(self.encode(x))


def fit_codec(spec: ShareSpec | str, train_db: np.ndarray, pca: PCA | None = None) -> ShareCodec:
    """Fit ``spec``'s PCA and quantiser parameters on the training database's descriptors (M, D).
    pca: an already fitted PCA of ``train_db`` with at least ``spec.pca_dim`` components (truncated here)."""
    if isinstance(spec, str):
        spec = parse_share(spec)
    x = np.asarray(train_db, np.float32)
    if x.ndim != 2 or len(x) == 0:
        raise UsageError(f"--share {spec.text}: needs training database descriptors (M, D), got {x.shape}")
    if spec.is_none:
        return ShareCodec(spec, int(x.shape[1]), None, None, None)
    if spec.pca_dim is None:
        pca = None
    elif pca is not None and pca.dim >= spec.pca_dim:
        pca = pca.truncate(spec.pca_dim)
    else:
        pca = fit_pca(x, spec.pca_dim, f"--share {spec.text}")
    z = pca.project(x) if pca is not None else x
    scale = magnitude = None
    if spec.code == "int8":
        scale = np.maximum(np.abs(z).max(0), 1e-12).astype(np.float32)
    elif spec.code == "sign":
        magnitude = np.maximum(np.abs(z).mean(0), 1e-12).astype(np.float32)
    return ShareCodec(spec, int(x.shape[1]), pca, scale, magnitude)


def fit_codecs(specs: list[str] | tuple[str, ...], train_db: np.ndarray) -> dict[str, ShareCodec]:
    """spec text -> fitted codec for every spec, sharing one PCA (the largest asked for, truncated for the others)."""
    parsed = [parse_share(t) for t in specs]
    dims = [s.pca_dim for s in parsed if s.pca_dim is not None]
    base = fit_pca(train_db, max(dims), f"--share pca{max(dims)}") if dims else None
    return {t: fit_codec(s, train_db, base) for t, s in zip(specs, parsed, strict=True)}


def train_database_descriptors(model: torch.nn.Module, data_root: str | os.PathLike, image_size: int,
                               batch_size: int = 32) -> np.ndarray:
    """(Ndb, D) float32 descriptors of the ``train`` split's database of ``data_root`` (what codecs are fit
    on); only the database images are decoded."""
    from ..data.reader import available_splits, open_split
    from ..data.torch_data import load_images

    if "train" not in available_splits(data_root):
        raise UsageError(f"--share: the codec is fit on the train split's database of the same dataset, but "
                         f"{data_root} has no train split (splits: {', '.join(available_splits(data_root))})")
    train = open_split(data_root, "train")
    images = load_images([train.image_path(f) for f in train.database], image_size)
    return embed(model, images, batch_size).numpy().astype(np.float32)


def fit_share_codec(spec: ShareSpec | str, model: torch.nn.Module, data_root: str | os.PathLike,
                    image_size: int, batch_size: int = 32) -> ShareCodec | None:
    """``spec``'s codec fit on ``model``'s descriptors of the train database of ``data_root``; None for
    ``none``. The PCA size is checked against the database size before anything is embedded."""
    from ..data.reader import available_splits, open_split

    if isinstance(spec, str):
        spec = parse_share(spec)
    if spec.is_none:
        return None
    if not spec.needs_fit:
        d = int(model.output_dim)
        return ShareCodec(spec, d, None, None, None)
    if spec.pca_dim is not None and "train" in available_splits(data_root):
        n, d = len(open_split(data_root, "train").database), int(model.output_dim)
        if spec.pca_dim > min(n - 1, d):
            raise UsageError(f"--share {spec.text}: {spec.pca_dim} components asked for, but the train database "
                             f"({n} descriptors of dimension {d}) gives at most {min(n - 1, d)}")
    return fit_codec(spec, train_database_descriptors(model, data_root, image_size, batch_size))


def compress_collaborators(desc: Descriptors, codec: ShareCodec | ShareSpec | str | None,
                           train_db: np.ndarray | None = None) -> Descriptors:
    """The split's descriptors as the ego sees them after the collaborators' messages are decoded: every
    valid collaborator row (and the ego's too when ``codec.spec.ego``) replaced by ``codec.roundtrip``;
    the database and padding rows are unchanged. ``None`` or a ``none`` spec returns ``desc`` itself.

    codec    : a fitted :class:`ShareCodec`, or a spec (text or :class:`ShareSpec`) fit here on ``train_db``
               (Ndb_train, D), the training database's descriptors from the same model.
    """
    if codec is None:
        return desc
    if not isinstance(codec, ShareCodec):
        spec = parse_share(codec) if isinstance(codec, str) else codec
        if spec.is_none:
            return desc
        if train_db is None and spec.needs_fit:
            raise ValueError(f"compress_collaborators: {spec.text} is fit on training database descriptors; "
                             "pass train_db")
        codec = fit_codec(spec, train_db) if spec.needs_fit else ShareCodec(spec, desc.dim, None, None, None)
    if codec.spec.is_none:
        return desc
    if desc.dim != codec.input_dim:
        raise UsageError(f"--share {codec.spec.text}: the codec was fit on {codec.input_dim}-d descriptors, "
                         f"these are {desc.dim}-d")
    mask = desc.valid.copy()
    if not codec.spec.ego:
        mask[:, 0] = False
    agents = desc.agents.copy()
    agents[mask] = codec.roundtrip(agents[mask])
    return replace(desc, agents=agents)


@dataclass(frozen=True)
class LinkBudget:
    """What a link carries for a team. messages_per_s: messages per second the link sustains in total;
    per_robot_hz: how often each robot can share its descriptor; fits: per_robot_hz >= rate_hz."""

    bytes_per_message: int
    robots: int
    link_bps: float
    rate_hz: float
    mode: str
    messages_per_s: float
    per_robot_hz: float
    fits: bool


def team_budget(bytes_per_message: int, robots: int, link_bps: float, rate_hz: float = 10.0,
                mode: str = "broadcast", overhead_bytes: int = 0) -> LinkBudget:
    """Messages per second a team of ``robots`` sustains on one shared link of ``link_bps`` bit/s.

    mode "broadcast": each robot sends one message per frame that every teammate hears (a shared radio
    channel), so a frame costs ``robots`` messages; "unicast": each robot sends its message to each of the
    ``robots - 1`` others, ``robots (robots - 1)`` messages per frame. ``overhead_bytes`` per message (headers)
    is 0 unless given (UDP over IPv4 adds 28). Airtime, retransmissions and contention are not modelled.
    """
    if robots < 2:
        raise ValueError(f"team_budget: a team needs at least 2 robots, got {robots}")
    if not link_bps > 0 or not rate_hz > 0 or bytes_per_message <= 0:
        raise ValueError("team_budget: link_bps, rate_hz and bytes_per_message must be > 0")
    if mode not in ("broadcast", "unicast"):
        raise ValueError(f"team_budget: mode must be broadcast or unicast, got {mode!r}")
    msgs = link_bps / (8.0 * (bytes_per_message + overhead_bytes))
    per_frame = robots if mode == "broadcast" else robots * (robots - 1)
    per_robot = msgs / per_frame
    return LinkBudget(int(bytes_per_message), int(robots), float(link_bps), float(rate_hz), mode, msgs, per_robot,
                      per_robot >= rate_hz)


def message_bytes(spec: ShareSpec | str, dim: int) -> int:
    """Bytes per message of ``spec`` for ``dim``-dimensional descriptors (no fit needed: sizes are fixed)."""
    spec = parse_share(spec) if isinstance(spec, str) else spec
    if spec.pca_dim is not None and spec.pca_dim > dim:
        raise ValueError(f"message_bytes: {spec.text} keeps more components than the {dim}-d descriptor has")
    values = spec.pca_dim if spec.pca_dim is not None else dim
    return math.ceil(values * BYTES_PER_VALUE[spec.code])


def link_budget(bytes_by_spec: Mapping[str, int], link_bps: float, rate_hz: float = 10.0,
                team_sizes: Sequence[int] = (2, 3, 5), mode: str = "broadcast",
                overhead_bytes: int = 0) -> list[dict[str, Any]]:
    """The link-budget table: one row per spec (in the given order) with its bytes and, per team size n,
    ``"n robots: Hz each"`` (how often every robot can share, :func:`team_budget`) and
    ``"n robots: fits R Hz"`` ("yes" / "no")."""
    rows = []
    for spec, nbytes in bytes_by_spec.items():
        row: dict[str, Any] = {"spec": spec, "bytes": int(nbytes)}
        for n in team_sizes:
            b = team_budget(int(nbytes), int(n), link_bps, rate_hz, mode, overhead_bytes)
            row[f"{n} robots: Hz each"] = round(b.per_robot_hz, 1)
            row[f"{n} robots: fits {rate_hz:g} Hz"] = "yes" if b.fits else "no"
        rows.append(row)
    return rows
