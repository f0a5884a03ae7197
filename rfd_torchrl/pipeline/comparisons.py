"""The pre-registered closed-loop comparisons of a job, pooled over its delay grid (paper Sec. 5.2).

Five comparisons are written down before a grid run (the config's ``closed_loop.preregistered``
and docs/robomimic.md) and each is estimated once, pooled over the delays ``d > 0`` at which
every configuration it needs was run (:mod:`rfd_torchrl.eval.pooled`). Every closed-loop
stage of a job uses the same seed, so episode ``i`` has the same initial state and events at
every delay and for every method: episodes are the clusters (``clusters="episode"``: bootstrap
over whole episodes, sign-flip test over episodes). With ``K`` the run's proposals
(``config["closed_loop"]["K"]``) and ``p_m(d)`` a configuration's success at ``d``:

* ``rfd_pr_vs_best_single``: ``mean_d (p_{rfd,K}(d) - p_{b,1}(d))`` with ``b`` the asynchronous
  single-proposal competitor with the highest pooled success on those delays (chosen to
  favour the competitor);
* ``rfd_pr_vs_ttrtc_pr`` / ``rfd_pr_vs_naive_pr``: ``mean_d (p_{rfd,K}(d) - p_{m,K}(d))``;
* ``pr_gain_rfd_vs_rtc``: ``(RFD K - RFD 1) - (RTC K - RTC 1)``, coefficients ``(1, -1, -1, 1)``;
* ``rfd_pr_retention``: ``mean_d p_{rfd,K}(d) / p_sync`` (the paper reports about 0.80).

:func:`preregistered_comparisons` returns JSON-safe dicts (``comparisons.json``) and
:func:`comparisons_markdown` the report's table. Both read only ``results.closed_loop``
(``{method: {d: {K: record}}}``, a record with ``episode_success``) and ``results.config``.
"""
from __future__ import annotations

import math
from typing import Mapping, Sequence

from rfd_torchrl.eval.pooled import pooled_contrast, pooled_difference, pooled_retention

from rfd_torchrl.pipeline.methods import BASELINES, METHODS

__all__ = ["PREREGISTERED", "PAPER_RETENTION", "check_preregistered", "preregistered_comparisons",
           "comparisons_markdown", "success_table", "common_delays", "baseline_comparisons",
           "baselines_markdown"]

#: The pre-registered comparisons, in the report's order: name -> what is estimated.
PREREGISTERED = {
    "rfd_pr_vs_best_single": "RFD+PR (K proposals) minus the strongest single-proposal (K = 1) asynchronous "
                             "competitor, chosen on the same delays",
    "rfd_pr_vs_ttrtc_pr": "RFD+PR minus TT-RTC+PR (both K proposals)",
    "rfd_pr_vs_naive_pr": "RFD+PR minus naive+PR (both K proposals)",
    "pr_gain_rfd_vs_rtc": "PR's gain for RFD minus PR's gain for RTC: (RFD K - RFD 1) - (RTC K - RTC 1)",
    "rfd_pr_retention": "RFD+PR's success as a share of the synchronous VLA's, averaged over the delays",
}
#: The paper's RoboMimic retention of RFD+PR (K = 32) against the synchronous VLA.
PAPER_RETENTION = 0.80

_PAIRS = {"rfd_pr_vs_ttrtc_pr": "ttrtc", "rfd_pr_vs_naive_pr": "naive"}


def check_preregistered(names) -> list[str]:
    """``names`` as a list after checking each is a key of :data:`PREREGISTERED` (``ValueError`` naming a bad one).

    Example:
        >>> check_preregistered(["rfd_pr_retention"])
        ['rfd_pr_retention']
        >>> check_preregistered(["rfd_vs_all"])  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: unknown pre-registered comparison 'rfd_vs_all'; known: ['rfd_pr_vs_best_single', ...]
    """
    if isinstance(names, (str, bytes)) or not isinstance(names, Sequence):
        raise ValueError(f"the pre-registered comparisons must be a list of names, got {names!r}")
    for name in names:
        if name not in PREREGISTERED:
            raise ValueError(f"unknown pre-registered comparison {name!r}; known: {list(PREREGISTERED)}")
    return list(names)


# ----------------------------------------------------------------------------- reading the results
def _int(key) -> int:
    """A delay or ``K`` key as an int (``10``, ``"10"`` and ``"K32"`` alike)."""
    return int(str(key).lstrip("K")) if not isinstance(key, int) else key


