"""Numbers over seeds, the paper's claims checked against them, and the benchmark's ``report.md``.

Every reported number is a :func:`mean_std` record ``{"mean", "std", "n", "values"}`` over the trained
seeds (std is the sample standard deviation, 0 for one seed); arrays (per distance bin, per team size) keep
their shape in ``mean`` / ``std`` / ``values`` as nested lists. :func:`render_report` turns the
``results.json`` document built by :mod:`covpr.bench` into Markdown; it only formats, it computes nothing
that is not already in the document (so the report and the JSON can never disagree).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

HARDNESS = ((0.9, "easy: single-agent recall@1 saturates, little room for collaboration"),
            (0.6, "moderate"),
            (0.0, "hard"))


def mean_std(values: Sequence[Any]) -> dict[str, Any]:
    """Seeds' values (numbers or equal-shape arrays) -> {"mean", "std", "n", "values"} (NaN-aware)."""
    a = np.asarray([np.asarray(v, np.float64) for v in values], np.float64)
    n = len(a)
    if n == 0:
        return {"mean": None, "std": None, "n": 0, "values": []}
    with np.errstate(all="ignore"), _quiet():
        mean = np.nanmean(a, axis=0)
        std = np.nanstd(a, axis=0, ddof=1) if n > 1 else np.zeros_like(mean)
    return {"mean": _plain(mean), "std": _plain(std), "n": n, "values": _plain(a)}


class _quiet:
    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        self._w.__exit__(*exc)


def _plain(a: np.ndarray) -> Any:
    """ndarray -> float or nested lists, NaN -> None (valid JSON)."""
    if np.ndim(a) == 0:
        f = float(a)
        return None if not math.isfinite(f) else f
    return [_plain(x) for x in a]


def arr(ms: Mapping[str, Any], what: str = "mean") -> np.ndarray:
    """A mean_std record's mean (or std) back as a float array (None -> NaN)."""
    return np.array(_nan(ms[what]), np.float64)


def _nan(v: Any) -> Any:
    if isinstance(v, list):
        return [_nan(x) for x in v]
    return np.nan if v is None else v


def hardness_label(single_r1: float | None) -> str:
    if single_r1 is None or not math.isfinite(single_r1):
        return "unknown"
    for lo, text in HARDNESS:
        if single_r1 > lo:
            return text
    return HARDNESS[-1][1]


# --- the paper's claims -------------------------------------------------------------------------------
def _m(results: Mapping[str, Any], method: str, k: int) -> float | None:
    r = results.get("methods", {}).get(method)
    return None if r is None else r[f"recall@{k}"]["mean"]


