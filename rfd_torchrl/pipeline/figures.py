"""The report's four figures (paper Fig. 3, 4 and 5) from :class:`~.schema.Results` and :class:`~.schema.ReportArrays`.

* :func:`plot_success_vs_delay` (Fig. 5 top): success vs ``d`` per method, ``K = 1``
  dashed and Propose-Resolve solid, 95% Wilson intervals, the synchronous VLA as a band;
* :func:`plot_ablation` (Fig. 5 bottom): every proposer at ``d_max`` with ``K = 1`` and
  with Propose-Resolve;
* :func:`plot_precision_recall_hist` (Fig. 4 left): per-state raw precision and recall
  on demonstration states at ``d_max``, with the VLA's self-coverage;
* :func:`plot_handoff_pca` (Fig. 3): one handoff's executed segments projected on the
  two principal axes of the VLA samples and all proposals.

The plots keep the per-method Wilson intervals; comparisons between methods are the
claims' paired intervals (:mod:`.claims`). Each function returns the PNG's path, or
``None`` (writing nothing) when its data is absent; the file is written to a temporary
file next to it and renamed into place.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from rfd_torchrl.utils.io import _atomic  # temp file, fsync, usual permissions, rename
from rfd_torchrl.pipeline.methods import METHODS

from rfd_torchrl.pipeline.schema import ClosedLoopRecord, ReportArrays, Results, method_label, ordered_methods

__all__ = ["METHOD_COLORS", "FigureSpec", "FIGURES", "plot_success_vs_delay", "plot_ablation",
           "plot_precision_recall_hist", "plot_handoff_pca"]

#: One colour per method, shared by every plot (the paper's RTC / TT-RTC / RFD colours).
METHOD_COLORS = {"rtc": "#871C1C", "ttrtc": "#BB602E", "rfd": "#245FA5", "paint": "#2E8B57", "naive": "#8C8C8C",
                 "tss": "#7B3FA0", "vla": "#000000", "sync": "#000000"}


def _save(fig: Figure, path: Path) -> Path:
    FigureCanvasAgg(fig)
    return _atomic(path, lambda f: fig.savefig(f, format="png", dpi=110, bbox_inches="tight"))


def _wilson_err(records: list[ClosedLoopRecord]) -> np.ndarray:
    """``[2, n]`` error bars (points) of the records' Wilson intervals around their rates."""
    rate = np.array([r.success_rate for r in records])
    lo, hi = np.array([r.success_ci for r in records]).T
    return 100 * np.stack([rate - lo, hi - rate])


def _sync_band(ax, results: Results) -> None:
    sync = results.sync
    if sync is not None:
        ax.axhline(100 * sync.success_rate, color="black", lw=1.5, label="VLA (sync)")
        ax.axhspan(100 * sync.success_ci[0], 100 * sync.success_ci[1], color="black", alpha=0.1)


def _ks(results: Results) -> tuple[int, ...]:
    return (1,) if results.pr_K is None else (1, results.pr_K)


