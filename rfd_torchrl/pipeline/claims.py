"""The paper's headline claims as data, and the one evaluator that checks them against a run (Sec. 5).

A :class:`Claim` is an id, a statement, the paper's value and one or more :class:`Check`.
A check names a *quantity* (where its numbers live in :class:`~.schema.Results` and
which statistic of :mod:`rfd_torchrl.eval.stats` applies to them) and a rule:

* :data:`LEVEL`: the point estimate against a threshold ("RFD recall >= 90% of
  self-coverage");
* :data:`INTERVAL`: the whole 95% interval on one side of the threshold. For a paired
  difference and threshold 0 this is "the paired interval excludes 0", the rule of every
  "A beats B" claim.

Quantities (all at the run's largest delay ``d_max``):

* :class:`StateMean`: an alignment metric's mean across states (the stage's own
  interval), or with ``minus`` its paired per-state difference to each rival
  (:func:`~rfd_torchrl.eval.stats.paired_mean_difference`);
* :class:`RunShift`: a :class:`StateMean` in one variant's run minus the same in another
  (independent runs: :func:`~rfd_torchrl.eval.stats.independent_difference`);
* :class:`SuccessGap`: paired difference of success rates to each rival configuration
  (Newcombe interval and exact McNemar test, :func:`~rfd_torchrl.eval.stats.compare_success`);
* :class:`SuccessRatio`: paired ratio of success rates
  (:func:`~rfd_torchrl.eval.stats.bonett_price_ratio_interval`);
* :class:`GainGap`: Propose-Resolve's gain for one method minus another's, paired over
  episodes (:func:`~rfd_torchrl.eval.stats.success_contrast`);
* :class:`LatencyGap`: mean resolution latency minus a proposal's (point values).

Verdict (:func:`evaluate_claims`): ``"not reproduced"`` when a measured comparison fails
(for an interval rule this can mean "not significant"; the note says so); otherwise
``"not measured"`` when a check has no comparison at all (a control not run, a method
not configured); otherwise ``"reproduced"``. A check with several comparisons (one per
rival present) passes only if each does: an intersection-union test, valid at 95%
without a multiplicity correction. Names are checked when a claim is built, so a typo in
a method, metric or run name raises instead of reading as "not measured".
"""
from __future__ import annotations

import dataclasses
import math
import operator
from dataclasses import dataclass
from typing import Mapping, Sequence

from rfd_torchrl.eval.stats import (
    Interval,
    bonett_price_ratio_interval,
    compare_success,
    independent_difference,
    paired_mean_difference,
    success_contrast,
)
from rfd_torchrl.metrics.support import SUPPORT_METRICS

from rfd_torchrl.pipeline.methods import METHODS
from rfd_torchrl.pipeline.schema import SPLITS, VARIANTS, ClosedLoopRecord, Results, method_label, ordered_methods

__all__ = [
    "LEVEL", "INTERVAL", "REPRODUCED", "NOT_REPRODUCED", "NOT_MEASURED",
    "Measurement", "StateMean", "RunShift", "SuccessGap", "SuccessRatio", "GainGap", "LatencyGap",
    "Check", "Claim", "ClaimResult", "CLAIMS", "evaluate_claims", "format_measurement", "config_label",
]

LEVEL, INTERVAL = "level", "interval"
REPRODUCED, NOT_REPRODUCED, NOT_MEASURED = "reproduced", "not reproduced", "not measured"
#: Run names a quantity may refer to: the reported run, or a variant's run (itself or a control).
RUNS = ("this", *VARIANTS)
_OPS = {">": operator.gt, ">=": operator.ge, "<": operator.lt, "<=": operator.le}
_METRIC_NAMES = {"precision": "raw precision", "recall": "raw recall", "self_coverage": "self-coverage",
                 "relative_precision": "relative precision", "relative_recall": "relative recall"}


def _check_name(value, options, what: str):
    if value not in options:
        raise ValueError(f"unknown {what} {value!r}; expected one of {tuple(options)}")


def config_label(method: str, K: int) -> str:
    """A closed-loop configuration's display name: ``"RFD+PR (K=32)"``, ``"RTC (K=1)"``, ``"VLA (sync)"``.

    Example:
        >>> config_label("rfd", 32), config_label("rtc", 1)
        ('RFD+PR (K=32)', 'RTC (K=1)')
    """
    if method == "sync":
        return method_label(method)
    return f"{method_label(method)}+PR (K={K})" if K > 1 else f"{method_label(method)} (K={K})"


