"""The study's report: ``report.md`` and ``plots/*.png`` from the ``results.json`` document of
:mod:`covpr.study.analysis` (and the grid images the ``grids`` stage drew).

The report only formats: it computes nothing that is not already in the document, so the report, the JSON
and the README's claims table (:func:`claims_table`, the same function) can never disagree. Every recall
prints as ``0.530 [0.47, 0.59]`` (mean over seeds, 95% interval), every gain as ``+0.043 [+0.01, +0.08]``
with its query-level p-value (``p_adj`` where it belongs to a family), bold only when the analysis marked
it decided, and every table states its groups, buildings, seeds and resampling scheme.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..evaluation.stats import MIN_GROUPS, format_p
from .layout import PLOTS_DIR

HARDNESS = ((0.9, "easy: single-agent recall@1 saturates, little room for collaboration"),
            (0.6, "moderate"),
            (0.0, "hard"))


def hardness_label(single_r1: float | None) -> str:
    if single_r1 is None or not math.isfinite(single_r1):
        return "unknown"
    for lo, text in HARDNESS:
        if single_r1 > lo:
            return text
    return HARDNESS[-1][1]


def fmt(e: Mapping[str, Any] | None, signed: bool = False, p: bool = False) -> str:
    """An estimate record as ``0.530 [0.47, 0.59]`` (``signed``: ``+0.043 [+0.01, +0.08]``; ``p``: its
    p-value, adjusted within its family when it has one). Bold: the analysis decided it (``decided``)."""
    if not e or e.get("mean") is None:
        return "n/a"
    lo, hi = e["ci95"]
    if signed:
        txt = f"{e['mean']:+.3f} [{_n(lo, '+.2f')}, {_n(hi, '+.2f')}]"
    else:
        txt = f"{e['mean']:.3f} [{_n(lo, '.2f')}, {_n(hi, '.2f')}]"
    if p and e.get("p_adjusted") is not None:
        txt += " " + format_p(e["p_adjusted"]).replace("p", "p_adj", 1)
    elif p and e.get("p_value") is not None:
        txt += " " + format_p(e["p_value"])
    if signed and _decided(e):
        txt = f"**{txt}**"
    return txt


def _decided(e: Mapping[str, Any]) -> bool:
    """Decided by the analysis (test and interval agree); estimates without a test: by the interval."""
    if "decided" in e:
        return bool(e["decided"])
    lo, hi = e["ci95"]
    return lo is not None and hi is not None and (lo > 0 or hi < 0) and e.get("n", 0) >= MIN_GROUPS


def _n(v: float | None, spec: str) -> str:
    return "n/a" if v is None else format(v, spec)


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.0f}%"


def plural(n: Any, word: str) -> str:
    """``"1 building"``, ``"12 buildings"`` (``n`` as given when it is not a count, e.g. "?")."""
    return f"{n} {word}" if n == 1 or n == "1" else f"{n} {word}s"


def detectable_text(v: float | None) -> str:
    """The gain a test detects with 80% power, in points; 0 means no group differs between the two methods
    (the bootstrap spread is 0), where no size can be given, so it says that instead of "0.0 points"."""
    if v is None or not math.isfinite(v):
        return "n/a"
    if v <= 0:
        return "none estimable (no group differs)"
    return f"{100 * v:.1f} points"


MAX_LINE = 118
"""Prose lines of report.md are wrapped to this width (Markdown joins them into one paragraph again)."""


def _wrap(lines: Sequence[str]) -> list[str]:
    """Prose lines wrapped to :data:`MAX_LINE`; tables, images and headings kept whole."""
    import textwrap

    out: list[str] = []
    for line in (part for text in lines for part in text.split("\n")):
        if len(line) <= MAX_LINE or line.startswith(("|", "![", "#")):
            out.append(line)
            continue
        indent = "  " if line.startswith("- ") else ""
        out += textwrap.wrap(line, MAX_LINE, subsequent_indent=indent, break_long_words=False,
                             break_on_hyphens=False)
    return out


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(r) + " |" for r in rows]


def _img(results: Mapping[str, Any], key: str, alt: str) -> list[str]:
    p = results.get("plots", {}).get(key)
    return [f"![{alt}]({p})", ""] if p else []


def grouped_table(g: Mapping[str, Any], key: str, k: int, label=str, scope: str = "") -> list[str]:
    """Long form, six columns whatever the number of series: a row per group value and series with the
    value's groups and buildings, the series' recall and its gain over the baseline (with its adjusted
    p-value; "baseline" on the baseline's own row), then a line with the scope and the family it was
    adjusted in."""
    series = list(g["recall"])
    fused = list(g.get("gain", {}))
    base = g.get("baseline", "single")
    series += [m for m in fused if m not in series]
    head = [key, "groups", "buildings", "method", f"R@{k}", f"R@{k} gain vs {base}"]
    rows = []
    for i, v in enumerate(g["values"]):
        where = [label(v), str(g["n"][i]), str((g.get("buildings") or ["?"] * len(g["n"]))[i])]
        for m in series:
            rec = fmt(g["recall"][m][f"@{k}"][i]) if m in g["recall"] else "-"
            gain = fmt(g["gain"][m][f"@{k}"][i], signed=True, p=True) if m in fused else \
                ("baseline" if m == base else "-")
            rows.append(where + [f"`{m}`", rec, gain])
    fam = g.get("family")
    note = [scope] if scope else []
    if fam and fused:
        note.append(f"p_adj: {fam['adjustment'].upper() if fam['adjustment'] == 'bh' else 'Holm'}-adjusted within "
                    f"each series' family of {fam['size']} cells ({fam['cells']})")
    return _table(head, rows) + ([""] + ["; ".join(note) + "."] if note else []) + [""]


def scope(results: Mapping[str, Any], role: str) -> str:
    """"279 groups from 12 buildings, 3 seeds, buildings resampled" for a dataset of the study."""
    d = (results.get("datasets") or {}).get(role)
    if not d:
        return ""
    how = "buildings resampled" if d.get("scheme") == "buildings" else \
        "groups resampled as independent (too few buildings to resample them)"
    label = f"`{role}`" if d.get("name", role) == role else f"`{d['name']}` (role `{role}`)"
    return (f"{label}: {plural(d['n'], 'group')} from {plural(d.get('buildings', '?'), 'building')}, "
            f"{plural(d.get('seeds', '?'), 'seed')}, {how}")


SMOKE_VERDICT = "none: a smoke run (toy size, it only shows that every stage works)"
"""The verdict column of a smoke run's claims table (``bench.smoke``): its numbers are not a result."""


def is_smoke(results: Mapping[str, Any]) -> bool:
    """The study is a smoke run (``bench.smoke`` of its preset)."""
    return bool(((results.get("preset_resolved") or {}).get("bench") or {}).get("smoke"))


def claims_table(results: Mapping[str, Any]) -> str:
    """The claims table of the report and of the README (one function, so they cannot disagree). A smoke
    run's table gives no verdicts (:data:`SMOKE_VERDICT`)."""
    claims = results.get("claims") or []
    smoke = is_smoke(results)

    def verdict(c: Mapping[str, Any]) -> str:
        if smoke:
            return SMOKE_VERDICT
        v = c["verdict"] or "n/a"
        halves = c.get("halves")
        if halves:  # the distance claim: the verdict is its first half; the second is said beside it
            v += (f" (the half 'the gain shrinks'; the half 'it stays positive far away': "
                  f"{halves['stays_positive_far']})")
        if c.get("detectable") is not None:
            v += f" (gain detectable with 80% power: {detectable_text(c['detectable'])})"
        return v + (f"; caveat: {c['caveat']}" if c.get("caveat") else "")

    rows = [[c["claim"], f"`{c['endpoint']['dataset']}` R@{c['endpoint']['k']}, {c['endpoint']['statistic']}",
             c["measured"] + f" ({plural(c['groups'], 'group')}, {plural(c['buildings'], 'building')}, "
                             f"{plural(c['seeds'], 'seed')})", verdict(c)] for c in claims]
    return "\n".join(_table(["claim (Li et al.)", "declared endpoint", "measured", "verdict"], rows)) + "\n"


README_BEGIN = "<!-- results:begin {folder} (generated by covpr bench rebuild {folder} --readme FILE) -->"
"""The compact block of a study (:func:`readme_summary`), for the README."""
FULL_BEGIN = "<!-- results-full:begin {folder} (generated by covpr bench rebuild {folder} --readme FILE) -->"
"""The full block of a study (:func:`study_summary`), for docs/results.md."""
README_END = "<!-- results:end -->"
HEADLINE_METHODS = ("single", "srf", "avg", "reorder")
"""The methods of the compact block's main-dataset rows (those the study evaluated)."""


def readme_summary(results: Mapping[str, Any]) -> str:
    """The README's compact results block: the regime in one line, then one small table (six columns, a
    handful of rows, each with its interval and counts): the headline methods on the main dataset, SRF in
    the sweep's nearest and farthest bins and on the positive control, and a line counting the claims'
    verdicts. The same records as the report (``covpr bench rebuild DIR --readme README.md`` writes it; a
    test checks it); the full block is :func:`study_summary`."""
    k = results["ks"][0]
    reg = (results.get("regime") or {}).get("text", "regime not recorded")
    seeds = len(results["seeds"])
    L = [f"Regime: {reg}; {plural(seeds, 'seed')}; 95% intervals resample buildings and seeds.", ""]
    rows = []
    ds = results.get("datasets") or {}
    for m in HEADLINE_METHODS:
        r = (results.get("methods") or {}).get(m)
        if r is None:
            continue
        e = r[f"recall@{k}"]
        rows.append(["`gibson_like`", f"`{m}`", fmt(e), "baseline" if m == "single" else
                     fmt(r.get(f"gain@{k}"), signed=True, p=True), str(e.get("n", "?")),
                     str(e.get("buildings", ds.get("gibson_like", {}).get("buildings", "?")))])
    sw = results.get("distance_sweep") or {}
    if sw.get("values") and "srf" in (sw.get("gain") or {}):
        for i in sorted({0, len(sw["values"]) - 1}):
            rows.append([f"`sweep` {_label(sw['values'][i])} m", "`srf`", fmt(sw["recall"]["srf"][f"@{k}"][i]),
                         fmt(sw["gain"]["srf"][f"@{k}"][i], signed=True, p=True), str(sw["n"][i]),
                         str((sw.get("buildings") or ["?"] * len(sw["n"]))[i])])
    pc = results.get("positive_control") or {}
    if pc.get("values") and "srf" in (pc.get("gain") or {}):
        i = pc["values"].index(True) if True in pc["values"] else 0
        rows.append(["`control`", "`srf`", fmt(pc["recall"]["srf"][f"@{k}"][i]),
                     fmt(pc["gain"]["srf"][f"@{k}"][i], signed=True, p=True), str(pc["n"][i]),
                     str((pc.get("buildings") or ["?"] * len(pc["n"]))[i])])
    if rows:
        L += _table(["dataset", "method", f"R@{k}", f"R@{k} gain vs single", "groups", "buildings"], rows) + [""]
    claims = results.get("claims") or []
    if claims:
        if is_smoke(results):
            L += [f"Claims: {len(claims)} declared, no verdicts (a smoke run).", ""]
        else:
            verdicts = [c["verdict"] or "n/a" for c in claims]
            L += [f"Claims, each by its declared endpoint ({len(claims)}): " + ", ".join(
                f"{verdicts.count(v)} {v}" for v in dict.fromkeys(verdicts)) + ".", ""]
    return "\n".join(_wrap(L)).rstrip("\n") + "\n"


def _label(v: Any) -> str:
    return f"{v:g}" if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v)


