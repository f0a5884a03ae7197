"""The main job's report (paper Sec. 5, Fig. 3-5; method.md "Metrics" and "headline numbers").

:func:`write_report` turns the results of one run of the main recipe into ``report.md``
(markdown tables in the paper's layout) and four PNG plots; :func:`evaluate_claims`
checks the paper's headline claims against the run; :func:`example_results` builds a
synthetic, plausible instance of the inputs for tests and docs.

Verdict rule: a claim about a *level* (e.g. "RFD recall >= 90% of self-coverage") is
judged on the point estimate; a claim about an *ordering or difference* (e.g. "RFD above
TT-RTC") is "reproduced" only when the 95% interval excludes the opposite (interval
separation, or the difference's interval above zero). "not measured" when a needed
number is absent. Alignment intervals are across states; success intervals are Wilson.
"""
from __future__ import annotations

import math
import os
import tempfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from rfd_torchrl.utils.io import atomic_write_text

__all__ = ["write_report", "evaluate_claims", "example_results", "METHOD_COLORS", "METHOD_LABELS"]

#: One colour per method, shared by every plot (the paper's RTC / TT-RTC / RFD colours).
METHOD_COLORS = {"rtc": "#871C1C", "ttrtc": "#BB602E", "rfd": "#245FA5", "paint": "#2E8B57",
                 "naive": "#8C8C8C", "tss": "#7B3FA0", "vla": "#000000", "sync": "#000000"}
METHOD_LABELS = {"rtc": "RTC", "ttrtc": "TT-RTC", "rfd": "RFD", "paint": "PAINT", "naive": "Naive",
                 "tss": "TSS", "vla": "VLA", "sync": "VLA (sync)"}
_ORDER = ("naive", "rtc", "ttrtc", "paint", "tss", "rfd")
_STAGES_CMD = {"markovian": "python recipes/rfd_pr.py env.non_markovian=false",
               "no_events": "python recipes/rfd_pr.py env.events=false"}
NM = "not measured"


# ----------------------------------------------------------------------------- helpers
def _get(d: Any, *path, default=None):
    for p in path:
        if not isinstance(d, Mapping) or p not in d:
            return default
        d = d[p]
    return d


def _label(m: str) -> str:
    return METHOD_LABELS.get(m, m.upper())


def _color(m: str) -> str:
    return METHOD_COLORS.get(m, "#555555")


def _methods(keys) -> list[str]:
    keys = [k for k in keys if k not in ("sync", "vla")]
    return [m for m in _ORDER if m in keys] + sorted(k for k in keys if k not in _ORDER)


def _np(x) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=np.float64)


def _dmax(results: Mapping) -> str | None:
    delays = results.get("delays") or []
    return str(max(int(d) for d in delays)) if delays else None


def _pct(x: float, nd: int = 1) -> str:
    return f"{100 * x:.{nd}f}"


def _fmt_s(s: Mapping | None) -> str:
    """An alignment statistic ``S`` as ``mean ± half-width`` in %."""
    return "—" if s is None else f"{_pct(s['mean'])} ± {_pct(s['half_width'])}"


def _fmt_ci(s: Mapping | None) -> str:
    return NM if s is None else f"{_pct(s['mean'])}% [{_pct(s['low'])}, {_pct(s['high'])}]"


def _fmt_r(r: Mapping | None) -> str:
    """A closed-loop record ``R`` as ``rate [low, high]`` in %."""
    if r is None:
        return "—"
    lo, hi = r["success_ci"]
    return f"{_pct(r['success_rate'])} [{_pct(lo)}, {_pct(hi)}]"


def _align(results, split, d, method, metric):
    return _get(results, "alignment", split, d, method, metric)


def _cl(results, method, d, k):
    return _get(results, "closed_loop", method, d, k)


def _sync(results):
    sync = _get(results, "closed_loop", "sync") or {}
    return next((v.get("K1") for v in sync.values() if isinstance(v, Mapping) and "K1" in v), None)