# ----------------------------------------------------------------------------- measurements
@dataclass(frozen=True)
class Measurement:
    """One measured comparison: a label, its :class:`~rfd_torchrl.eval.stats.Interval`, a unit and details.

    ``unit`` is ``"%"`` (a level, shown x100), ``"points"`` (a difference, x100, signed)
    or ``"ms"``.

    Example:
        >>> Measurement("RFD relative recall", Interval(0.97, 0.93, 1.01), "%").interval.above(0.9)
        True
    """

    label: str
    interval: Interval
    unit: str
    detail: str = ""

    def __post_init__(self):
        _check_name(self.unit, ("%", "points", "ms"), "unit")


def _value_text(m: Measurement) -> str:
    ci, scale = m.interval, (1.0 if m.unit == "ms" else 100.0)
    sign = "+" if m.unit in ("points", "ms") else ""
    num = lambda v: f"{scale * v:{sign}.1f}"  # noqa: E731
    text = num(ci.estimate) + ("%" if m.unit == "%" else "")
    if ci.method != "point":
        text += f" [{num(ci.low)}, {num(ci.high)}]"
    return text + (f" {m.unit}" if m.unit != "%" else "")


def format_measurement(m: Measurement) -> str:
    """``label value [low, high] unit (detail)`` with the unit's scale (point values without brackets).

    Example:
        >>> format_measurement(Measurement("RFD - RTC", Interval(0.2, 0.1, 0.3), "points", "paired"))
        'RFD - RTC +20.0 [+10.0, +30.0] points (paired)'
    """
    return f"{m.label} {_value_text(m)}" + (f" ({m.detail})" if m.detail else "")


class _Runs:
    """The reported run under ``"this"`` and its variant's name, plus the control runs by variant."""

    def __init__(self, results: Results, controls: Mapping[str, Results]):
        if not isinstance(results, Results):
            raise TypeError(f"results must be a Results (see Results.from_dict), got {type(results).__name__}")
        for name, run in controls.items():
            _check_name(name, VARIANTS, "control variant")
            if not isinstance(run, Results):
                raise TypeError(f"controls[{name!r}] must be a Results, got {type(run).__name__}")
        self.runs = {**controls, results.variant: results, "this": results}

    def get(self, name: str) -> Results | None:
        return self.runs.get(name)


Measured = tuple[list[Measurement], list[str]]  # the comparisons made, and what was missing for the others


@dataclass(frozen=True)
class StateMean:
    """``method``'s alignment ``metric`` across states at ``d_max``; with ``minus``, its paired difference to each.

    Without rivals the interval is the alignment stage's own (``mean ± z std / sqrt(N)``);
    with rivals it is :func:`~rfd_torchrl.eval.stats.paired_mean_difference` of the
    per-state values (every method of a stage is scored on the same states).

    Example:
        >>> StateMean("rfd", "relative_recall", minus=("ttrtc",)).minus
        ('ttrtc',)
        >>> StateMean("rfd", "relative_recal")
        Traceback (most recent call last):
        ...
        ValueError: unknown alignment metric 'relative_recal'; expected one of ('precision', 'recall', 'self_coverage', 'relative_precision', 'relative_recall')
    """

    method: str
    metric: str
    minus: tuple[str, ...] = ()
    split: str = "demo"
    run: str = "this"

    def __post_init__(self):
        _check_name(self.method, METHODS, "method")
        _check_name(self.metric, SUPPORT_METRICS, "alignment metric")
        _check_name(self.split, SPLITS, "split")
        _check_name(self.run, RUNS, "run")
        object.__setattr__(self, "minus", tuple(self.minus))
        for rival in self.minus:
            _check_name(rival, METHODS, "method")

    def measure(self, runs: _Runs) -> Measured:
        """The comparisons of this quantity in ``runs`` (and what is missing)."""
        res = runs.get(self.run)
        if res is None:
            return [], [f"the {self.run} run"]
        mine = res.alignment_of(self.split, res.d_max, self.method)
        if mine is None:
            return [], [f"{method_label(self.method)} alignment"]
        stat, name = mine.metric(self.metric), _METRIC_NAMES[self.metric]
        if not self.minus:
            ci = Interval(stat.mean, stat.low, stat.high, method="normal")
            return [Measurement(f"{method_label(self.method)} {name}", ci, "%", f"{stat.num_states} states")], []
        out, missing = [], []
        for rival in self.minus:
            theirs = res.alignment_of(self.split, res.d_max, rival)
            if theirs is None:
                missing.append(f"{method_label(rival)} alignment")
                continue
            ci = paired_mean_difference(stat.per_state, theirs.metric(self.metric).per_state)
            out.append(Measurement(f"{method_label(self.method)} - {method_label(rival)} {name}", ci, "points",
                                   f"paired over {stat.num_states} states"))
        return out, missing