def study_summary(results: Mapping[str, Any]) -> str:
    """The full results block of a study (docs/results.md): regime, datasets, methods, claims, positive
    control and gates, from the same records as the report (``covpr bench rebuild DIR --readme FILE``
    writes it where FILE holds its markers; a test checks it)."""
    k = results["ks"][0]
    reg = (results.get("regime") or {}).get("text", "regime not recorded")
    L = [f"Regime of every table below: {reg}; {len(results['seeds'])} seeds; {results['statistics']['interval']}.",
         ""]
    rows = []
    for role, d in results["datasets"].items():
        mdg = (d.get("detectable_gain") or {}).get(f"@{k}")
        rows.append([f"`{role}`", str(d["n"]), str(d.get("buildings", "?")),
                     "buildings" if d.get("scheme") == "buildings" else "groups (too few buildings)",
                     fmt(d["single_recall"][f"@{k}"]), detectable_text(mdg)])
    L += _table(["dataset", "test groups", "buildings", "resampled", f"single R@{k}",
                 f"R@{k} gain detectable (80% power)"], rows) + [""]
    if results.get("methods"):
        rows = [[f"`{m}`", r["trained_with"], fmt(r[f"recall@{k}"]), fmt(r.get(f"gain@{k}"), signed=True, p=True),
                 fmt(r.get(f"gain_vs_equal_training@{k}"), signed=True, p=True)]
                for m, r in results["methods"].items()]
        L += [f"Methods on {scope(results, 'gibson_like')}:", ""]
        L += _table(["method", "trained_with", f"R@{k}", f"R@{k} gain vs single", f"R@{k} gain vs equal training"],
                    rows) + [""]
    if results.get("claims"):
        L += ["The paper's claims, each by its declared endpoint:", "", claims_table(results).rstrip("\n"), ""]
    pc = results.get("positive_control")
    if pc and pc.get("values"):
        L += ["Positive control (the ego's image degraded, a collaborator within 1 m seeing at least half of its "
              "view clearly):", ""]
        L += grouped_table(pc, "ego degraded", k, label=lambda v: "yes" if v else "no", scope=scope(results, "control"))
    if (results.get("gated") or {}).get("methods"):
        g = results["gated"]
        L += [f"Gated fusion on the single-agent model at R@{k} (targets: no decided loss in any sweep or heading "
              f"bin, gain from {g['far_m']:g} m on within +-{100 * g['margin']:g} point, not below SRF where the "
              "view is shared nor on `gibson_like`):", ""]
        L += gate_tables(results)
    return "\n".join(_wrap(L)).rstrip("\n") + "\n"