def success_table(results) -> dict[tuple[str, int, int], list[int]]:
    """``{(method, d, K): [0/1 per episode]}`` of ``results.closed_loop`` (records or plain dicts).

    Example:
        >>> from types import SimpleNamespace
        >>> r = SimpleNamespace(closed_loop={"rfd": {"10": {"K32": {"episode_success": [True, False]}}}})
        >>> success_table(r)
        {('rfd', 10, 32): [1, 0]}
    """
    out = {}
    for method, per_d in (results.closed_loop or {}).items():
        for d, per_K in per_d.items():
            for K, rec in per_K.items():
                ep = rec["episode_success"] if isinstance(rec, Mapping) else rec.episode_success
                out[(method, _int(d), _int(K))] = [int(bool(v)) for v in ep]
    return out


def _run_K(results, table) -> int | None:
    K = ((results.config or {}).get("closed_loop") or {}).get("K")
    if K is not None:
        return int(K)
    return max((k for (_, _, k) in table if k > 1), default=None)


def _method_order(results, table) -> list[str]:
    """The run's asynchronous methods: ``config["methods"]["closed_loop"]`` order, then the others run (paper order).

    The baselines (:data:`~.methods.BASELINES`) are left out: the pre-registered comparisons name the
    paper's methods (the baselines have :func:`baseline_comparisons`)."""
    configured = list(((results.config or {}).get("methods") or {}).get("closed_loop") or [])
    run = {m for (m, _, _) in table} - set(configured) - set(BASELINES)
    present = [m for m in METHODS if m in run] + sorted(run - set(METHODS))
    return [m for m in configured + present if m not in ("sync", "vla")]


def common_delays(table, conditions) -> list[int]:
    """The delays ``d > 0`` at which every ``(method, K)`` of ``conditions`` was run, sorted (``table``: :func:`success_table`).

    Example:
        >>> common_delays({("rfd", 5, 32): [1], ("rfd", 10, 32): [0], ("rtc", 10, 1): [1]}, [("rfd", 32), ("rtc", 1)])
        [10]
    """
    sets = [{d for (m, d, k) in table if (m, k) == c and d > 0} for c in conditions]
    return sorted(set.intersection(*sets)) if sets else []


def _label(method: str, K: int) -> str:
    return f"{method} K={K}"


# ----------------------------------------------------------------------------- the comparisons
def _entry(name: str, conditions, delays, **fields) -> dict:
    return {"name": name, "description": PREREGISTERED[name], "delays": list(delays), "episodes": [],
            "conditions": list(conditions), "estimate": None, "low": None, "high": None, "level": None,
            "p_value": None, "test": None, "decided": "not measured", **fields}


def _decision(name: str, low: float, high: float) -> str:
    if name == "rfd_pr_retention":
        where = ("excludes" if not low <= PAPER_RETENTION <= high else "includes")
        return f"interval [{low:.2f}, {high:.2f}] {where} the paper's {PAPER_RETENTION:.2f}"
    return "above" if low > 0 else "below" if high < 0 else "not decided"


