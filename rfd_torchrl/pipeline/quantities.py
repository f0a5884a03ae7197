"""The measured quantities the paper's claims are judged on (:mod:`.claims`), each at a run's largest delay.

Each quantity names where its numbers live in :class:`~.schema.Results` and which
statistic of :mod:`rfd_torchrl.eval.stats` applies to them; ``measure(runs)`` returns the
comparisons made (:class:`Measurement`: a label, a 95% interval, a unit) and what was
missing for the others:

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

The success quantities take ``K=None`` for the run's own Propose-Resolve ``K``
(:attr:`~.schema.Results.pr_K`), so a claim names the ``K`` the run measured.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Mapping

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
    "RUNS", "Measurement", "Runs", "StateMean", "RunShift", "SuccessGap", "SuccessRatio", "GainGap", "LatencyGap",
    "Quantity", "format_measurement", "config_label",
]

#: Run names a quantity may refer to: the reported run, or a variant's run (itself or a control).
RUNS = ("this", *VARIANTS)
_METRIC_NAMES = {"precision": "raw precision", "recall": "raw recall", "self_coverage": "self-coverage",
                 "relative_precision": "relative precision", "relative_recall": "relative recall"}

def _check_name(value, options, what: str):
    if value not in options:
        raise ValueError(f"unknown {what} {value!r}; expected one of {tuple(options)}")


def config_label(method: str, K: int) -> str:
    """A closed-loop configuration's display name: ``"RFD+PR (K=32)"``, ``"RTC (K=1)"``, ``"VLA (sync)"``.

    ``K`` may be the placeholder ``"K"`` (a run without Propose-Resolve).

    Example:
        >>> config_label("rfd", 32), config_label("rtc", 1)
        ('RFD+PR (K=32)', 'RTC (K=1)')
    """
    if method == "sync":
        return method_label(method)
    pr = K != 1 and method in METHODS  # a baseline with K proposals selects by its own rule, not PR
    return f"{method_label(method)}+PR (K={K})" if pr else f"{method_label(method)} (K={K})"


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


class Runs:
    """The reported run under ``"this"`` and its variant's name, plus the control runs by variant."""

    def __init__(self, results: Results, controls: Mapping[str, Results]):
        if not isinstance(results, Results):
            raise TypeError(f"results must be a Results (see Results.from_dict), got {type(results).__name__}")
        for name, run in controls.items():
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

    def measure(self, runs: Runs) -> Measured:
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

    def measure(self, runs: Runs) -> Measured:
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


def _record(res: Results, method: str, K: int | None) -> ClosedLoopRecord | None:
    """``(method, K)`` at ``d_max`` (the synchronous reference at ``d = 0``); ``K=None``: the run's PR ``K``."""
    K = res.pr_K if K is None else K
    return res.record(method, 0 if method == "sync" else res.d_max, K) if isinstance(K, int) else None


def _k(res: Results, K: int | None) -> int | str:
    """``K`` itself, or for ``None`` the run's Propose-Resolve ``K`` (``"K"`` when it ran none)."""
    return K if K is not None else (res.pr_K if res.pr_K is not None else "K")


@dataclass(frozen=True)
class SuccessGap:
    """Paired difference of success rates at ``d_max``: ``(method, K)`` minus each rival configuration.

    ``K=None`` is the run's Propose-Resolve ``K`` (:attr:`~.schema.Results.pr_K`), also in
    ``rivals`` and ``rival_ks``. ``rivals`` lists ``(method, K)`` pairs; ``None`` means
    every other asynchronous method of the run with each ``K`` of ``rival_ks``. Interval: Newcombe's paired interval;
    detail: the exact McNemar p-value on the discordant episodes.

    Example:
        >>> SuccessGap("rfd", 32, rivals=(("rtc", 32),)).rivals
        (('rtc', 32),)
    """

    method: str
    K: int | None = None
    rivals: tuple[tuple[str, int | None], ...] | None = None
    rival_ks: tuple[int | None, ...] = (1, None)

    def __post_init__(self):
        _check_name(self.method, METHODS, "method")
        if self.rivals is not None:
            object.__setattr__(self, "rivals", tuple((m, None if k is None else int(k)) for m, k in self.rivals))
            for m, _ in self.rivals:
                _check_name(m, METHODS, "method")

    def measure(self, runs: Runs) -> Measured:
        """One paired comparison per rival present in the run (and the rivals missing)."""
        res = runs.get("this")
        K = _k(res, self.K)
        mine = _record(res, self.method, self.K)
        if mine is None:
            return [], [config_label(self.method, K)]
        rivals = None if self.rivals is None else tuple((m, _k(res, k)) for m, k in self.rivals)
        if rivals is None:
            ks = dict.fromkeys(_k(res, k) for k in self.rival_ks)
            rivals = tuple((m, k) for m in ordered_methods(res.closed_loop)  # the paper's rivals, no baseline
                           if m != self.method and m in METHODS for k in ks if _record(res, m, k) is not None)
            if not rivals:
                return [], ["other asynchronous methods"]
        out, missing = [], []
        for m, k in rivals:
            theirs = _record(res, m, k)
            if theirs is None:
                missing.append(config_label(m, k))
                continue
            c = compare_success(mine.episode_success, theirs.episode_success)
            out.append(Measurement(f"{config_label(self.method, K)} - {config_label(m, k)}", c.difference,
                                   "points", f"McNemar p = {c.mcnemar.p_value:.2g}, {c.mcnemar.only_a} vs "
                                             f"{c.mcnemar.only_b} discordant of {c.episodes} episodes"))
        return out, missing


@dataclass(frozen=True)
class SuccessRatio:
    """``p(method, K) / p(reference)`` on the same episodes (Bonett-Price paired interval; ``K=None``: the run's PR K).

    Example:
        >>> SuccessRatio("rfd", 32).reference
        ('sync', 1)
    """

    method: str
    K: int | None = None
    reference: tuple[str, int] = ("sync", 1)

    def __post_init__(self):
        _check_name(self.method, METHODS, "method")
        _check_name(self.reference[0], METHODS, "method")

    def measure(self, runs: Runs) -> Measured:
        """The paired ratio (and what is missing)."""
        res = runs.get("this")
        recs = {(m, _k(res, k)): _record(res, m, k) for m, k in ((self.method, self.K), self.reference)}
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
    with coefficients ``(1, -1, -1, 1)`` (paired bootstrap, fixed seed). ``K=None`` (default):
    the run's Propose-Resolve ``K``.

    Example:
        >>> GainGap("rfd", "rtc", K=32).K
        32
    """

    method: str
    rival: str
    K: int | None = None

    def __post_init__(self):
        _check_name(self.method, METHODS, "method")
        _check_name(self.rival, METHODS, "method")

    def measure(self, runs: Runs) -> Measured:
        """The difference of the two gains (and what is missing)."""
        res = runs.get("this")
        K = _k(res, self.K)
        keys = [(self.method, K), (self.method, 1), (self.rival, K), (self.rival, 1)]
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

    def measure(self, runs: Runs) -> Measured:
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