def replace_readme_block(text: str, folder: str, block: str, marker: str = README_BEGIN) -> str:
    """``text`` with the results block of ``folder`` replaced by ``block`` (the markers must be there;
    ``marker``: :data:`README_BEGIN` for the compact block, :data:`FULL_BEGIN` for the full one)."""
    begin = marker.format(folder=folder)
    i = text.find(begin)
    j = text.find(README_END, max(i, 0))
    if i < 0 or j < i:
        raise ValueError(f"no results block for {folder}: add the lines {begin!r} and {README_END!r}")
    return text[: i + len(begin)] + "\n" + block + text[j:]


def check_results_blocks(text: str, folder: str) -> None:
    """ValueError unless ``text`` holds a results block of ``folder`` (compact or full), each whole, once."""
    found = False
    for marker in (README_BEGIN, FULL_BEGIN):
        begin = marker.format(folder=folder)
        if text.count(begin) > 1:
            raise ValueError(f"the block {begin!r} is there {text.count(begin)} times; keep one")
        if begin in text:
            replace_readme_block(text, folder, "", marker)
            found = True
    if not found:
        raise ValueError(f"no results block for {folder}: add the lines {README_BEGIN.format(folder=folder)!r} "
                         f"(or the full block's {FULL_BEGIN.format(folder=folder)!r}) and {README_END!r}")


def replace_results_blocks(text: str, folder: str, results: Mapping[str, Any]) -> str:
    """``text`` with every generated block of ``folder`` rewritten: the compact one (:func:`readme_summary`)
    and the full one (:func:`study_summary`), whichever it holds (at least one)."""
    check_results_blocks(text, folder)
    for marker, make in ((README_BEGIN, readme_summary), (FULL_BEGIN, study_summary)):
        if marker.format(folder=folder) in text:
            text = replace_readme_block(text, folder, make(results), marker)
    return text


def _schedule(ts: Mapping[str, Any]) -> str:
    """"single-agent up to 6 epochs, models started from it up to 4 more" (0 single-agent epochs: the model
    was taken as it is, ``bench.single``)."""
    single = "single-agent model taken as it is (no epochs in the study)" if not ts["single_epochs"] else \
        f"single-agent up to {ts['single_epochs']} epochs"
    return f"{single}, models started from it up to {ts['fine_tune_epochs']} more"