def paper_claims(results: Mapping[str, Any]) -> list[dict[str, Any]]:
    """The paper's four claims (docs/architecture.md section 7), each with what our numbers show and whether
    they reproduce it (None when the needed numbers are missing). The distance claim needs a negative
    slope of the recall@1 gain over distance and at least 2 points more gain in the near half of the bins."""
    ks = results.get("ks", [1, 5, 10])
    k = ks[0]
    out = []
    s, f = _m(results, "single", k), _m(results, "srf", k)
    if s is not None and f is not None:
        red = (f - s) / (1 - s) if s < 1 else 0.0
        out.append({"claim": "collaboration (SRF) reduces the error by more than 50%",
                    "measured": f"error@{k} {1 - s:.3f} -> {1 - f:.3f}: {100 * red:+.0f}% relative reduction",
                    "value": red, "reproduced": bool(red > 0.5)})
    a = _m(results, "avg", k)
    if s is not None and f is not None and a is not None:
        out.append({"claim": "average pooling helps less than similarity-regularized fusion",
                    "measured": f"recall@{k} gain over single: avg {a - s:+.3f}, srf {f - s:+.3f}",
                    "value": (a - s) - (f - s), "reproduced": bool(a - s < f - s)})
    r = [_m(results, "reorder", kk) for kk in ks]
    ss = [_m(results, "single", kk) for kk in ks]
    if None not in r and None not in ss:
        worse = [kk for kk, x, y in zip(ks, r, ss, strict=True) if x < y]
        out.append({"claim": "re-ordering (summed similarity ranking) can hurt",
                    "measured": "reorder - single: " + ", ".join(f"R@{kk} {x - y:+.3f}" for kk, x, y in
                                                                  zip(ks, r, ss, strict=True)),
                    "value": min(x - y for x, y in zip(r, ss, strict=True)), "reproduced": bool(worse)})
    d = results.get("distance_sweep") or {}
    g = (d.get("gain") or {}).get("srf")
    if g is not None and d.get("values"):
        gain1 = arr(g[f"@{k}"])
        x = np.asarray(d["values"], float)
        ok = np.isfinite(gain1)
        if ok.sum() >= 2:
            slope = float(np.polyfit(x[ok], gain1[ok], 1)[0])
            half = len(x) // 2 or 1
            near, far = float(np.nanmean(gain1[:half])), float(np.nanmean(gain1[half:]))
            out.append({"claim": "the gain of collaboration shrinks with inter-robot distance",
                        "measured": f"srf - single recall@{k}: {near:+.3f} at {x[0]:g}-{x[half - 1]:g} m, "
                                    f"{far:+.3f} at {x[half]:g}-{x[-1]:g} m; slope {100 * slope:+.2f} points/m",
                        "value": slope, "reproduced": bool(slope < 0 and near - far >= 0.02)})
    return out


# --- Markdown -----------------------------------------------------------------------------------------
def _pm(ms: Mapping[str, Any] | None, idx: tuple[int, ...] = (), scale: float = 1.0, signed: bool = False) -> str:
    if ms is None or ms.get("mean") is None:
        return "n/a"
    m, s = ms["mean"], ms["std"]
    for i in idx:
        m, s = m[i], s[i]
    if m is None:
        return "n/a"
    fmt = "{:+.3f}" if signed else "{:.3f}"
    txt = fmt.format(m * scale)
    if ms.get("n", 1) > 1 and s is not None:
        txt += f" ± {s * scale:.3f}"
    return txt


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(r) + " |" for r in rows]


def _img(results: Mapping[str, Any], key: str, alt: str) -> list[str]:
    p = results.get("plots", {}).get(key)
    return [f"![{alt}]({p})", ""] if p else []