def _one(name: str, table, K: int | None, order: list[str], resamples: int, seed: int) -> dict:
    if K is None or K <= 1:
        return _entry(name, [], [], reason=f"no Propose-Resolve run (K = {K!r})")
    rfd = ("rfd", K)
    extra = {}
    if name == "rfd_pr_vs_best_single":
        rivals = [m for m in order if m != "rfd" and any(mm == m and k == 1 for (mm, _, k) in table)]
        if not rivals:
            return _entry(name, [_label(*rfd)], [], reason="no asynchronous single-proposal competitor was run")
        delays = common_delays(table, [rfd] + [(m, 1) for m in rivals])
        pooled = {m: sum(sum(table[(m, d, 1)]) / len(table[(m, d, 1)]) for d in delays) / len(delays)
                  for m in rivals} if delays else {}
        best = max(rivals, key=lambda m: pooled.get(m, -1.0))  # max keeps the first of ties (config order)
        conditions = [rfd, (best, 1)]
        extra = {"competitor": best, "competitor_choice": "the strongest: highest pooled K = 1 success over these "
                 "delays among the run's asynchronous competitors (the choice favours the competitor)",
                 "competitor_pooled_success": {m: float(v) for m, v in pooled.items()}}
    elif name in _PAIRS:
        conditions = [rfd, (_PAIRS[name], K)]
    elif name == "pr_gain_rfd_vs_rtc":
        conditions = [rfd, ("rfd", 1), ("rtc", K), ("rtc", 1)]
    else:
        conditions = [rfd, ("sync", 1)]
    labels = [_label(*c) for c in conditions]
    if name == "rfd_pr_retention":
        delays = common_delays(table, [rfd])
        missing = [] if ("sync", 0, 1) in table else ["sync K=1 at d = 0"]
    else:
        delays = common_delays(table, conditions)
        missing = [lab for c, lab in zip(conditions, labels) if not any((m, k) == c for (m, _, k) in table)]
    if missing or not delays:
        why = (f"not run: {', '.join(missing)}" if missing else
               f"no delay d > 0 at which all of {', '.join(labels)} were run")
        return _entry(name, labels, [], reason=why, **extra)
    grids = [{d: table[(m, d, k)] for d in delays} for (m, k) in (c for c in conditions if c[0] != "sync")]
    episodes = [len(table[(rfd[0], d, K)]) for d in delays]
    try:
        if name == "rfd_pr_retention":
            r = pooled_retention(grids[0], table[("sync", 0, 1)], resamples=resamples, seed=seed)
        elif name == "pr_gain_rfd_vs_rtc":
            r = pooled_contrast(grids, (1, -1, -1, 1), resamples=resamples, seed=seed)
        else:
            r = pooled_difference(grids[0], grids[1], clusters="episode", resamples=resamples, seed=seed)
    except ValueError as err:  # unequal episodes across configurations, a synchronous run that never succeeded
        return _entry(name, labels, [], reason=str(err), **extra)
    d = r.as_dict()
    out = _entry(name, labels, delays, episodes=episodes, estimate=d["estimate"], low=d["low"], high=d["high"],
                 level=d["level"], p_value=d["p_value"], test=d["test"], interval=d["interval_method"],
                 per_delay=d["per_stratum"], decided=_decision(name, d["low"], d["high"]), **extra)
    if name == "rfd_pr_retention":
        out["paper"] = PAPER_RETENTION
        out["sync_success"] = sum(table[("sync", 0, 1)]) / len(table[("sync", 0, 1)])
    else:
        out["discordant"] = d["discordant"]
    return out


def preregistered_comparisons(results, names=None, *, resamples: int = 10_000, seed: int = 0) -> list[dict]:
    """The pre-registered comparisons of one run, each pooled over the delays where its configurations were run.

    ``names`` default to ``results.config["closed_loop"]["preregistered"]``, or all of
    :data:`PREREGISTERED` when the config has no such key (an unknown name is a ``ValueError``).
    ``results`` is a :class:`~.schema.Results` or anything with ``closed_loop``
    (``{method: {d: {K: record}}}``) and ``config`` attributes. Each entry: ``name``,
    ``description``, ``delays`` (sorted; ``[]`` with a ``reason`` and no numbers when a
    configuration is missing), ``episodes`` per delay, ``conditions`` (``"rfd K=32"``),
    ``estimate``/``low``/``high``/``level`` (differences and contrasts as fractions, retention
    as a ratio), ``p_value`` (sign-flip over episodes; ``None`` for retention), ``test`` and
    ``decided``: ``"above"``/``"below"``/``"not decided"`` when the interval excludes 0 above,
    below or not; for retention, the interval and whether it excludes ``paper`` (0.80). The
    best-single comparison adds ``competitor`` and why it was chosen.

    Example (2 delays, 4 episodes each; RFD+PR wins 2 of 8 (delay, episode) pairs against naive+PR):
        >>> from types import SimpleNamespace
        >>> rec = lambda *ep: {"episode_success": list(ep)}
        >>> loop = {"sync": {0: {1: rec(1, 1, 1, 1)}},
        ...         "rfd": {5: {8: rec(1, 1, 0, 1)}, 10: {8: rec(1, 0, 0, 1)}},
        ...         "naive": {5: {1: rec(1, 0, 0, 0), 8: rec(1, 0, 0, 1)}, 10: {1: rec(0, 0, 0, 0), 8: rec(0, 0, 0, 1)}}}
        >>> res = SimpleNamespace(closed_loop=loop, config={"closed_loop": {"K": 8}})
        >>> e = preregistered_comparisons(res, ["rfd_pr_vs_naive_pr", "rfd_pr_retention", "pr_gain_rfd_vs_rtc"],
        ...                               resamples=200)
        >>> e[0]["delays"], e[0]["episodes"], e[0]["estimate"], e[0]["p_value"], e[0]["decided"]
        ([5, 10], [4, 4], 0.25, 0.5, 'not decided')
        >>> e[1]["estimate"], e[1]["paper"], e[2]["delays"], e[2]["reason"]
        (0.625, 0.8, [], 'not run: rfd K=1, rtc K=8, rtc K=1')
    """
    if names is None:
        names = ((results.config or {}).get("closed_loop") or {}).get("preregistered")
        names = list(PREREGISTERED) if names is None else names
    names = check_preregistered(names)
    table = success_table(results)
    K, order = _run_K(results, table), _method_order(results, table)
    return [_one(name, table, K, order, resamples, seed) for name in names]