@dataclass(frozen=True)
class RunShift:
    """``quantity`` in run ``first`` minus the same in run ``second`` (independent runs: intervals add in quadrature).

    Example:
        >>> RunShift(StateMean("rfd", "relative_precision"), first="no_events", second="default").second
        'default'
    """

    quantity: StateMean
    first: str
    second: str

    def __post_init__(self):
        if not isinstance(self.quantity, StateMean) or len(self.quantity.minus) > 1:
            raise ValueError(f"RunShift needs a StateMean with at most one rival, got {self.quantity!r}")
        _check_name(self.first, RUNS, "run")
        _check_name(self.second, RUNS, "run")

    def measure(self, runs: _Runs) -> Measured:
        """The shift between the two runs (and what is missing)."""
        parts, missing = [], []
        for run in (self.first, self.second):
            got, lacks = dataclasses.replace(self.quantity, run=run).measure(runs)
            parts += got
            missing += [f"{m} ({run})" if not m.startswith("the ") else m for m in lacks]
        if len(parts) != 2:
            return [], missing
        a, b = parts
        detail = f"{self.first} {_value_text(a)}; {self.second} {_value_text(b)}"
        return [Measurement(f"{a.label}: {self.first} - {self.second}", independent_difference(a.interval, b.interval),
                            "points", detail)], []


def _record(res: Results, method: str, K: int) -> ClosedLoopRecord | None:
    """``(method, K)`` at ``d_max`` (the synchronous reference at ``d = 0``)."""
    return res.record(method, 0 if method == "sync" else res.d_max, K)


@dataclass(frozen=True)
class SuccessGap:
    """Paired difference of success rates at ``d_max``: ``(method, K)`` minus each rival configuration.

    ``rivals`` lists ``(method, K)`` pairs; ``None`` means every other asynchronous method
    of the run with each ``K`` of ``rival_ks``. Interval: Newcombe's paired interval;
    detail: the exact McNemar p-value on the discordant episodes.

    Example:
        >>> SuccessGap("rfd", 32, rivals=(("rtc", 32),)).rivals
        (('rtc', 32),)
    """

    method: str
    K: int
    rivals: tuple[tuple[str, int], ...] | None = None
    rival_ks: tuple[int, ...] = (1, 32)

    def __post_init__(self):
        _check_name(self.method, METHODS, "method")
        if self.rivals is not None:
            object.__setattr__(self, "rivals", tuple((m, int(k)) for m, k in self.rivals))
            for m, _ in self.rivals:
                _check_name(m, METHODS, "method")

    def measure(self, runs: _Runs) -> Measured:
        """One paired comparison per rival present in the run (and the rivals missing)."""
        res = runs.get("this")
        mine = _record(res, self.method, self.K)
        if mine is None:
            return [], [config_label(self.method, self.K)]
        rivals = self.rivals
        if rivals is None:
            rivals = tuple((m, k) for m in ordered_methods(res.closed_loop) if m != self.method for k in self.rival_ks
                           if _record(res, m, k) is not None)
            if not rivals:
                return [], ["other asynchronous methods"]
        out, missing = [], []
        for m, k in rivals:
            theirs = _record(res, m, k)
            if theirs is None:
                missing.append(config_label(m, k))
                continue
            c = compare_success(mine.episode_success, theirs.episode_success)
            out.append(Measurement(f"{config_label(self.method, self.K)} - {config_label(m, k)}", c.difference,
                                   "points", f"McNemar p = {c.mcnemar.p_value:.2g}, {c.mcnemar.only_a} vs "
                                             f"{c.mcnemar.only_b} discordant of {c.episodes} episodes"))
        return out, missing