def plot_success_vs_delay(results: Results, arrays: ReportArrays | None, path: Path) -> Path | None:
    """Closed-loop success (%) vs delay per method and ``K`` with 95% Wilson intervals (Fig. 5 top).

    Every method's ``K = 1`` row (dashed) and Propose-Resolve row (solid, same colour) is drawn at
    every delay it was run: a PR row run at several delays (``closed_loop.pr_every_delay``) is a
    line, one run only at the ablation's delay a single point. Points are offset slightly in ``d``.

    Example:
        >>> import tempfile
        >>> print(plot_success_vs_delay(Results.empty(), None, Path(tempfile.mkdtemp()) / "s.png"))  # nothing run
        None
    """
    methods = [m for m in ordered_methods(results.closed_loop) if m in METHODS]  # the baselines: the tables
    if not methods:
        return None
    fig = Figure(figsize=(9, 4.5), layout="constrained")
    ax = fig.add_subplot()
    delays = list(results.delays)
    width = 0.08 * (max(delays) - min(delays) or 1)
    slots = len(methods) * len(_ks(results))  # K = 1 and PR of a method side by side, so their intervals show
    for i, m in enumerate(methods):
        for j, K in enumerate(_ks(results)):
            slot = i * len(_ks(results)) + j
            pts = [(d, results.record(m, d, K)) for d in delays]
            pts = [(d + (slot - slots / 2) * width / slots, r) for d, r in pts if r is not None]
            if not pts:
                continue
            recs = [r for _, r in pts]
            pr = K > 1
            ax.errorbar([x for x, _ in pts], [100 * r.success_rate for r in recs],
                        yerr=np.clip(_wilson_err(recs), 0, None), color=METHOD_COLORS.get(m, "#555555"),
                        ls="-" if pr else "--", marker="o" if pr else "s", ms=4, capsize=3, lw=1.6 if pr else 1.0,
                        label=f"{method_label(m)}+PR (K={K})" if pr else f"{method_label(m)} (K=1)")
    _sync_band(ax, results)
    ax.set(xlabel="inference delay d (control steps)", ylabel="success rate (%)", ylim=(0, 100), xticks=delays,
           title="Closed-loop success vs delay (95% Wilson CI)\nsolid: Propose-Resolve, dashed: K=1")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return _save(fig, path)