# ----------------------------------------------------------------------------- markdown
def _points(v: float) -> str:
    return f"{100 * v:+.1f}"


def _cell(e: dict) -> str:
    if e["estimate"] is None:
        return "—"
    if e["name"] == "rfd_pr_retention":
        return f"{100 * e['estimate']:.1f}% [{100 * e['low']:.1f}, {100 * e['high']:.1f}]"
    return f"{_points(e['estimate'])} [{_points(e['low'])}, {_points(e['high'])}] points"


def _p(e: dict) -> str:
    p = e.get("p_value")
    return "—" if p is None or (isinstance(p, float) and math.isnan(p)) else f"{p:.2g}"


def _conditions(e: Mapping) -> str:
    c = list(e["conditions"])
    if e["name"] == "pr_gain_rfd_vs_rtc" and len(c) == 4:
        return f"({c[0]} - {c[1]}) - ({c[2]} - {c[3]})"
    if e["name"] == "rfd_pr_retention" and len(c) == 2:
        return f"{c[0]} / {c[1]} at d = 0"
    return " vs ".join(c)


def comparisons_markdown(entries: Sequence[Mapping], *, size_note: str = "") -> str:
    """The report's section "Pre-registered comparisons, pooled over the delay grid" for ``entries``.

    One row per entry of :func:`preregistered_comparisons`: comparison (with the conditions and,
    for the best single method, which one was chosen), delays, episodes per delay, estimate
    with its 95% interval (points for differences and contrasts, percent for retention), p and
    the decision; ``size_note`` is a sentence appended (e.g. that a reduced size is no evidence).

    Example:
        >>> e = {"name": "rfd_pr_vs_naive_pr", "conditions": ["rfd K=8", "naive K=8"], "delays": [5, 10],
        ...      "episodes": [4, 4], "estimate": 0.25, "low": 0.0, "high": 0.5, "level": 0.95, "p_value": 0.5,
        ...      "decided": "not decided"}
        >>> print(comparisons_markdown([e]).splitlines()[4])
        | rfd_pr_vs_naive_pr (rfd K=8 vs naive K=8) | 5, 10 | 4, 4 | +25.0 [+0.0, +50.0] points | 0.5 | not decided |
    """
    rows = []
    for e in entries:
        what = f"{e['name']} ({_conditions(e)})" if e.get("conditions") else e["name"]
        if e.get("competitor") and e.get("delays"):
            what += f"; competitor: {e['competitor']}, the strongest K = 1 method here"
        decided = e.get("decided", "not measured")
        if not e.get("delays"):
            decided = f"not measured: {e.get('reason', 'no delay with every configuration')}"
        rows.append([what, ", ".join(str(d) for d in e.get("delays") or []) or "—",
                     ", ".join(str(n) for n in e.get("episodes") or []) or "—", _cell(e), _p(e), decided])
    header = ["comparison", "delays", "episodes per delay", "estimate [95% CI]", "p", "decided"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    text = ("These comparisons were written down before the run (the config's `closed_loop.preregistered` and "
            "docs/robomimic.md) and each is estimated once, pooled over the delays d > 0 where all its "
            "configurations ran: the mean over delays of the per-delay difference (retention: success over the "
            "synchronous VLA's), a percentile bootstrap over whole episodes for the 95% interval (every stage "
            "shares the seeds, so an episode is one cluster across delays and methods) and a two-sided sign-flip "
            "test over episodes for p. 'above' / 'below': the interval excludes 0 on that side.")
    out = ["### Pre-registered comparisons, pooled over the delay grid", "", *lines, "", text]
    if size_note:
        out[-1] += " " + size_note
    return "\n".join(out + [""])


# ----------------------------------------------------------------------------- the baselines
def baseline_comparisons(results, *, resamples: int = 10_000, seed: int = 0) -> list[dict]:
    """Each baseline configuration (``docs/baselines.md``) against RFD+PR, paired and pooled over their common delays.

    One entry per ``(baseline, K)`` run (``bid``, ``bid_rfd``, ``a2c2``, ``a2c2_rfd``):
    ``mean_d (p_{rfd,K_PR}(d) - p_{baseline,K}(d))`` over the delays ``d > 0`` where both ran,
    bootstrap over whole episodes and a sign-flip test (:func:`~rfd_torchrl.eval.pooled.pooled_difference`),
    as the pre-registered comparisons; positive: RFD+PR ahead. These comparisons were not
    written down before the RoboMimic runs; they are reported as measured. Fields as
    :func:`preregistered_comparisons` (``name`` is ``"rfd_pr_vs_<baseline>"``).

    Example (one delay, 4 episodes: RFD+PR wins 2, loses none against BID with K = 8):
        >>> from types import SimpleNamespace
        >>> rec = lambda *ep: {"episode_success": list(ep)}
        >>> loop = {"rfd": {10: {8: rec(1, 1, 0, 1)}}, "bid": {10: {8: rec(1, 0, 0, 0)}}}
        >>> e = baseline_comparisons(SimpleNamespace(closed_loop=loop, config={"closed_loop": {"K": 8}}), resamples=200)
        >>> e[0]["name"], e[0]["conditions"], e[0]["estimate"], e[0]["decided"]
        ('rfd_pr_vs_bid', ['rfd K=8', 'bid K=8'], 0.5, 'not decided')
    """
    table = success_table(results)
    K = _run_K(results, table)
    runs = sorted({(m, k) for (m, _, k) in table if m in BASELINES}, key=lambda c: (list(BASELINES).index(c[0]), c[1]))
    out = []
    for m, k in runs:
        labels = [_label("rfd", K), _label(m, k)]
        base = {"name": f"rfd_pr_vs_{m}", "description": f"RFD+PR minus {m} (K = {k})", "conditions": labels,
                "delays": [], "episodes": [], "estimate": None, "low": None, "high": None, "level": None,
                "p_value": None, "test": None, "decided": "not measured"}
        delays = common_delays(table, [("rfd", K), (m, k)]) if K is not None and K > 1 else []
        if not delays:
            out.append({**base, "reason": f"no delay d > 0 at which both {labels[0]} and {labels[1]} were run"})
            continue
        try:
            r = pooled_difference({d: table[("rfd", d, K)] for d in delays}, {d: table[(m, d, k)] for d in delays},
                                  clusters="episode", resamples=resamples, seed=seed).as_dict()
        except ValueError as err:
            out.append({**base, "reason": str(err)})
            continue
        out.append({**base, "delays": delays, "episodes": [len(table[(m, d, k)]) for d in delays],
                    "estimate": r["estimate"], "low": r["low"], "high": r["high"], "level": r["level"],
                    "p_value": r["p_value"], "test": r["test"], "interval": r["interval_method"],
                    "per_delay": r["per_stratum"], "discordant": r["discordant"],
                    "decided": _decision(base["name"], r["low"], r["high"])})
    return out


def baselines_markdown(entries: Sequence[Mapping], *, size_note: str = "") -> str:
    """The report's section "Baselines against RFD+PR" for :func:`baseline_comparisons`'s entries ("" when none).

    Example:
        >>> e = {"name": "rfd_pr_vs_bid", "conditions": ["rfd K=8", "bid K=16"], "delays": [10], "episodes": [4],
        ...      "estimate": 0.25, "low": 0.0, "high": 0.5, "p_value": 0.5, "decided": "not decided"}
        >>> print(baselines_markdown([e]).splitlines()[4])
        | rfd K=8 vs bid K=16 | 10 | 4 | +25.0 [+0.0, +50.0] points | 0.5 | not decided |
    """
    if not entries:
        return ""
    rows = [[" vs ".join(e["conditions"]), ", ".join(str(d) for d in e.get("delays") or []) or "—",
             ", ".join(str(n) for n in e.get("episodes") or []) or "—", _cell(e), _p(e),
             e["decided"] if e.get("delays") else f"not measured: {e.get('reason', '')}"] for e in entries]
    header = ["comparison", "delays", "episodes per delay", "RFD+PR minus baseline [95% CI]", "p", "decided"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    text = ("The baselines of docs/baselines.md on the same episodes as RFD+PR (shared seeds): BID selects among "
            "its proposals at o- by backward coherence with the previous plan, A2C2 corrects every executed "
            "action with a head that sees that step's observation. Each difference is pooled over the delays where "
            "both ran, with a bootstrap over whole episodes and a sign-flip test, as above; these were added "
            "after the pre-registration and are reported as measured.")
    out = ["### Baselines against RFD+PR", "", *lines, "", text + (" " + size_note if size_note else "")]
    return "\n".join(out + [""])