def render_report(results: Mapping[str, Any]) -> str:
    """``report.md`` from the ``results.json`` document."""
    ks = results["ks"]
    k = ks[0]
    seeds = results["seeds"]
    st = results["statistics"]
    L: list[str] = [f"# CoVPR indoor benchmark: preset `{results['preset']}`", ""]
    L += [f"- machine{'s' if len(results['machines']) > 1 else ''}: " + "; ".join(results["machines"]),
          f"- wall time: {results['wall_time_s'] / 60:.1f} min over {len(results['stages'])} stages",
          f"- seeds: {', '.join(map(str, seeds))}",
          f"- model: {results['model']}; {_schedule(results['training_schedule'])}",
          f"- correct = a top-K database image within {results['threshold_m']} m of the ego position",
          f"- regime: {(results.get('regime') or {}).get('text', 'not recorded')}",
          f"- every number: mean over seeds `[95% interval]`; {st['interval']}; {st['resamples']} replicates, "
          f"seeded (up to {st.get('largest_resamples', st['resamples'])} where an end came near 0); the largest "
          f"Monte-Carlo error of an interval end is {_n(st.get('largest_mc_error'), '.4f')} (of a declared "
          f"endpoint: {_n(st.get('largest_mc_error_of_an_endpoint'), '.4f')}). Gains: method minus "
          f"`single` on the same groups; p: {st['test']}; families of cells: {st['multiplicity']}. Bold: "
          f"{st['decided']} (never with fewer than {MIN_GROUPS} groups).", ""]

    L += ["## Datasets and how hard they are", "",
          "Single-agent recall comes first: when it saturates, nothing can be learned about collaboration. "
          "The detectable gain is the one a two-sided 5% test finds with 80% power at the dataset's size "
          "(paired, at the observed discordance of SRF and single). Buildings are the unit the intervals "
          "resample; with fewer than 5 the groups are resampled as if independent and the between-building "
          "variance is not in the interval.", ""]
    rows, mix = [], []
    for role, d in results["datasets"].items():
        sr = d["single_recall"][f"@{k}"]
        mdg = d.get("detectable_gain", {})
        rows.append([f"`{role}` ({d['name']})", str(d["n"]), str(d.get("buildings", "?")),
                     "buildings" if d.get("scheme") == "buildings" else "groups",
                     str(d["counts"].get("test", {}).get("database", "?")),
                     fmt(sr), f"{d['chance_recall@1']:.3f}" if d.get("chance_recall@1") is not None else "n/a",
                     detectable_text(mdg.get(f"@{k}")), hardness_label(sr["mean"])])
        mix.append([f"`{role}`", _pct(d.get("near_wall_frac")), _pct(d.get("occluder_frac")),
                    _pct(d.get("light_changed_frac")), _pct(d.get("moved_frac")),
                    f"{d['mean_overlap']:.2f}" if d.get("mean_overlap") is not None else "n/a"])
    L += _table(["dataset", "test groups", "buildings", "resampled", "database", f"single R@{k}", "chance R@1",
                 f"R@{k} gain detectable (80% power)", "difficulty"], rows)
    L += ["", "chance R@1: expected recall@1 of a random database image. What the test groups hold:", ""]
    L += _table(["dataset", "ego faces near wall", "occluded", "light changed", "moved", "overlap"], mix)
    L += ["", "ego faces near wall: the ego view's median depth is under 1 m; overlap: mean fraction of the ego's "
              "view a collaborator also sees.", ""]
    td = results.get("training_data") or {}
    if td:
        L += ["Training-only datasets: " + "; ".join(
            f"`{r}` ({d['name']}, collaborators {d['distance_range_m'][0]:.1f} to {d['distance_range_m'][1]:.1f} m, "
            f"mean {d['mean_distance_m']:.1f} m)" if d.get("distance_range_m") else f"`{r}` ({d['name']})"
            for r, d in td.items()), ""]

    if results.get("methods"):
        L += ["## Methods (main dataset)", "",
              f"{scope(results, 'gibson_like')}. Each method uses the model trained for it "
              "(`trained_with`). Gain vs single: against the single-agent model alone; vs equal training: "
              "against the single-agent model trained as many epochs as the fusion model (the control the "
              "gain of a trained fusion is quoted against); vs its model alone: the same model evaluated on the "
              "ego only, i.e. collaboration at query time without the extra training.", ""]
        rows = []
        for m, r in results["methods"].items():
            rows.append([f"`{m}`", r["trained_with"]] + [fmt(r[f"recall@{kk}"]) for kk in ks]
                        + [fmt(r.get(f"gain@{k}"), signed=True, p=True),
                           fmt(r.get(f"gain_vs_equal_training@{k}"), signed=True, p=True),
                           fmt(r.get(f"gain_vs_same_model_alone@{k}"), signed=True, p=True)])
        L += _table(["method", "trained_with"] + [f"R@{kk}" for kk in ks]
                    + [f"R@{k} gain vs single", f"R@{k} gain vs equal training", f"R@{k} gain vs its model alone"],
                    rows) + [""]
        L += _img(results, "error_rates", "error rate per method")

    c = results.get("controls") or {}
    if c:
        L += ["## Controls", ""]
        eq = c.get("equal_training")
        if eq:
            L += [f"**Equal training.** {eq['baseline']}. Per dataset: its recall, what the extra epochs alone "
                  "change, and the fusion models' gains against it:", ""]
            rows = []
            for role, r in eq["datasets"].items():
                rows += [[f"`{role}`", fmt(r[f"recall@{k}"]), fmt(r[f"extra_training_gain@{k}"], signed=True, p=True),
                          f"`{m}`", fmt(e, signed=True, p=True)] for m, e in r[f"gain@{k}"].items()] or \
                    [[f"`{role}`", fmt(r[f"recall@{k}"]), fmt(r[f"extra_training_gain@{k}"], signed=True, p=True),
                      "-", "-"]]
            L += _table(["dataset", f"equal-training R@{k}", "extra training alone", "method",
                         f"R@{k} gain vs equal training"], rows) + [""]
            for role, r in eq["datasets"].items():
                if r.get("per_bin"):
                    L += [f"Gains against the equal-training control per bin, `{role}`:", ""]
                    L += grouped_table(r["per_bin"], "bin", k, scope=scope(results, role))
        td_ = c.get("training_distance")
        if td_:
            sl = td_[f"slope@{k}"]
            L += [f"**Training distance.** {td_['what']}. Slope of the gain over distance (points per metre): "
                  f"srf {_slope(sl['srf'])}, srf-far {_slope(sl['srf-far'])}, difference {_slope(sl['difference'])}; "
                  f"srf-far minus srf over all sweep groups: {fmt(td_[f'gain_far_minus_near@{k}'], signed=True, p=True)}"
                  + (f"; srf-far on gibson_like: R@{k} {fmt(td_.get(f'gibson_like_recall@{k}'))}"
                     if td_.get(f"gibson_like_recall@{k}") else "") + ".", ""]
            L += grouped_table(td_["per_bin"], "bin (m)", k)

    cx = results.get("cross_evaluation") or {}
    if cx:
        L += [f"## Cross-evaluation (trained model x evaluation method, R@{k}, main dataset)", "",
              "Columns: the trained model; rows: how it is evaluated. `none` with `srf` is the single-agent model "
              "used with fusion; `srf` with `single` is the fusion model used alone.", ""]
        methods = list(dict.fromkeys(m for row in cx.values() for m in row))
        for part in _chunks(list(cx), 6):  # at most 7 columns: a row per method, a column per model
            L += _table(["evaluated as"] + [f"trained `{t}`" for t in part],
                        [[f"`{m}`"] + [fmt(cx[t][m][f"recall@{k}"]) if m in cx[t] else "-" for t in part]
                         for m in methods]) + [""]

    d = results.get("distance_sweep")
    if d and d.get("values"):
        L += ["## Distance sweep", "",
              f"Dataset `sweep`: the collaborator stands at each distance from the ego, {min(d['n'])} to "
              f"{max(d['n'])} groups per bin ({sum(d['n'])} in all). Per-bin intervals are wide by nature; the "
              "trend is the least-squares slope of the per-query gain against distance over all groups.", ""]
        sl = d["slope"][f"@{k}"]
        L += _table(["series", f"slope of the R@{k} gain (points per metre)"],
                    [[f"`{m}`", _slope(e)] for m, e in sl.items()]) + [""]
        L += grouped_table(d, "bin (m)", k, scope=scope(results, "sweep"))
        L += _img(results, "gain_vs_distance", "gain against distance")
        L += _img(results, "gain_heatmap", "gain over distance x K")
        L += _img(results, "recall_vs_distance", "recall against distance")

    ex = results.get("explain") or {}
    if ex:
        L += ["## What explains a distance effect", "",
              "Distance matters through what the collaborator sees: the gain against the view overlap, same room "
              "versus different room, and on the sweep with the collaborator visible from the ego or occluded.", ""]
        for role, e in ex.items():
            L += [f"**`{role}`, by view overlap** (fraction of the ego's view the collaborator also sees):", ""]
            L += grouped_table(e["overlap"], "overlap", k, scope=scope(results, role))
            if e.get("same_room"):
                L += [f"**`{role}`, same room or not:**", ""]
                L += grouped_table(e["same_room"], "same room", k, label=lambda v: "yes" if v else "no")
            if e.get("ego_sees_collaborator"):
                L += [f"**`{role}`, collaborator visible from the ego:**", ""]
                L += grouped_table(e["ego_sees_collaborator"], "visible", k, label=lambda v: "yes" if v else "no")
                sv = e.get("slope_by_visibility") or {}
                if sv:
                    L += ["Slope over distance (points per metre): " + "; ".join(
                        f"{'visible' if flag == 'true' else 'occluded'}: " + ", ".join(
                            f"{m} {_slope(x)}" for m, x in v.items()) for flag, v in sv.items()), ""]

    h = results.get("heading")
    if h and h.get("values"):
        L += ["## Relative heading", "",
              "Dataset `heading`: the collaborator within 1 m, its heading turned by each bin (+-10 degrees) from "
              "the ego's. The paper reports that a large rotation can make collaboration hurt.", ""]
        L += grouped_table(h, "yaw difference (deg)", k, scope=scope(results, "heading"))
        L += _img(results, "gain_vs_heading", "gain against relative heading")

    t = results.get("team_size")
    if t and t.get("values"):
        L += ["## Team size (beyond the paper's two robots)", "",
              "Dataset `team`: groups of 2 to 5 robots (different groups per size).", ""]
        L += grouped_table(t, "collaborators", k, scope=scope(results, "team"))
        nest = t.get("nested") or {}
        if nest:
            first = next(iter(nest.values()))
            n_full = first["recall"][f"@{k}"][0]["n"]
            L += [f"The {n_full} largest groups with only their first n collaborators used (the same groups for "
                  "every n; n = 0 is the model alone):", ""]
            for part in _chunks(list(enumerate(first["values"])), 6):
                L += _table(["method"] + [f"{v} used, R@{k}" for _, v in part],
                            [[f"`{m}`"] + [fmt(nest[m]["recall"][f"@{k}"][i]) for i, _ in part] for m in nest]) + [""]
        L += _img(results, "team_size", "recall against team size")

    L += _gated_section(results, k)
    L += fusion_targets_section(results)

    why = results.get("why") or {}
    if why:
        L += ["## Why fusion helps or not", "",
              "Collaborator alone: the first collaborator's descriptor used for retrieval, judged at the ego's "
              "pose; c1: the similarity Y0 . Y1 of the two descriptors, the weight SRF gives the collaborator.", ""]
        for role, w in why.items():
            for by in ("overlap", "distance"):
                g = w.get(by)
                if not g:
                    continue
                rows = [[str(v), str(g["n"][i]), fmt(g["recall"]["single"][f"@{k}"][i]),
                         fmt(g["recall"]["collaborator alone"][f"@{k}"][i]),
                         fmt(g["gain"]["collaborator alone"][f"@{k}"][i], signed=True, p=True),
                         fmt((g.get("similarity_c1") or [None] * len(g["n"]))[i])] for i, v in enumerate(g["values"])]
                L += [f"**`{role}`, by {by}:**", ""]
                L += _table([by, "groups", f"single R@{k}", f"collaborator alone R@{k}", "difference", "mean c1"],
                            rows) + ["", scope(results, role) + ".", ""]

    qc = results.get("quality_curve") or {}
    if qc:
        L += ["## Collaboration against descriptor quality", "",
              "Query-time fusion on every epoch checkpoint of the single-agent model: its single-agent recall and "
              "each method's gain over it on the same checkpoint (one training run per seed).", ""]
        for role, c in qc.items():
            rows = [[str(e), fmt(c["single_recall"][i]), f"`{m}`", fmt(c["gain"][m][i], signed=True, p=True)]
                    for i, e in enumerate(c["epochs"]) for m in c["gain"]]
            L += _table(["epoch", f"single R@{c['k']}", "method", f"R@{c['k']} gain vs single"], rows)
            L += ["", f"{scope(results, role)}; p_adj: adjusted over the {c['family']['size']} epochs of each method.",
                  ""]
            L += _img(results, f"quality_curve_{role}", f"gain against single-agent recall, {role}")

    pc = results.get("positive_control")
    if pc and pc.get("values"):
        L += ["## Positive control", "",
              "Dataset `control`: the ego's image degraded (image space, after rendering), a collaborator within "
              "1 m seeing at least half of the ego's view clearly. Fusion must help here; if it does not, the "
              "pipeline cannot see a gain where one exists.", ""]
        L += grouped_table(pc, "ego degraded", k, label=lambda v: "yes" if v else "no", scope=scope(results, "control"))

    cond = results.get("conditions") or {}
    if cond:
        L += ["## Query-time conditions and blank walls (main dataset)", "",
              "Groups without and with each change; `near_wall`: the ego view's median depth is under 1 m (an "
              "uninformative view, where the paper expects collaboration to pay off most).", ""]
        for name, g in cond.items():
            L += grouped_table(g, name, k, label=lambda v: "yes" if v else "no", scope=scope(results, "gibson_like"))
        L += _img(results, "conditions", "recall with and without query-time changes")

    comp = results.get("compression")
    if comp and comp.get("recall"):
        L += ["## What a robot sends: recall against bytes per message", "",
              f"Collaborators send their {comp['descriptor_dim']}-d descriptor compressed (the ego keeps its own "
              "full descriptor; fusion runs on the decompressed descriptors; PCA with whitening is fit on the "
              "training database of the main dataset).", ""]
        codes = comp["codes"]
        ms = list(dict.fromkeys([*comp["recall"], *comp["gain"]]))
        L += _table(["code", "bytes", "method", f"R@{k}", f"R@{k} gain vs single"],
                    [[f"`{c_}`", str(comp["bytes"][c_]), f"`{m}`", fmt((comp["recall"].get(m) or {}).get(c_)),
                      fmt((comp["gain"].get(m) or {}).get(c_), signed=True, p=True)] for c_ in codes for m in ms]) + [""]
        for code, why in (comp.get("not_evaluated") or {}).items():
            L += [f"`{code}` was not evaluated: {why}.", ""]
        lk = comp.get("link")
        if lk:
            L += [f"Messages on a shared {lk['link_bit_s'] / 1e6:g} Mbit/s link at {lk['rate_hz']:g} Hz per robot:", ""]
            rows = lk["rows"]
            if rows:
                heads = list(rows[0])
                L += _table(heads, [[str(r[h_]) for h_ in heads] for r in rows]) + [""]
        L += _img(results, "recall_vs_bytes", "recall against bytes per message")

    gem = results.get("gem")
    if gem and gem.get("methods"):
        L += ["## A second aggregator: GeM", "",
              "The same backbone with GeM pooling and a linear projection instead of NetVLAD, trained single and "
              "with fusion; gains against the GeM single-agent model.", ""]
        L += _table(["model", "trained", "method"] + [f"R@{kk}" for kk in ks] + [f"R@{k} gain"],
                    [[f"`{n}`", r["trained"], r["method"]] + [fmt(r[f"recall@{kk}"]) for kk in ks]
                     + [fmt(r.get(f"gain@{k}"), signed=True, p=True)] for n, r in gem["methods"].items()]) + [""]

    claims = results.get("claims") or []
    if claims:
        declared = ("Each claim's primary endpoint was declared in the preset before the run" if
                    results.get("endpoints_declared") else
                    "This study ran before endpoints were declared in presets: its endpoints are the code's defaults "
                    "(covpr.study.preset.DEFAULT_ENDPOINTS), fixed before this rebuild but not before the run")
        L += ["## The paper's claims on our data", ""]
        if is_smoke(results):
            L += ["**A smoke run**: every stage ran at toy size (a few groups from one or two buildings) to show "
                  "that it works, so no claim is decided here and the table gives no verdicts; the measured numbers "
                  "are printed only to show that the endpoints are computed. A study that decides them: the `cpu` "
                  "or `indoor` preset (docs/bench.md).", ""]
        else:
            L += [f"Regime: {claims[0]['regime']}. {declared}; the verdict applies one rule: {st['verdict']}.", ""]
        L += [claims_table(results)]

    if results.get("plots", {}).get("qualitative"):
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
    L += _table(["run", "fusion", "data", "seed", "epochs", "best val R@1", "img/s", "wall (s)", "recipe sha256"],
                [[f"`{name}`", r["fusion"], r.get("data", "gibson_like"), str(r["seed"]), str(r["epochs"]),
                  "n/a" if r["best_val_recall@1"] is None or r["best_val_recall@1"] < 0 else f"{r['best_val_recall@1']:.3f}",
                  f"{r['images_per_s']:.1f}", f"{r['wall_s']:.0f}", r["recipe_sha256"][:12]]
                 for name, r in results["training"].items()]) + [""]
    L += training_curves(results)
    L += ["## Stages", ""]
    L += _table(["stage", "wall (s)", "this run"],
                [[n, f"{s_['wall_s']:.1f}", "skipped (done before)" if s_.get("skipped") else "ran"]
                 for n, s_ in results["stages"].items()]) + [""]
    L += ["Dataset spec sha256: " + ", ".join(f"`{r}` {d['spec_sha256'][:12]}" for r, d in results["datasets"].items()),
          ""]
    return "\n".join(_wrap(L)) + "\n"