@dataclass(frozen=True)
class SuccessRatio:
    """``p(method, K) / p(reference)`` on the same episodes (Bonett-Price paired interval).

    Example:
        >>> SuccessRatio("rfd", 32).reference
        ('sync', 1)
    """

    method: str
    K: int
    reference: tuple[str, int] = ("sync", 1)

    def __post_init__(self):
        _check_name(self.method, METHODS, "method")
        _check_name(self.reference[0], METHODS, "method")

    def measure(self, runs: _Runs) -> Measured:
        """The paired ratio (and what is missing)."""
        res = runs.get("this")
        recs = {(m, k): _record(res, m, k) for m, k in ((self.method, self.K), self.reference)}
        missing = [config_label(m, k) for (m, k), r in recs.items() if r is None]
        if missing:
            return [], missing
        a, b = recs.values()
        ci = bonett_price_ratio_interval(a.episode_success, b.episode_success)
        names = [config_label(m, k) for m, k in recs]
        return [Measurement(f"{names[0]} / {names[1]}", ci, "%",
                            f"{100 * a.success_rate:.1f}% / {100 * b.success_rate:.1f}%, paired")], []


@dataclass(frozen=True)
class GainGap:
    """Propose-Resolve's gain ``p(K) - p(1)`` for ``method`` minus that for ``rival``, paired over episodes.

    Interval: :func:`~rfd_torchrl.eval.stats.success_contrast` of the four configurations
    with coefficients ``(1, -1, -1, 1)`` (paired bootstrap, fixed seed).

    Example:
        >>> GainGap("rfd", "rtc").K
        32
    """

    method: str
    rival: str
    K: int = 32

    def __post_init__(self):
        _check_name(self.method, METHODS, "method")
        _check_name(self.rival, METHODS, "method")

    def measure(self, runs: _Runs) -> Measured:
        """The difference of the two gains (and what is missing)."""
        res = runs.get("this")
        keys = [(self.method, self.K), (self.method, 1), (self.rival, self.K), (self.rival, 1)]
        recs = [_record(res, m, k) for m, k in keys]
        missing = [config_label(m, k) for (m, k), r in zip(keys, recs) if r is None]
        if missing:
            return [], missing
        ci = success_contrast([r.episode_success for r in recs], [1, -1, -1, 1])
        gains = [recs[0].success_rate - recs[1].success_rate, recs[2].success_rate - recs[3].success_rate]
        detail = (f"gains {method_label(self.method)} {100 * gains[0]:+.1f}, {method_label(self.rival)} "
                  f"{100 * gains[1]:+.1f} points; paired bootstrap over {recs[0].episodes} episodes")
        return [Measurement(f"PR gain {method_label(self.method)} - {method_label(self.rival)}", ci, "points",
                            detail)], []


@dataclass(frozen=True)
class LatencyGap:
    """Mean resolution latency minus the mean latency of a ``K``-proposal, in ms (point values).

    Example:
        >>> LatencyGap().K
        1
    """

    K: int = 1

    def measure(self, runs: _Runs) -> Measured:
        """The latency difference (and what is missing)."""
        lat = runs.get("this").latency
        if lat is None or self.K not in lat.propose:
            return [], ["the latency stage" if lat is None else f"propose K={self.K} latency"]
        p, r = lat.propose[self.K], lat.resolve
        gap = r.mean_ms - p.mean_ms
        big = max(lat.propose)
        detail = (f"resolve {r.mean_ms:.1f} ms (p99 {r.p99_ms:.1f}) vs propose K={self.K} {p.mean_ms:.1f} ms "
                  f"(p99 {p.p99_ms:.1f})" + (f"; propose K={big} {lat.propose[big].mean_ms:.1f} ms" if big != self.K
                                             else "") + f"; {lat.device}")
        return [Measurement(f"resolve - propose K={self.K}", Interval(gap, gap, gap, method="point"), "ms",
                            detail)], []


Quantity = StateMean | RunShift | SuccessGap | SuccessRatio | GainGap | LatencyGap