def plot_ablation(results: Results, arrays: ReportArrays | None, path: Path) -> Path | None:
    """Success (%) of every proposer at ``d_max`` with ``K = 1`` and with Propose-Resolve (Fig. 5 bottom).

    Example:
        >>> import tempfile
        >>> print(plot_ablation(Results.empty(), None, Path(tempfile.mkdtemp()) / "a.png"))  # nothing run
        None
    """
    d = results.d_max
    methods = [m for m in ordered_methods(results.closed_loop)
               if m in METHODS and any(results.record(m, d, K) for K in _ks(results))]
    if not methods:
        return None
    fig = Figure(figsize=(7, 4.2))
    ax = fig.add_subplot()
    styles = {1: (0.45, "//")}
    for i, m in enumerate(methods):
        for j, K in enumerate(_ks(results)):
            r = results.record(m, d, K)
            if r is None:
                continue
            alpha, hatch = styles.get(K, (1.0, ""))
            ax.bar(i + (j - 0.5) * 0.38, 100 * r.success_rate, 0.36, color=METHOD_COLORS.get(m, "#555555"),
                   alpha=alpha, hatch=hatch, edgecolor="white", yerr=np.clip(_wilson_err([r]), 0, None), capsize=3,
                   ecolor="black")
    _sync_band(ax, results)
    ax.bar([0], [0], color="grey", alpha=0.45, hatch="//", label="K=1")
    if results.pr_K is not None:
        ax.bar([0], [0], color="grey", label=f"K={results.pr_K} + PR")
    ax.set_xticks(range(len(methods)), [method_label(m) for m in methods])
    ax.set(ylabel="success rate (%)", ylim=(0, 100), title=f"Component ablation at d={d} (95% Wilson CI)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    return _save(fig, path)


def plot_precision_recall_hist(results: Results, arrays: ReportArrays | None, path: Path) -> Path | None:
    """Histograms of per-state raw precision and recall on demonstration states at ``d_max`` (Fig. 4 left).

    Example:
        >>> import tempfile
        >>> print(plot_precision_recall_hist(Results.empty(), None, Path(tempfile.mkdtemp()) / "h.png"))
        None
    """
    d = results.d_max
    per = {m: results.alignment_of("demo", d, m) for m in ordered_methods(results.alignment.get("demo", {}).get(d, {}))}
    if not per:
        return None
    fig = Figure(figsize=(10, 4))
    axes = fig.subplots(1, 2, sharey=True)
    bins = np.linspace(0, 1, 21)
    ref = np.array(next(iter(per.values())).self_coverage.per_state)  # one VLA bank pair per state, shared
    for ax, metric in zip(axes, ("precision", "recall")):
        for m, a in per.items():
            v = np.array(a.metric(metric).per_state)
            ax.hist(v, bins=bins, histtype="step", lw=1.8, color=METHOD_COLORS.get(m, "#555555"),
                    label=f"{method_label(m)} (n={v.size})")
        ax.hist(ref, bins=bins, color="black", alpha=0.18, label="VLA self-coverage")
        ax.set(xlabel=f"per-state {metric}", title=f"Raw {metric}, demo states, d={d}")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("number of states")
    axes[1].legend(fontsize=7, loc="upper center")
    return _save(fig, path)


def plot_handoff_pca(results: Results, arrays: ReportArrays | None, path: Path) -> Path | None:
    """One handoff's segments on the first two principal axes of all of them, one panel per method (Fig. 3).

    Example:
        >>> import tempfile
        >>> rng = np.random.default_rng(0)
        >>> arrays = ReportArrays({"vla": rng.normal(size=(16, 6)), "rfd": rng.normal(size=(16, 6))})
        >>> plot_handoff_pca(Results.empty(), arrays, Path(tempfile.mkdtemp()) / "pca.png").name
        'pca.png'
    """
    handoff = {} if arrays is None else arrays.handoff
    methods = ordered_methods(handoff)
    if "vla" not in handoff or not methods:
        return None
    sets = {k: handoff[k] for k in ("vla", *methods)}
    x = np.concatenate(list(sets.values()))
    mu = x.mean(0)
    _, sv, vt = np.linalg.svd(x - mu, full_matrices=False)
    var = sv**2 / max((sv**2).sum(), 1e-12)
    proj = {k: (v - mu) @ vt[:2].T for k, v in sets.items()}
    cols = len(methods) if len(methods) <= 4 else math.ceil(len(methods) / 2)
    rows = math.ceil(len(methods) / cols)
    fig = Figure(figsize=(3.6 * cols, 3.4 * rows), layout="constrained")
    axes = fig.subplots(rows, cols, sharex=True, sharey=True, squeeze=False).ravel()
    for ax, m in zip(axes, methods):
        ax.scatter(*proj["vla"].T, s=8, c="black", alpha=0.5, label=f"VLA at o+ (n={len(proj['vla'])})")
        ax.scatter(*proj[m].T, s=8, c=METHOD_COLORS.get(m, "#555555"), alpha=0.6,
                   label=f"{method_label(m)} at (o-,P) (n={len(proj[m])})")
        ax.set_title(method_label(m))
        ax.legend(fontsize=6, loc="best")
        ax.grid(alpha=0.3)
        ax.tick_params(labelbottom=True, labelleft=True)
        ax.set_xlabel(f"PC1 ({100 * var[0]:.0f}% var.)")
        ax.set_ylabel(f"PC2 ({100 * var[1] if var.size > 1 else 0:.0f}% var.)")
    for ax in axes[len(methods):]:
        ax.set_visible(False)
    title = "One handoff: executed segments, PCA fit on VLA samples and all proposals"
    fig.suptitle(title + (f"\n{arrays.handoff_note}" if arrays.handoff_note else ""), fontsize=9)
    return _save(fig, path)


class FigureSpec(NamedTuple):
    """A report figure: its file name, its title and the function ``draw(results, arrays, path)`` that draws it.

    Example:
        >>> [spec.filename for spec in FIGURES][:2]
        ['success_vs_delay.png', 'ablation.png']
    """

    filename: str
    title: str
    draw: Callable[[Results, ReportArrays | None, Path], Path | None]


#: The report's figures, in the report's order.
FIGURES = (
    FigureSpec("success_vs_delay.png", "Closed-loop success vs delay", plot_success_vs_delay),
    FigureSpec("ablation.png", "Component ablation", plot_ablation),
    FigureSpec("precision_recall_hist.png", "Per-state precision / recall", plot_precision_recall_hist),
    FigureSpec("handoff_pca.png", "One handoff in PCA", plot_handoff_pca),
)