def training_curves(results: Mapping[str, Any]) -> list[str]:
    """Every trained model's per-epoch curve, one row per model and epoch (val R@K on the val split; the
    best epoch, the one evaluated, in bold). Studies recorded before the curves: nothing."""
    rows = []
    for name, r in results["training"].items():
        for e in r.get("curve") or ():
            best = e["epoch"] == r.get("best_epoch")
            cells = [_n(e.get(f"val_recall@{k}"), ".3f") for k in (1, 5, 10)]
            rows.append([f"`{name}`", f"**{e['epoch']}**" if best else str(e["epoch"]), f"{e['loss']:.4f}",
                         *(f"**{c}**" if best else c for c in cells)])
    if not rows:
        return []
    return ["### Per-epoch curves", "", "Each trained model's train loss and val recall per epoch (bold: the "
            "best epoch, whose checkpoint is evaluated). A model taken as it is has no epochs here; its own "
            "training is in its card.", ""] + _table(["run", "epoch", "loss", "val R@1", "val R@5", "val R@10"],
                                                     rows) + [""]


GATE_TARGETS = (("no_decided_loss", "no decided loss (sweep, heading)"),
                ("far_within_margin", "non-inferior far away"),
                ("near_not_below_srf", "nearest bin non-inferior to SRF"),
                ("shared_not_below_srf", "shared view not below SRF"),
                ("gibson_not_below_srf", "gibson_like non-inferior to SRF"))