# ----------------------------------------------------------------------------- claims
@dataclass(frozen=True)
class Check:
    """``quantity`` judged by ``rule`` (:data:`LEVEL` or :data:`INTERVAL`) against ``op threshold``.

    Example:
        >>> c = Check(StateMean("rtc", "recall"), LEVEL, "<=", 0.1)
        >>> c.describe()
        'point estimate <= 10%'
    """

    quantity: Quantity
    rule: str
    op: str
    threshold: float

    def __post_init__(self):
        _check_name(self.rule, (LEVEL, INTERVAL), "rule")
        _check_name(self.op, tuple(_OPS), "comparison")
        if not hasattr(self.quantity, "measure"):
            raise TypeError(f"quantity must be one of the quantities of this module, got {self.quantity!r}")

    def passes(self, m: Measurement) -> bool:
        """Whether one comparison satisfies the rule (``nan`` never does)."""
        ci = m.interval
        value = ci.estimate if self.rule == LEVEL else (ci.low if self.op in (">", ">=") else ci.high)
        return not math.isnan(value) and _OPS[self.op](value, self.threshold)

    def describe(self) -> str:
        """The rule in words, e.g. ``"95% interval > 0"``."""
        unit = "ms" if isinstance(self.quantity, LatencyGap) else "%"
        th = f"{self.threshold:g} ms" if unit == "ms" else f"{100 * self.threshold:g}%"
        if self.threshold == 0 and unit == "%":
            th = "0"
        return f"{'point estimate' if self.rule == LEVEL else '95% interval'} {self.op} {th}"


@dataclass(frozen=True)
class Claim:
    """A headline claim: ``id``, ``statement`` (``{d_max}`` is filled in), the ``paper``'s value, its checks.

    ``hint`` says how to measure it when it is not (e.g. the control run's command).

    Example:
        >>> c = Claim("x", "RTC recall at d = {d_max} is <= 10%", "0.0%",
        ...           (Check(StateMean("rtc", "recall"), LEVEL, "<=", 0.1),))
        >>> c.checks[0].op
        '<='
    """

    id: str
    statement: str
    paper: str
    checks: tuple[Check, ...]
    hint: str = ""

    def __post_init__(self):
        object.__setattr__(self, "checks", tuple(self.checks))
        if not self.checks or not all(isinstance(c, Check) for c in self.checks):
            raise ValueError(f"claim {self.id!r} needs at least one Check, got {self.checks!r}")


@dataclass(frozen=True)
class ClaimResult:
    """A claim's verdict on one run: the measured text (95% intervals), the verdict and a note.

    ``note`` lists the rule of each check, the comparisons that failed and what was not
    measured; ``measurements`` are the comparisons behind ``measured``.

    Example:
        >>> r = evaluate_claims(Results.empty())[-1]
        >>> r.id, r.verdict, r.measurements
        ('j_latency', 'not measured', ())
    """

    id: str
    statement: str
    paper: str
    measured: str
    verdict: str
    note: str
    measurements: tuple[Measurement, ...] = ()


_MARKOVIAN = "python recipes/rfd_pr.py env.non_markovian=false"
_NO_EVENTS = "python recipes/rfd_pr.py env.events=false"