def _self_cov(results, split, d):
    for m in _methods(_get(results, "alignment", split, d, default={})):
        s = _align(results, split, d, m, "self_coverage")
        if s is not None:
            return s
    return None


def _claim(cid, statement, paper, measured=NM, verdict=NM, note=""):
    return {"id": cid, "statement": statement, "paper": paper, "measured": measured, "verdict": verdict, "note": note}


def _yes(ok: bool) -> str:
    return "reproduced" if ok else "not reproduced"


def _diff_s(a: Mapping, b: Mapping) -> tuple[float, float]:
    """``a - b`` and a half-width combining both (independence; conservative for paired states)."""
    return a["mean"] - b["mean"], math.hypot(a["half_width"], b["half_width"])


# ----------------------------------------------------------------------------- claims
def evaluate_claims(results: Mapping, controls: Mapping[str, Mapping] | None = None) -> list[dict]:
    """The paper's headline claims (a)-(j) checked against one run.

    Each claim is a dict with ``id``, ``statement``, ``paper`` (the paper's value),
    ``measured`` (text with the 95% interval), ``verdict`` (``"reproduced"``,
    ``"not reproduced"`` or ``"not measured"``) and a short ``note``. Alignment claims use
    the demonstration split at the largest delay; closed-loop claims the largest delay.

    Example:
        >>> res, _ = example_results(0)
        >>> claims = evaluate_claims(res)
        >>> [c["id"] for c in claims][:3]
        ['a_rfd_recall', 'b_recall_order', 'c_rtc_collapse']
        >>> {c["id"]: c["verdict"] for c in claims}["h_markovian"]
        'not measured'
    """
    controls = controls or {}
    d = _dmax(results)
    sp = "demo"
    rr = lambda r, m: _align(r, sp, d, m, "relative_recall")  # noqa: E731
    rp = lambda r, m: _align(r, sp, d, m, "relative_precision")  # noqa: E731
    out = []

    # (a) RFD recall relative to self-coverage >= 0.9
    s = rr(results, "rfd")
    c = _claim("a_rfd_recall", f"RFD recall relative to VLA self-coverage at d={d} is >= 90%",
               "~100% (raw recall 86.1 vs self-coverage 85.6, ToolHang d=10)")
    if s is not None:
        c.update(measured=_fmt_ci(s), verdict=_yes(s["mean"] >= 0.9), note="point estimate vs 90%")
    out.append(c)

    # (b) RFD relative recall above TT-RTC and RTC
    c = _claim("b_recall_order", "RFD relative recall above TT-RTC's and RTC's (CI separation)", "100% vs 16% and 0%")
    others = {m: rr(results, m) for m in ("ttrtc", "rtc") if rr(results, m) is not None}
    if s is not None and others:
        worst = max(o["high"] for o in others.values())
        c.update(measured="; ".join([f"RFD {_fmt_ci(s)}"] + [f"{_label(m)} {_fmt_ci(o)}" for m, o in others.items()]),
                 verdict=_yes(s["low"] > worst),
                 note="missing: " + ", ".join(_label(m) for m in ("ttrtc", "rtc") if m not in others) if len(others) < 2 else "")
    out.append(c)

    # (c) RTC: high precision, near-zero recall
    p, r = _align(results, sp, d, "rtc", "precision"), _align(results, sp, d, "rtc", "recall")
    c = _claim("c_rtc_collapse", "RTC: raw precision >= 90% and raw recall <= 10%", "99.9% / 0.0%")
    if p is not None and r is not None:
        c.update(measured=f"precision {_fmt_ci(p)}; recall {_fmt_ci(r)}",
                 verdict=_yes(p["mean"] >= 0.9 and r["mean"] <= 0.1), note="point estimates vs thresholds")
    out.append(c)

    # (d) RFD precision below self-coverage
    s2 = rp(results, "rfd")
    c = _claim("d_rfd_asymmetry", "RFD precision below VLA self-coverage (relative precision CI below 100%)",
               "35-80% of self-coverage")
    if s2 is not None:
        inside = 0.35 <= s2["mean"] <= 0.8
        c.update(measured=f"relative precision {_fmt_ci(s2)}", verdict=_yes(s2["high"] < 1.0),
                 note=("inside" if inside else "outside") + " the paper's 35-80% range")
    out.append(c)

    # (e) RFD+PR keeps >= 80% of sync success
    rfd32, sync = _cl(results, "rfd", d, "K32"), _sync(results)
    c = _claim("e_rfd_pr_vs_sync", f"RFD+PR (K=32) keeps >= 80% of the synchronous VLA's success at d={d}",
               "~80% (RoboMimic), ~100% (LIBERO)")
    if rfd32 is not None and sync is not None and sync["success_rate"] > 0:
        ratio = rfd32["success_rate"] / sync["success_rate"]
        lo = rfd32["success_ci"][0] / sync["success_ci"][1]
        hi = rfd32["success_ci"][1] / sync["success_ci"][0] if sync["success_ci"][0] > 0 else float("inf")
        c.update(measured=f"{_pct(ratio)}% [{_pct(lo)}, {_pct(hi)}] (RFD+PR {_fmt_r(rfd32)} / sync {_fmt_r(sync)})",
                 verdict=_yes(ratio >= 0.8), note="point ratio vs 80%; CI from the two Wilson intervals")
    out.append(c)

    # (f) RFD+PR above every other async method, with PR and without
    c = _claim("f_rfd_pr_best", f"RFD+PR above every other asynchronous method (K=1 and K=32) at d={d}",
               "~30 points above (RoboMimic)")
    rivals = [(m, k, _cl(results, m, d, k)) for m in _methods(_get(results, "closed_loop", default={}))
              if m != "rfd" for k in ("K1", "K32") if _cl(results, m, d, k) is not None]
    if rfd32 is not None and rivals:
        m, k, best = max(rivals, key=lambda t: t[2]["success_rate"])
        gap = 100 * (rfd32["success_rate"] - best["success_rate"])
        sep = rfd32["success_ci"][0] > max(t[2]["success_ci"][1] for t in rivals)
        c.update(measured=f"gap {gap:+.1f} points to {_label(m)} {k} ({_fmt_r(best)}); RFD+PR {_fmt_r(rfd32)}",
                 verdict=_yes(sep), note="" if sep or gap <= 0 else "above, but the Wilson intervals overlap")
    out.append(c)

    # (g) PR adds more to RFD than to RTC
    c = _claim("g_pr_gain", f"PR (K=32 vs K=1) adds more to RFD than to RTC at d={d}",
               "+17.2 vs +3.0 points (RoboMimic); RTC +13.1 (LIBERO)")
    recs = {(m, k): _cl(results, m, d, k) for m in ("rfd", "rtc") for k in ("K1", "K32")}
    if all(v is not None for v in recs.values()):
        g = {m: recs[(m, "K32")]["success_rate"] - recs[(m, "K1")]["success_rate"] for m in ("rfd", "rtc")}
        var = sum(v["success_rate"] * (1 - v["success_rate"]) / max(v["episodes"], 1) for v in recs.values())
        delta, hw = g["rfd"] - g["rtc"], 1.96 * math.sqrt(var)
        c.update(measured=f"RFD {100 * g['rfd']:+.1f}, RTC {100 * g['rtc']:+.1f} points; difference "
                          f"{100 * delta:+.1f} [{100 * (delta - hw):+.1f}, {100 * (delta + hw):+.1f}]",
                 verdict=_yes(delta - hw > 0),
                 note="normal approx., episodes treated as independent" + ("" if delta - hw > 0 or delta <= 0
                                                                          else "; direction agrees, not significant"))
    out.append(c)

    # (h) Markovian demonstrator: TT-RTC rises toward RFD
    c = _claim("h_markovian", "Markovian demonstrator: the RFD - TT-RTC relative-recall gap shrinks (Prop. 1)",
               "prediction (no paper number)")
    mk = controls.get("markovian")
    vals = [rr(x, m) for x in (results, mk) for m in ("rfd", "ttrtc")] if mk is not None else [None]
    if all(v is not None for v in vals):
        (g0, h0), (g1, h1) = _diff_s(vals[0], vals[1]), _diff_s(vals[2], vals[3])
        delta, hw = g0 - g1, math.hypot(h0, h1)
        c.update(measured=f"gap default {_pct(g0)} ± {_pct(h0)} -> markovian {_pct(g1)} ± {_pct(h1)} points; "
                          f"shrink {_pct(delta)} ± {_pct(hw)}",
                 verdict=_yes(delta - hw > 0),
                 note=f"TT-RTC relative recall {_pct(vals[1]['mean'])}% -> {_pct(vals[3]['mean'])}%")
    else:
        c["note"] = f"run: {_STAGES_CMD['markovian']}"
    out.append(c)

    # (i) no events: RFD precision rises toward 1
    c = _claim("i_no_events", "No events ((o-,P) determines o+): RFD relative precision rises toward 100% (Prop. 2)",
               "prediction (no paper number)")
    ne = controls.get("no_events")
    a, b = rp(results, "rfd"), (rp(ne, "rfd") if ne is not None else None)
    if a is not None and b is not None:
        delta, hw = _diff_s(b, a)
        c.update(measured=f"{_fmt_ci(a)} -> {_fmt_ci(b)}; rise {_pct(delta)} ± {_pct(hw)}",
                 verdict=_yes(delta - hw > 0), note="default -> no_events")
    else:
        c["note"] = f"run: {_STAGES_CMD['no_events']}"
    out.append(c)

    # (j) resolution cheaper than a K=1 proposal
    lat = results.get("latency") or {}
    res, p1, p32 = lat.get("resolve"), _get(lat, "propose", "1"), _get(lat, "propose", "32")
    c = _claim("j_latency", "Resolution is cheaper than a K=1 proposal (mean latency)",
               "resolve 12.0 ms vs propose 27.0 ms (K=32: 90.8 ms)")
    if res is not None and p1 is not None:
        extra = f"; propose K=32 {p32['mean_ms']:.1f} ms" if p32 else ""
        c.update(measured=f"resolve {res['mean_ms']:.1f} ms (p99 {res['p99_ms']:.1f}) vs propose K=1 "
                          f"{p1['mean_ms']:.1f} ms (p99 {p1['p99_ms']:.1f}){extra}",
                 verdict=_yes(res["mean_ms"] < p1["mean_ms"]), note=f"device: {lat.get('device', '?')}")
    out.append(c)
    return out