def gate_tables(results: Mapping[str, Any]) -> list[str]:
    """The gates' numbers (decided losses, far gain, differences to SRF, fusion rate) and which targets each
    meets: the report's "Gated fusion" section and the README block."""
    g = results["gated"]
    rows = []
    for m, r in g["methods"].items():
        losses = "; ".join(f"{name.replace('_', ' ')}: {', '.join(map(str, v['decided_losses'])) or 'none'}"
                           f" of {v['bins']}" for name, v in r.get("losses", {}).items())
        rows.append([f"`{m}`", losses or "n/a", fmt(r.get("far_gain"), signed=True, p=True),
                     fmt(r.get("near_vs_srf"), signed=True, p=True), fmt(r.get("shared_vs_srf"), signed=True, p=True),
                     fmt(r.get("gibson_vs_srf"), signed=True, p=True),
                     fmt((r.get("fused_by_distance") or {}).get("overall"))])
    L = _table(["gate", "bins with a decided loss", f"gain from {g['far_m']:g} m on", "minus SRF, nearest bin",
                f"minus SRF, overlap > {g['shared_overlap']:g}", "minus SRF, gibson_like", "fuses (sweep)"], rows)
    L += ["", scope(results, "sweep") + "; " + scope(results, "gibson_like") + ".", ""]
    L += _table(["gate"] + [t for _, t in GATE_TARGETS],
                [[f"`{m}`"] + [{True: "met", False: "missed", None: "n/a"}[r["targets"].get(key)]
                               for key, _ in GATE_TARGETS] for m, r in g["methods"].items()]) + [""]
    return L


