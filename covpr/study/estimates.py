"""The small helpers every analysis of the study shares (:mod:`covpr.study.analysis` and
:mod:`covpr.study.gates` both import them, so neither imports the other): an estimate as its results.json
entry, a label cleaned for JSON, and the view-overlap bin of a group."""

from __future__ import annotations

from typing import Any

from ..evaluation.stats import Estimate

OVERLAP_BINS = (0.0, 0.1, 0.3, 0.5, 1.0001)
"""Edges of the view-overlap bins (fraction of the ego's view the collaborator also sees)."""


def est(e: Estimate) -> dict[str, Any]:
    """An estimate as stored in ``results.json``: :meth:`Estimate.to_dict`, plus ``decided`` (+1 / -1 / 0)
    for a tested one (a gain)."""
    d = e.to_dict()
    if e.p_value is not None:
        d["decided"] = e.decided()
    return d


def clean(v: Any) -> Any:
    """A bin label for JSON: bools, None and strings as they are, integral numbers as int, others rounded
    to 6 decimals."""
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    f = float(v)
    return int(f) if f.is_integer() else round(f, 6)


def overlap_bin(v: float | None) -> str | None:
    """The :data:`OVERLAP_BINS` label ("0.3-0.5") of a view overlap (fraction), None when unknown."""
    if v is None:
        return None
    for lo, hi in zip(OVERLAP_BINS[:-1], OVERLAP_BINS[1:], strict=True):
        if lo <= v < hi:
            return f"{lo:.1f}-{min(hi, 1.0):.1f}"
    return None


__all__ = ["OVERLAP_BINS", "clean", "est", "overlap_bin"]