#: The paper's headline claims (a)-(j) (Sec. 5.1, 5.2, App. D.4 and the two control predictions).
CLAIMS: tuple[Claim, ...] = (
    Claim("a_rfd_recall", "RFD recall relative to VLA self-coverage at d = {d_max} is >= 90%",
          "~100% (raw recall 86.1 vs self-coverage 85.6, ToolHang d = 10)",
          (Check(StateMean("rfd", "relative_recall"), LEVEL, ">=", 0.9),)),
    Claim("b_recall_order", "RFD relative recall above TT-RTC's and RTC's (paired over states)", "100% vs 16% and 0%",
          (Check(StateMean("rfd", "relative_recall", minus=("ttrtc", "rtc")), INTERVAL, ">", 0.0),)),
    Claim("c_rtc_collapse", "RTC: raw precision >= 90% and raw recall <= 10%", "99.9% / 0.0%",
          (Check(StateMean("rtc", "precision"), LEVEL, ">=", 0.9),
           Check(StateMean("rtc", "recall"), LEVEL, "<=", 0.1))),
    Claim("d_rfd_asymmetry", "RFD precision below VLA self-coverage (relative precision interval below 100%)",
          "35-80% of self-coverage", (Check(StateMean("rfd", "relative_precision"), INTERVAL, "<", 1.0),)),
    Claim("e_rfd_pr_vs_sync", "RFD+PR (K = 32) keeps >= 80% of the synchronous VLA's success at d = {d_max}",
          "~80% (RoboMimic), ~100% (LIBERO)", (Check(SuccessRatio("rfd", 32), LEVEL, ">=", 0.8),)),
    Claim("f_rfd_pr_best", "RFD+PR (K = 32) above every other asynchronous method (K = 1 and K = 32) at d = {d_max}, "
          "paired over episodes", "~30 points above (RoboMimic)", (Check(SuccessGap("rfd", 32), INTERVAL, ">", 0.0),)),
    Claim("g_pr_gain", "PR (K = 32 vs K = 1) adds more to RFD than to RTC at d = {d_max}, paired over episodes",
          "+17.2 vs +3.0 points (RoboMimic); RTC +13.1 (LIBERO)", (Check(GainGap("rfd", "rtc"), INTERVAL, ">", 0.0),)),
    Claim("h_markovian", "Markovian demonstrator: the RFD - TT-RTC relative-recall gap shrinks (Prop. 1)",
          "prediction (no paper number)",
          (Check(RunShift(StateMean("rfd", "relative_recall", minus=("ttrtc",)), "default", "markovian"),
                 INTERVAL, ">", 0.0),), hint=f"run: {_MARKOVIAN}"),
    Claim("i_no_events", "No events ((o-, P) determines o+): RFD relative precision rises toward 100% (Prop. 2)",
          "prediction (no paper number)",
          (Check(RunShift(StateMean("rfd", "relative_precision"), "no_events", "default"), INTERVAL, ">", 0.0),),
          hint=f"run: {_NO_EVENTS}"),
    Claim("j_latency", "Resolution is cheaper than a K = 1 proposal (mean latency)",
          "resolve 12.0 ms vs propose 27.0 ms (K = 32: 90.8 ms)", (Check(LatencyGap(1), LEVEL, "<", 0.0),)),
)


def _margin(check: Check, m: Measurement) -> float:
    ci = m.interval
    value = ci.estimate if check.rule == LEVEL else (ci.low if check.op in (">", ">=") else ci.high)
    return (value - check.threshold) * (1 if check.op in (">", ">=") else -1)


def _judge(claim: Claim, runs: _Runs) -> ClaimResult:
    texts, notes, missing, measurements = [], [], [], []
    failed = unmeasured = False
    for check in claim.checks:
        got, lacks = check.quantity.measure(runs)
        missing += lacks
        notes.append(check.describe())
        unmeasured |= not got
        measurements += got
        if len(got) > 3:  # many rivals: show the closest one
            weakest = min(got, key=lambda m: _margin(check, m))
            texts.append(f"closest of {len(got)}: {format_measurement(weakest)}")
        else:
            texts += [format_measurement(m) for m in got]
        for m in got:
            if not check.passes(m):
                failed = True
                agrees = check.rule == INTERVAL and _OPS[check.op](m.interval.estimate, check.threshold)
                notes.append(f"{m.label}: " + ("direction agrees, not significant" if agrees else "fails"))
    verdict = NOT_REPRODUCED if failed else NOT_MEASURED if unmeasured else REPRODUCED
    if missing:
        notes.append(f"{NOT_MEASURED}: " + ", ".join(missing))
    if verdict == NOT_MEASURED and claim.hint:
        notes.append(claim.hint)
    return ClaimResult(claim.id, claim.statement.format(d_max=runs.get("this").d_max), claim.paper,
                       "; ".join(texts) if texts else NOT_MEASURED, verdict, "; ".join(notes), tuple(measurements))


def evaluate_claims(results: Results, controls: Mapping[str, Results] | None = None,
                    claims: Sequence[Claim] = CLAIMS) -> list[ClaimResult]:
    """Each claim's verdict on ``results`` (and on the control runs ``controls`` by variant name).

    Example:
        >>> out = evaluate_claims(Results.empty())
        >>> out[0].id, out[0].verdict, out[0].note
        ('a_rfd_recall', 'not measured', 'point estimate >= 90%; not measured: RFD alignment')
    """
    ids = [c.id for c in claims]
    if len(set(ids)) != len(ids):
        raise ValueError(f"claim ids must be unique, got {ids}")
    runs = _Runs(results, dict(controls or {}))
    return [_judge(claim, runs) for claim in claims]