def _gated_section(results: Mapping[str, Any], k: int) -> list[str]:
    """The gated fusions against their targets (covpr.study.gates)."""
    g = results.get("gated")
    if not g or not g.get("methods"):
        return []
    far, margin = g["far_m"], g["margin"]
    L = ["## Gated fusion: keeping SRF's gain, losing nothing elsewhere", "",
         f"Query-time gates on the single-agent model (a closed gate is its single-agent result): `srf-tau` fuses "
         f"a collaborator whose similarity exceeds a threshold, `srf-range` one whose measured range (true "
         f"distance plus Gaussian noise) is short enough, `srf-consistent` one whose own retrieval agrees with the "
         f"ego's, `srf-learned-gate` one whose logistic score of that evidence (fit to predict a shared view on "
         f"near and far collaborators) is high enough; each gate's parameter was chosen on a val split, never on test data. Targets at R@{k}: no bin "
         f"of the sweep or of the heading set where the loss against single is decided (after the correction "
         f"over the bins); and, as non-inferiority tests (margin {margin * 100:g} point, one-sided 95% "
         f"building-level bound), no loss against single over the sweep from {far:g} m on pooled over its bins, "
         "and not below SRF in the nearest bin and on `gibson_like`; at least SRF's gain where the view is "
         "shared (the difference's interval includes 0 or favours the gate). SRF is SRF at query time on the "
         "same single-agent model. A claim of absence is met only when its test decides it.", ""]
    L += gate_tables(results)
    by = next((r["fused_by_distance"] for r in g["methods"].values() if r.get("fused_by_distance")), None)
    if by:
        L += ["How often each gate fuses, per sweep distance bin (share of groups, 95% intervals):", ""]
        fusing = [m for m, r in g["methods"].items() if r.get("fused_by_distance")]
        for part in _chunks(fusing, 6):
            L += _table(["distance"] + [f"`{m}`" for m in part],
                        [[f"{v} m"] + [fmt(g["methods"][m]["fused_by_distance"]["rate"][i]) for m in part]
                         for i, v in enumerate(by["values"])]) + [""]
        L += _img(results, "gate_fusion_rate", "how often each gate fuses, against distance")
    sent = results.get("gate_messages")
    if sent:
        L += [f"Messages: `{m}` decides before the collaborator sends; it sends on {_pct(v['sent_share'])} of the "
              f"sweep's groups, {v['mean_bytes']:.0f} of {v['full_bytes']} bytes per collaborator and query on "
              "average." for m, v in sent.items()] + [""]
    return L


FUSION_TARGETS = (("control_share", "control gain >= {share:.0%} of avg's"),
                  ("far", "non-inferior from {far:g} m on"),
                  ("gibson_vs_srf", "gibson_like non-inferior to SRF"),
                  ("near_vs_srf", "nearest bin within {near:g} points of SRF"))


def _ni(t: Mapping[str, Any] | None) -> str:
    """A non-inferiority record: the gain with its interval and the one-sided lower bound."""
    if not t:
        return "n/a"
    return f"{fmt(t['gain'], signed=True)}, bound {_n(t.get('lower_one_sided'), '+.3f')}"


def fusion_targets_section(results: Mapping[str, Any]) -> list[str]:
    """The fusion rules (``srf-confidence``, ``avg-range``, ``avg-range-margin``) against their four targets, and
    every query-time method's numbers on the same model as its trade-off (``fusion_targets``,
    :func:`covpr.study.gates.fusion_targets`)."""
    t = results.get("fusion_targets")
    if not t or not t.get("methods"):
        return []
    k, far, near = t["k"], t["far_m"], 100 * t["near_margin"]
    labels = [(key, lab.format(share=t["control_share"], far=far, near=near)) for key, lab in FUSION_TARGETS]
    L = ["## A fusion rule that keeps averaging's gain near and loses nothing far", "",
         "`srf-confidence` weights each collaborator by what the robots can know (measured range, both robots' "
         "own retrieval confidence, the agreement of their top-5 lists); `avg-range` averages the collaborators "
         "whose measured range is short enough, `avg-range-margin` those within the widest range whose val R@1 "
         "is within a point of the best; all are calibrated on val splits; every method here "
         f"runs at query time on the `{t['model']}` model, at R@{k}. Targets: a positive-control gain at least "
         f"{t['control_share']:.0%} of averaging's (the interval of the ratio above it), non-inferior to single "
         f"from {far:g} m on and to SRF on `gibson_like` (margin {100 * t['margin']:g} point), and within "
         f"{near:g} points of SRF in the sweep's nearest bin (non-inferiority, margin {near:g} points). "
         "A target is met only when decided; the other methods' rows are their trade-offs.", ""]
    rows = []
    for m, r in t["methods"].items():
        share = r.get("control_share")
        rows.append([f"`{m}`", fmt(r.get("control_gain"), signed=True),
                     "n/a" if not share or share["mean"] is None else
                     f"{share['mean']:.2f} [{_n(share['ci95'][0], '.2f')}, {_n(share['ci95'][1], '.2f')}]",
                     _ni(r.get("far")), _ni(r.get("gibson_vs_srf")), _ni(r.get("near_vs_srf"))])
    L += _table(["method", "control gain", "share of avg's", f"minus single from {far:g} m",
                 "minus SRF, gibson_like", "minus SRF, nearest bin"], rows) + [""]
    L += _table(["method"] + [lab for _, lab in labels],
                [[f"`{m}`"] + [{True: "met", False: "missed", None: "n/a"}[r["targets"].get(key)] for key, _ in labels]
                 for m, r in t["methods"].items()]) + [""]
    return L


def _chunks(items: Sequence[Any], n: int) -> list[Sequence[Any]]:
    """``items`` in runs of at most ``n`` (tables wider than that are split into several)."""
    return [items[i: i + n] for i in range(0, len(items), n)] or [items]