def render_report(results: Mapping[str, Any]) -> str:
    """``report.md`` from the ``results.json`` document."""
    ks = results["ks"]
    seeds = results["seeds"]
    L: list[str] = [f"# CoVPR indoor benchmark: preset `{results['preset']}`", ""]
    L += [f"- machine: {results['machine']}",
          f"- wall time: {results['wall_time_s'] / 60:.1f} min over {len(results['stages'])} stages "
          f"({sum(1 for s in results['stages'].values() if s.get('skipped'))} skipped on this run)",
          f"- seeds: {', '.join(map(str, seeds))} (every number: mean ± std over seeds)",
          f"- model: {results['model']}",
          f"- correct = a top-K database image within {results['threshold_m']} m of the ego position", ""]

    L += ["## Datasets and how hard they are", "",
          "Single-agent recall comes first: when it saturates, nothing can be learned about collaboration.", ""]
    rows = []
    for role, d in results["datasets"].items():
        h = d["hardness"]
        rows.append([f"`{role}` ({d['name']})", str(d["counts"].get("test", {}).get("queries", "?")),
                     str(d["counts"].get("test", {}).get("database", "?")), _pm(h.get("single_recall@1")),
                     f"{h['chance_recall@1']:.3f}", f"{h['occluder_frac']:.2f}", f"{h['light_changed_frac']:.2f}",
                     f"{h['moved_frac']:.2f}", f"{h['mean_overlap']:.2f}" if h["mean_overlap"] is not None else "n/a",
                     h["label"]])
    L += _table(["dataset", "test queries", "database", "single R@1", "chance R@1", "occluded", "light changed",
                 "moved", "overlap", "difficulty"], rows)
    L += ["", "chance R@1: expected recall@1 of a random database image; occluded / light changed / moved: "
              "fraction of test groups with that query-time change; overlap: mean fraction of the ego's view a "
              "collaborator also sees.", ""]

    L += ["## Methods (main dataset)", "",
          "Each method uses the model trained for it (single, reorder: the single-agent model; avg: the "
          "average-pooling model; srf, srf-cluster: the fusion model, see `trained_with`).", ""]
    rows = []
    s1 = results["methods"].get("single", {}).get(f"recall@{ks[0]}", {}).get("mean")
    for m, r in results["methods"].items():
        e1 = 1 - r[f"recall@{ks[0]}"]["mean"] if r[f"recall@{ks[0]}"]["mean"] is not None else None
        red = "" if s1 is None or e1 is None or s1 >= 1 else f"{100 * ((1 - s1) - e1) / (1 - s1):+.0f}%"
        same = r.get("gain_vs_same_model_alone", {}).get(f"@{ks[0]}")
        rows.append([f"`{m}`", r["trained_with"]] + [_pm(r[f"recall@{k}"]) for k in ks] + [red]
                    + [_pm(same, signed=True) if same else "n/a"])
    L += _table(["method", "trained_with"] + [f"R@{k}" for k in ks]
                + [f"err@{ks[0]} reduction vs single", f"R@{ks[0]} gain vs its model alone"], rows)
    L += ["", "Multi-agent models are trained further, starting from the single-agent model, so part of their "
              "gain can come from the extra training: the cross-evaluation table below separates it (the fusion "
              "model evaluated `single`) from collaboration at query time.", ""]
    L += _img(results, "error_rates", "error rate per method")

    cx = results.get("cross_evaluation") or {}
    if cx:
        L += ["## Cross-evaluation (train fusion x evaluation method, recall@1)", "",
              "Rows: the fusion the model was trained with; columns: how it is evaluated. `none` evaluated with "
              "`srf` is a single-trained model used with fusion; `srf` evaluated `single` is a fusion-trained "
              "model used alone.", ""]
        methods = list(next(iter(cx.values())))
        L += _table(["trained with"] + methods,
                    [[f"`{f}`"] + [_pm(cx[f][m][f"recall@{ks[0]}"]) for m in methods] for f in cx])
        L.append("")

    d = results.get("distance_sweep")
    if d and d.get("values"):
        L += ["## Distance sweep", "",
              "Dataset `sweep`: the collaborator stands at each distance from the ego. Gain = recall of the "
              "method minus single-agent recall on the same queries, per seed, then mean ± std.", ""]
        fused = list(d.get("gain", {}))
        head = ["bin (m)", "queries", f"single R@{ks[0]}"] + [f"{m} R@{ks[0]}" for m in fused] + \
            [f"gain {m} @{ks[0]}" for m in fused]
        rows = []
        for i, v in enumerate(d["values"]):
            rows.append([f"{v}", str(d["counts"][i]), _pm(d["recall"]["single"][f"@{ks[0]}"], (i,))]
                        + [_pm(d["recall"][m][f"@{ks[0]}"], (i,)) for m in fused]
                        + [_pm(d["gain"][m][f"@{ks[0]}"], (i,), signed=True) for m in fused])
        L += _table(head, rows) + [""]
        L += _img(results, "gain_heatmap", "gain over distance x K")
        L += _img(results, "recall_vs_distance", "recall against distance")

    t = results.get("team_size")
    if t and t.get("values"):
        L += ["## Team size (beyond the paper's two robots)", "",
              "Dataset `team`: groups of 2 to 5 robots. Left: recall of groups with n collaborators (different "
              "queries per n); right: the largest groups with only their first n collaborators used (the same "
              "queries for every n).", ""]
        methods = list(t["recall"])
        L += _table(["collaborators", "queries"] + [f"{m} R@{ks[0]}" for m in methods],
                    [[str(v), str(t["counts"][i])] + [_pm(t["recall"][m][f"@{ks[0]}"], (i,)) for m in methods]
                     for i, v in enumerate(t["values"])]) + [""]
        nest = t.get("nested")
        if nest and nest.get("values"):
            L += [f"Collaborators used, on the {nest['counts'][0]} largest groups (0 = each method's model "
                  "alone):", ""]
            L += _table(["collaborators used"] + [f"{m} R@{ks[0]}" for m in nest["recall"]],
                        [[str(v)] + [_pm(nest["recall"][m][f"@{ks[0]}"], (i,)) for m in nest["recall"]]
                         for i, v in enumerate(nest["values"])]) + [""]
        L += _img(results, "team_size", "recall against team size")

    c = results.get("conditions") or {}
    if c:
        L += ["## Query-time conditions (main dataset)", "",
              "Recall@1 of groups without and with each change; collaboration pays off where the gain is "
              "largest.", ""]
        rows = []
        for name, g in c.items():
            for i, v in enumerate(g["values"]):
                rows.append([f"{name} = {str(v).lower()}", str(g["counts"][i])]
                            + [_pm(g["recall"][m][f"@{ks[0]}"], (i,)) for m in g["recall"]]
                            + [_pm(g["gain"][m][f"@{ks[0]}"], (i,), signed=True) for m in g.get("gain", {})])
        first = next(iter(c.values()))
        L += _table(["condition", "queries"] + [f"{m} R@{ks[0]}" for m in first["recall"]]
                    + [f"gain {m}" for m in first.get("gain", {})], rows) + [""]
        L += _img(results, "conditions", "recall with and without query-time changes")

    claims = results.get("claims") or []
    if claims:
        L += ["## The paper's claims on our data", ""]
        L += _table(["claim (Li et al.)", "our data", "reproduced"],
                    [[c["claim"], c["measured"], {True: "yes", False: "no", None: "n/a"}[c["reproduced"]]]
                     for c in claims]) + [""]

    L += ["## Qualitative retrievals", "",
          "Query agents (ego first, grey frames), then the top retrievals of the single-agent model and of "
          "SRF fusion: green = within the threshold of the ego, red = wrong.", ""]
    L += _img(results, "qualitative", "qualitative retrievals")
    fails = results.get("failures") or []
    L += ["## Failure cases", "",
          f"Test queries of the main dataset that fusion gets wrong at R@1 ({len(fails)} shown, largest "
          "top-1 error first); the last column is the nearest correct database image.", ""]
    L += _img(results, "failures", "failure cases")
    if fails:
        L += _table(["query", "top-1 error (m)", "single correct", "condition"],
                    [[f["query_id"], "other scene" if f["top1_error_m"] is None else f"{f['top1_error_m']:.1f}",
                      "yes" if f["single_correct"] else "no", f["condition"]] for f in fails]) + [""]

    L += ["## Training runs", ""]
    L += _table(["run", "fusion", "seed", "epochs", "best val R@1", "img/s", "wall (s)", "config sha256"],
                [[f"`{name}`", r["fusion"], str(r["seed"]), str(r["epochs"]),
                  "n/a" if r["best_val_recall@1"] is None or r["best_val_recall@1"] < 0 else f"{r['best_val_recall@1']:.3f}",
                  f"{r['images_per_s']:.1f}", f"{r['wall_s']:.0f}", r["config_sha256"][:12]]
                 for name, r in results["training"].items()]) + [""]
    L += ["## Stages", ""]
    L += _table(["stage", "wall (s)", "this run"],
                [[n, f"{s['wall_s']:.1f}", "skipped (done before)" if s.get("skipped") else "ran"]
                 for n, s in results["stages"].items()]) + [""]
    L += ["Dataset spec sha256: " + ", ".join(f"`{r}` {d['spec_sha256'][:12]}" for r, d in results["datasets"].items()),
          ""]
    return "\n".join(L) + "\n"