# ----------------------------------------------------------------------------- plots
def _save_fig(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            fig.savefig(f, format="png", dpi=110, bbox_inches="tight")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def _sync_band(ax, sync):
    if sync is not None:
        lo, hi = sync["success_ci"]
        ax.axhline(100 * sync["success_rate"], color="black", lw=1.5, label="VLA (sync)")
        ax.axhspan(100 * lo, 100 * hi, color="black", alpha=0.1)


def _plot_success(results, path) -> Path | None:
    cl = results.get("closed_loop") or {}
    methods = _methods(cl)
    delays = sorted(int(x) for x in results.get("delays") or [])
    if not methods or not delays:
        return None
    fig = Figure(figsize=(9, 4.5), layout="constrained")
    ax = fig.add_subplot()
    width = 0.08 * (max(delays) - min(delays) or 1)
    for i, m in enumerate(methods):
        for k, ls in (("K32", "-"), ("K1", "--")):
            pts = [(dd, _cl(results, m, str(dd), k)) for dd in delays]
            pts = [(dd + (i - len(methods) / 2) * width / len(methods), r) for dd, r in pts if r is not None]
            if not pts:
                continue
            x = np.array([p[0] for p in pts])
            y = np.array([100 * p[1]["success_rate"] for p in pts])
            err = np.array([[y[j] - 100 * p[1]["success_ci"][0], 100 * p[1]["success_ci"][1] - y[j]] for j, p in enumerate(pts)]).T
            err = np.clip(err, 0.0, None)  # intervals from other sources may not contain the rate
            name = f"{_label(m)}+PR (K=32)" if k == "K32" else f"{_label(m)} (K=1)"
            ax.errorbar(x, y, yerr=err, color=_color(m), ls=ls, marker="o" if k == "K32" else "s",
                        ms=4, capsize=3, lw=1.6 if k == "K32" else 1.0, label=name)
    _sync_band(ax, _sync(results))
    ax.set(xlabel="delay d (control steps)", ylabel="success rate (%)", ylim=(0, 100), xticks=delays,
           title="Closed-loop success vs delay (95% Wilson CI)\nsolid: K=32 + Propose-Resolve, dashed: K=1")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _save_fig(fig, path)


def _plot_ablation(results, path) -> Path | None:
    d = _dmax(results)
    methods = [m for m in _methods(results.get("closed_loop") or {}) if any(_cl(results, m, d, k) for k in ("K1", "K32"))]
    if not methods:
        return None
    fig = Figure(figsize=(7, 4.2))
    ax = fig.add_subplot()
    for i, m in enumerate(methods):
        for j, (k, alpha, hatch) in enumerate((("K1", 0.45, "//"), ("K32", 1.0, ""))):
            r = _cl(results, m, d, k)
            if r is None:
                continue
            y, (lo, hi) = 100 * r["success_rate"], r["success_ci"]
            ax.bar(i + (j - 0.5) * 0.38, y, 0.36, color=_color(m), alpha=alpha, hatch=hatch, edgecolor="white",
                   yerr=[[max(y - 100 * lo, 0.0)], [max(100 * hi - y, 0.0)]], capsize=3, ecolor="black")
    _sync_band(ax, _sync(results))
    ax.bar([0], [0], color="grey", alpha=0.45, hatch="//", label="K=1")
    ax.bar([0], [0], color="grey", label="K=32 + PR")
    ax.set_xticks(range(len(methods)), [_label(m) for m in methods])
    ax.set(ylabel="success rate (%)", ylim=(0, 100), title=f"Component ablation at d={d} (95% Wilson CI)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    return _save_fig(fig, path)


def _plot_hist(results, arrays, path) -> Path | None:
    d = _dmax(results)
    per = _get(arrays, "alignment_per_state", "demo", d) or {}
    methods = _methods(per)
    if not methods:
        return None
    fig = Figure(figsize=(10, 4))
    axes = fig.subplots(1, 2, sharey=True)
    bins = np.linspace(0, 1, 21)
    ref = next((per[m]["self_coverage"] for m in methods if "self_coverage" in per[m]), None)
    for ax, metric in zip(axes, ("precision", "recall")):
        for m in methods:
            if metric in per[m]:
                v = _np(per[m][metric])
                ax.hist(v, bins=bins, histtype="step", lw=1.8, color=_color(m), label=f"{_label(m)} (n={v.size})")
        if ref is not None:
            ax.hist(_np(ref), bins=bins, color="black", alpha=0.18, label="VLA self-coverage")
        ax.set(xlabel=f"per-state {metric}", title=f"Raw {metric}, demo states, d={d}")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("number of states")
    axes[1].legend(fontsize=7, loc="upper center")
    return _save_fig(fig, path)


def _plot_pca(arrays, path) -> Path | None:
    pca = arrays.get("pca") or {}
    if "vla" not in pca:
        return None
    methods = _methods(pca)
    sets = {k: _np(v).reshape(len(_np(v)), -1) for k, v in pca.items() if k == "vla" or k in methods}
    x = np.concatenate(list(sets.values()))
    mu = x.mean(0)
    _, sv, vt = np.linalg.svd(x - mu, full_matrices=False)
    var = sv**2 / max((sv**2).sum(), 1e-12)
    proj = {k: (v - mu) @ vt[:2].T for k, v in sets.items()}
    n = max(len(methods), 1)
    cols = n if n <= 4 else math.ceil(n / 2)
    rows = math.ceil(n / cols)
    fig = Figure(figsize=(3.6 * cols, 3.4 * rows), layout="constrained")
    axes = fig.subplots(rows, cols, sharex=True, sharey=True, squeeze=False).ravel()
    for ax, m in zip(axes, methods):
        ax.scatter(*proj["vla"].T, s=8, c="black", alpha=0.5, label=f"VLA at o+ (n={len(proj['vla'])})")
        ax.scatter(*proj[m].T, s=8, c=_color(m), alpha=0.6, label=f"{_label(m)} at (o-,P) (n={len(proj[m])})")
        ax.set_title(_label(m))
        ax.legend(fontsize=6, loc="best")
        ax.grid(alpha=0.3)
    for ax in axes[len(methods):]:
        ax.set_visible(False)
    for ax in axes[:len(methods)]:
        ax.tick_params(labelbottom=True, labelleft=True)
        ax.set_xlabel(f"PC1 ({100 * var[0]:.0f}% var.)")
        ax.set_ylabel(f"PC2 ({100 * var[1] if var.size > 1 else 0:.0f}% var.)")
    fig.suptitle("One handoff: executed segments, PCA fit on VLA samples and all proposals")
    return _save_fig(fig, path)


# ----------------------------------------------------------------------------- markdown
def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


def _header(results) -> list[str]:
    env, ch, t = results.get("env") or {}, results.get("chunk") or {}, results.get("timings") or {}
    mem = results.get("peak_memory_mb")
    out = ["# Real-time execution report: RFD + Propose-Resolve", "",
           f"- variant: **{results.get('variant', '?')}** (non-Markovian demonstrator: {env.get('non_markovian', '?')}, "
           f"events: {env.get('events', '?')})",
           f"- seed: {results.get('seed', '?')}; chunk: H = {ch.get('H', '?')}, s = {ch.get('s', '?')}; "
           f"delays d = {results.get('delays', '?')} (largest: {_dmax(results)})",
           f"- total wall time (sum of the stages' times when they ran): {sum(float(v) for v in t.values()):.1f} s; "
           "peak memory: " + (f"{mem:.0f} MB" if mem is not None else NM), ""]
    if t:
        out += [_table(["stage", "seconds"], [[k, f"{float(v):.1f}"] for k, v in t.items()]), ""]
    return out


def _alignment_section(results) -> list[str]:
    out = ["## Distribution alignment (support precision / recall, %, mean ± 95% half-width across states)", ""]
    for split in ("demo", "rollout"):
        data = _get(results, "alignment", split)
        if not data:
            out += [f"### {split} states", "", f"{NM}.", ""]
            continue
        for d in sorted(data, key=int, reverse=True):
            sc = _fmt_s(_self_cov(results, split, d))
            rows = [[_label(m)] + [_fmt_s(_align(results, split, d, m, k)) for k in
                                   ("precision", "recall", "relative_precision", "relative_recall")] + [sc]
                    for m in _methods(data[d])]
            out += [f"### {split} states, d = {d}", "",
                    _table(["method", "raw precision", "raw recall", "relative precision", "relative recall",
                            "VLA self-coverage"], rows), ""]
    return out


def _closed_loop_section(results) -> list[str]:
    cl = results.get("closed_loop")
    out = ["## Closed-loop success (%, 95% Wilson interval)", ""]
    if not cl:
        return out + [f"{NM}.", ""]
    delays = [str(x) for x in sorted(int(x) for x in results.get("delays") or [])]
    sync = _sync(results)
    rows = [["VLA (sync, d = 0)", "—"] + [_fmt_r(sync)] * len(delays)]
    detail = []
    for m in _methods(cl):
        for k in ("K1", "K32"):
            if not any(_cl(results, m, d, k) for d in delays):
                continue
            rows.append([_label(m) + ("+PR" if k == "K32" else ""), k[1:]] + [_fmt_r(_cl(results, m, d, k)) for d in delays])
            for d in delays:
                r = _cl(results, m, d, k)
                if r is None:
                    continue
                ev, h = _get(r, "event_counts", "handoff/window/event"), r.get("handoffs")
                frac = f"{_pct(ev / h)}" if ev is not None and h else NM
                detail.append([_label(m), k[1:], d, r.get("episodes", "?"), h if h is not None else "?", frac,
                               f"{r.get('seam_mean', float('nan')):.3f}", f"{r.get('seam_max', float('nan')):.3f}",
                               _pct(r.get("seam_violation_rate", float("nan"))), f"{r.get('mean_return', float('nan')):.2f}"])
    out += [_table(["method", "K"] + [f"d = {d}" for d in delays], rows), "",
            "Per configuration: handoffs with an event between o- and o+ (`handoff/window/event` / handoffs), "
            "seam statistics (the jump at the switch) and mean return.", "",
            _table(["method", "K", "d", "episodes", "handoffs", "event in window (%)", "seam mean", "seam max",
                    "seam violations (%)", "mean return"], detail), ""]
    return out


def _ablation_section(results) -> list[str]:
    d = _dmax(results)
    rows = []
    for m in _methods(results.get("closed_loop") or {}):
        r1, r32 = _cl(results, m, d, "K1"), _cl(results, m, d, "K32")
        if r1 is None and r32 is None:
            continue
        gain = f"{100 * (r32['success_rate'] - r1['success_rate']):+.1f}" if r1 and r32 else "—"
        rows.append([_label(m), _fmt_r(r1), _fmt_r(r32), gain])
    body = _table(["method", "K = 1", "K = 32 + PR", "PR gain (points)"], rows) if rows else f"{NM}."
    return [f"## Component ablation at d = {d}", "", body, ""]


def _latency_section(results) -> list[str]:
    lat = results.get("latency")
    out = ["## Compute latency of Propose-Resolve (ms)", ""]
    if not lat or not lat.get("propose"):
        return out + [f"{NM}.", ""]
    res = lat.get("resolve")
    rows = []
    for k in sorted(lat["propose"], key=int):
        p = lat["propose"][k]
        use_res = res is not None and int(k) > 1
        r_txt = f"{res['mean_ms']:.1f} / {res['p99_ms']:.1f}" if use_res else ("— (nothing to resolve)" if res else NM)
        rows.append([k, f"{p['mean_ms']:.1f} / {p['p99_ms']:.1f}", r_txt,
                     f"{p['mean_ms'] + (res['mean_ms'] if use_res else 0.0):.1f}"])
    return out + [f"Device: {lat.get('device', '?')}. Mean / p99 after warm-up.", "",
                  _table(["K", "propose mean / p99", "resolve mean / p99", "total mean"], rows), ""]


def _controls_section(results, controls) -> list[str]:
    d = _dmax(results)
    out = ["## Control experiments", "",
           "- **Markovian demonstrator** (`env.non_markovian=false`). Proposition 1: when the demonstrator is "
           "Markovian, the demonstrated continuation and the VLA at o+ agree, so TT-RTC's target equals the "
           "VLA's and TT-RTC's relative recall should rise toward RFD's. A residual gap is learning efficiency "
           "from single demonstrated samples, isolated by TSS vs RFD.",
           "- **No events** (`env.events=false`). o+ is determined by (o-, P), so Proposition 2 says RFD matches "
           "the VLA at o+: RFD's relative precision should rise toward 100% (self-coverage).", ""]
    variants = [(results.get("variant", "this run") + " (this run)", results)]
    for name in ("markovian", "no_events"):
        if name in controls:
            variants.append((name, controls[name]))
    rows = []
    for name, r in variants:
        cells = [_fmt_s(_align(r, "demo", d, m, k)) for m in ("rfd", "ttrtc", "tss")
                 for k in ("relative_precision", "relative_recall")]
        rows.append([name] + cells)
    out += [f"Relative precision / recall (%, demo states, d = {d}):", "",
            _table(["variant", "RFD rel. precision", "RFD rel. recall", "TT-RTC rel. precision",
                    "TT-RTC rel. recall", "TSS rel. precision", "TSS rel. recall"], rows), ""]
    for name in ("markovian", "no_events"):
        if name not in controls:
            out.append(f"- {name}: {NM}; run `{_STAGES_CMD[name]}` and pass its results as `controls['{name}']`.")
    return out + [""]


def write_report(results: Mapping, arrays: Mapping, out_dir: str | os.PathLike, *,
                 controls: Mapping[str, Mapping] | None = None) -> Path:
    """Writes ``out_dir/report.md`` and the PNG plots for one run of the main recipe.

    Sections: header (variant, switches, seed, geometry, per-stage times, memory), paper
    claims vs this run (:func:`evaluate_claims`), distribution alignment, closed-loop
    success, component ablation, latency, control experiments, how to read. Plots:
    ``success_vs_delay.png`` (Fig. 5 top), ``ablation.png`` (Fig. 5 bottom),
    ``precision_recall_hist.png`` (Fig. 4 left), ``handoff_pca.png`` (Fig. 3); a plot
    whose data is missing is skipped and the report says so. Every file is written to a
    temporary file in ``out_dir`` and renamed into place; ``report.md`` is written last.

    Example:
        >>> import tempfile
        >>> res, arr = example_results(0)
        >>> p = write_report(res, arr, tempfile.mkdtemp())
        >>> p.name, (p.parent / "ablation.png").exists()
        ('report.md', True)
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    controls = dict(controls or {})
    arrays = arrays or {}
    plots = {"success_vs_delay.png": ("Closed-loop success vs delay", lambda p: _plot_success(results, p)),
             "ablation.png": ("Component ablation", lambda p: _plot_ablation(results, p)),
             "precision_recall_hist.png": ("Per-state precision / recall", lambda p: _plot_hist(results, arrays, p)),
             "handoff_pca.png": ("One handoff in PCA", lambda p: _plot_pca(arrays, p))}
    made = {name: (title, fn(out / name)) for name, (title, fn) in plots.items()}
    for name, (_, path) in made.items():
        if path is None:
            (out / name).unlink(missing_ok=True)  # no stale plot from an earlier run next to this report

    claims = evaluate_claims(results, controls)
    n_rep = sum(c["verdict"] == "reproduced" for c in claims)
    n_meas = sum(c["verdict"] != NM for c in claims)
    lines = _header(results)
    lines += ["## Paper claims vs this run", "", f"{n_rep} of {n_meas} measured claims reproduced "
              f"({len(claims) - n_meas} not measured).", "",
              _table(["id", "claim", "paper", "measured (95% CI)", "verdict", "note"],
                     [[c["id"], c["statement"], c["paper"], c["measured"], f"**{c['verdict']}**", c["note"]]
                      for c in claims]), ""]
    lines += _alignment_section(results) + _closed_loop_section(results) + _ablation_section(results)
    lines += _latency_section(results) + _controls_section(results, controls)
    lines += ["## How to read this report", "",
              "Precision is the fraction of a method's proposals inside the VLA's support at o+; recall the "
              "fraction of fresh VLA samples inside the proposals' support; self-coverage is the recall of a "
              "second VLA bank, the ceiling finite banks allow (~85% in the paper). Relative values divide by "
              "the state's self-coverage, so 100% means 'as good as the VLA itself' (they can exceed 100%). "
              "Success intervals are 95% Wilson intervals over episodes with shared initial states. A level "
              "claim is judged on its point estimate, an ordering or difference claim only when its 95% "
              "interval excludes the opposite, so 'not reproduced' can mean 'not significant'; see the note "
              "column.", ""]
    for name, (title, path) in made.items():
        lines += [f"![{title}]({name})", ""] if path is not None else [f"- {title} (`{name}`): {NM} (no data).", ""]
    return atomic_write_text(out / "report.md", "\n".join(lines))


from .report_example import example_results  # noqa: E402  (re-exported)