def _slope(e: Mapping[str, Any] | None) -> str:
    if not e or e.get("mean") is None:
        return "n/a"
    lo, hi = e["ci95"]
    txt = f"{100 * e['mean']:+.2f} [{_n(None if lo is None else 100 * lo, '+.2f')}, {_n(None if hi is None else 100 * hi, '+.2f')}]"
    decided = lo is not None and hi is not None and (lo > 0 or hi < 0) and e.get("n", 0) >= MIN_GROUPS
    return f"**{txt}**" if decided else txt


def make_plots(out: Path, doc: dict[str, Any]) -> None:
    """Every figure of the report from the results document (interval bounds from each record's ci95)."""
    from .. import plots

    pdir = out / PLOTS_DIR
    pdir.mkdir(exist_ok=True)
    P = doc["plots"]
    ks = doc["ks"]

    def trio(recs: Sequence[Mapping[str, Any]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        def g(r, i=None):
            v = r["mean"] if i is None else r["ci95"][i]
            return np.nan if v is None else v
        return (np.array([g(r) for r in recs], float), np.array([g(r, 0) for r in recs], float),
                np.array([g(r, 1) for r in recs], float))

    def stack(table: Mapping[str, Mapping[str, Sequence[Mapping[str, Any]]]], kk: Sequence[int]):
        out_ = {}
        for m, byk in table.items():
            parts = [trio(byk[f"@{k}"]) for k in kk]
            out_[m] = tuple(np.stack([p[i] for p in parts], axis=1) for i in range(3))
        return out_

    if doc.get("methods"):
        series = {m: tuple(np.array(x) for x in zip(*[trio([r[f"recall@{k}"]]) for k in ks], strict=True))
                  for m, r in doc["methods"].items()}
        series = {m: (v[0][:, 0], v[1][:, 0], v[2][:, 0]) for m, v in series.items()}
        plots.error_bars(series, ks, pdir / "error_rates.png",
                         title=f"error rate per method, {doc['datasets']['gibson_like']['name']} test (95% intervals)")
        P["error_rates"] = f"{PLOTS_DIR}/error_rates.png"
    d = doc.get("distance_sweep")
    if d:
        if d["gain"]:
            plots.gain_heatmap(stack(d["gain"], ks), d["values"], ks, pdir / "gain_heatmap.png",
                               title="gain over single-agent recall (points), distance x K")
            P["gain_heatmap"] = f"{PLOTS_DIR}/gain_heatmap.png"
            plots.recall_vs_distance(stack(d["gain"], ks), d["values"], ks, pdir / "gain_vs_distance.png",
                                     ylabel="gain", title="gain over single against distance (bands: 95% intervals)")
            P["gain_vs_distance"] = f"{PLOTS_DIR}/gain_vs_distance.png"
        plots.recall_vs_distance(stack(d["recall"], ks), d["values"], ks, pdir / "recall_vs_distance.png")
        P["recall_vs_distance"] = f"{PLOTS_DIR}/recall_vs_distance.png"
    h = doc.get("heading")
    if h and h.get("gain"):
        plots.recall_vs_distance(stack(h["gain"], ks[:1]), h["values"], ks[:1], pdir / "gain_vs_heading.png",
                                 xlabel="yaw difference ego - collaborator (degrees)", ylabel="gain",
                                 title="gain over single against relative heading (95% intervals)")
        P["gain_vs_heading"] = f"{PLOTS_DIR}/gain_vs_heading.png"
    t = doc.get("team_size")
    if t and t.get("values"):
        nest = t.get("nested") or {}
        nested = {m: tuple(a[:, None] for a in trio(v["recall"][f"@{ks[0]}"])) for m, v in nest.items()}
        nvalues = next(iter(nest.values()))["values"] if nest else None
        plots.recall_vs_team(stack(t["recall"], ks[:1]), t["values"], ks, pdir / "team_size.png",
                             nested=nested or None, nested_values=nvalues)
        P["team_size"] = f"{PLOTS_DIR}/team_size.png"
    both = {name: {m: v for m, v in stack(g["recall"], ks[:1]).items() if m in ("single", "avg", "srf")}
            for name, g in (doc.get("conditions") or {}).items() if g["values"] == [False, True]}
    if both:
        plots.conditions_bars(both, ks, pdir / "conditions.png")
        P["conditions"] = f"{PLOTS_DIR}/conditions.png"
    gated = {m: r["fused_by_distance"] for m, r in ((doc.get("gated") or {}).get("methods") or {}).items()
             if r.get("fused_by_distance")}
    if gated:
        first = next(iter(gated.values()))
        plots.recall_vs_distance({m: tuple(a[:, None] for a in trio(v["rate"])) for m, v in gated.items()},
                                 first["values"], ks[:1], pdir / "gate_fusion_rate.png", ylabel="share fused",
                                 title="how often each gate fuses, sweep (95% intervals)")
        P["gate_fusion_rate"] = f"{PLOTS_DIR}/gate_fusion_rate.png"
    for role, qc in (doc.get("quality_curve") or {}).items():
        x = [np.nan if r["mean"] is None else r["mean"] for r in qc["single_recall"]]
        plots.gain_vs_quality({m: trio(v) for m, v in qc["gain"].items()}, x, qc["epochs"],
                              pdir / f"quality_curve_{role}.png", k=qc.get("k", ks[0]),
                              xlabel=f"single-agent recall@{qc.get('k', ks[0])} of the checkpoint",
                              title=f"{role}: gain of query-time fusion against descriptor quality (95% intervals)")
        P[f"quality_curve_{role}"] = f"{PLOTS_DIR}/quality_curve_{role}.png"
    c = doc.get("compression")
    if c and c.get("recall"):
        series = {}
        for m, byc in c["recall"].items():
            codes = list(byc)
            y, lo, hi = trio([byc[x] for x in codes])
            series[m] = (np.array([c["bytes"][x] for x in codes], float), y, lo, hi)
        s1 = doc["methods"]["single"][f"recall@{ks[0]}"]
        plots.recall_vs_bytes(series, pdir / "recall_vs_bytes.png", baseline=(s1["mean"], *s1["ci95"]), k=ks[0])
        P["recall_vs_bytes"] = f"{PLOTS_DIR}/recall_vs_bytes.png"
