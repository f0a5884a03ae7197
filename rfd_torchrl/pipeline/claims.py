"""The paper's headline claims as data, and the one evaluator that checks them against a run (Sec. 5).

A :class:`Claim` is an id, a statement, the paper's value and one or more :class:`Check`.
A check names a *quantity* (where its numbers live in :class:`~.schema.Results` and
which statistic of :mod:`rfd_torchrl.eval.stats` applies to them) and a rule:

* :data:`LEVEL`: a level against a threshold ("RFD recall >= 90% of self-coverage"):
  reproduced when the whole 95% interval lies on the claimed side, not reproduced when it
  lies wholly on the other, otherwise "consistent, not decided";
* :data:`INTERVAL`: the whole 95% interval on one side of the threshold. For a paired
  difference and threshold 0 this is "the paired interval excludes 0", the rule of every
  "A beats B" claim.

Quantities (all at the run's largest delay ``d_max``): :class:`StateMean`, :class:`RunShift`,
:class:`SuccessGap`, :class:`SuccessRatio`, :class:`GainGap` and :class:`LatencyGap`, each
defined, with the interval it uses, in :mod:`rfd_torchrl.pipeline.quantities`.

Verdict (:func:`evaluate_claims`): ``"not reproduced"`` when a measured comparison fails
(for an interval rule this can mean "not significant"; the note says so); otherwise
``"not measured"`` when a check has no comparison at all (a control not run, a method
not configured); otherwise ``"consistent, not decided"`` when a level's interval
straddles its threshold; otherwise ``"reproduced"``. A check with several comparisons
(one per rival present) passes only if each does: an intersection-union test, valid at
95% without a multiplicity correction. A run at another size than the default
(``size=smoke``) is no evidence either way: its measured claims read ``"not evidence at
this size"`` and the note keeps what the numbers say. The paper column quotes the
paper's number for the run's benchmark (:attr:`~.schema.Results.benchmark`) or nothing,
and the claims on Propose-Resolve name the ``K`` the run measured. Names are checked
when a claim is built, so a typo in a method, metric or run name raises instead of
reading as "not measured".
"""
from __future__ import annotations

import dataclasses  # noqa: F401  (doctest namespace)
import math
import operator
from dataclasses import dataclass
from typing import Mapping, Sequence

from rfd_torchrl.eval.stats import Interval  # noqa: F401  (doctest namespace)
from rfd_torchrl.pipeline.quantities import (  # noqa: F401  (re-exported: the claims' vocabulary)
    GainGap, LatencyGap, Measurement, Quantity, Runs, RunShift, StateMean, SuccessGap, SuccessRatio,
    _check_name, config_label, format_measurement,
)
from rfd_torchrl.pipeline.schema import BENCHMARKS, VARIANTS, Results

__all__ = [
    "LEVEL", "INTERVAL", "REPRODUCED", "NOT_REPRODUCED", "NOT_MEASURED", "CONSISTENT", "NOT_EVIDENCE", "VERDICTS",
    "Measurement", "StateMean", "RunShift", "SuccessGap", "SuccessRatio", "GainGap", "LatencyGap",
    "Check", "Claim", "ClaimResult", "CLAIMS", "evaluate_claims", "format_measurement", "config_label",
]

LEVEL, INTERVAL = "level", "interval"
REPRODUCED, NOT_REPRODUCED, NOT_MEASURED = "reproduced", "not reproduced", "not measured"
#: A level whose interval straddles its threshold; any measured claim of a run at a non-default size.
CONSISTENT, NOT_EVIDENCE = "consistent, not decided", "not evidence at this size"
VERDICTS = (REPRODUCED, CONSISTENT, NOT_REPRODUCED, NOT_MEASURED, NOT_EVIDENCE)
_OPS = {">": operator.gt, ">=": operator.ge, "<": operator.lt, "<=": operator.le}


# ----------------------------------------------------------------------------- claims
@dataclass(frozen=True)
class Check:
    """``quantity`` judged by ``rule`` (:data:`LEVEL` or :data:`INTERVAL`) against ``op threshold``.

    Example:
        >>> c = Check(StateMean("rtc", "recall"), LEVEL, "<=", 0.1)
        >>> c.describe()
        'level: 95% interval <= 10%'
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

    def outcome(self, m: Measurement) -> str:
        """One comparison's outcome: ``"pass"``, ``"fail"`` or (a level only) ``"undecided"``.

        The interval's near end (its low end for ``>``/``>=``) decides a pass; a level
        fails only when its far end is on the wrong side too, so an interval straddling
        the threshold is undecided. ``nan`` never passes.

        Example:
            >>> check = Check(StateMean("rfd", "relative_recall"), LEVEL, ">=", 0.9)
            >>> [check.outcome(Measurement("x", Interval(est, lo, hi), "%")) for est, lo, hi in
            ...  [(0.97, 0.93, 1.01), (1.107, 0.337, 1.877), (0.5, 0.4, 0.6)]]
            ['pass', 'undecided', 'fail']
        """
        ci, upward = m.interval, self.op in (">", ">=")
        near, far = (ci.low, ci.high) if upward else (ci.high, ci.low)
        if math.isnan(near) or math.isnan(far):
            return "fail"
        if _OPS[self.op](near, self.threshold):
            return "pass"
        return "undecided" if self.rule == LEVEL and _OPS[self.op](far, self.threshold) else "fail"

    def passes(self, m: Measurement) -> bool:
        """Whether one comparison satisfies the rule: its whole 95% interval on the claimed side."""
        return self.outcome(m) == "pass"

    def threshold_text(self) -> str:
        """The threshold with its unit (``"90%"``, ``"0"``, ``"0 ms"``)."""
        if isinstance(self.quantity, LatencyGap):
            return f"{self.threshold:g} ms"
        return "0" if self.threshold == 0 else f"{100 * self.threshold:g}%"

    def describe(self) -> str:
        """The rule in words: ``"95% interval > 0"``, for a level ``"level: 95% interval >= 90%"``."""
        text = f"95% interval {self.op} {self.threshold_text()}"
        return f"level: {text}" if self.rule == LEVEL else text


@dataclass(frozen=True)
class Claim:
    """A headline claim: ``id``, ``statement``, the ``paper``'s value per benchmark, its checks.

    ``statement`` has ``{d_max}`` and ``{K}`` (the run's Propose-Resolve ``K``) filled in;
    ``paper`` maps a benchmark of :data:`~.schema.BENCHMARKS` to the paper's number there
    (a benchmark it leaves out has none, and so has a run of no benchmark). ``control``
    names the control variant the claim needs (:attr:`~.schema.Results.control_commands`
    gives the command that runs it).

    Example:
        >>> c = Claim("x", "RTC recall at d = {d_max} is <= 10%", {"robomimic": "0.0%"},
        ...           (Check(StateMean("rtc", "recall"), LEVEL, "<=", 0.1),))
        >>> c.checks[0].op, c.paper_for("robomimic"), c.paper_for("libero"), c.paper_for(None)
        ('<=', '0.0%', '', '')
    """

    id: str
    statement: str
    paper: Mapping[str, str]
    checks: tuple[Check, ...]
    control: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "checks", tuple(self.checks))
        if not self.checks or not all(isinstance(c, Check) for c in self.checks):
            raise ValueError(f"claim {self.id!r} needs at least one Check, got {self.checks!r}")
        if not isinstance(self.paper, Mapping):
            raise TypeError(f"claim {self.id!r}: paper must map a benchmark of {BENCHMARKS} to the paper's number, "
                            f"got {self.paper!r}")
        for name in self.paper:
            _check_name(name, BENCHMARKS, "benchmark")
        if self.control is not None:
            _check_name(self.control, VARIANTS, "control variant")

    def paper_for(self, benchmark: str | None) -> str:
        """The paper's number for ``benchmark`` (empty when the paper gives none there)."""
        return self.paper.get(benchmark, "") if benchmark is not None else ""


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


_ROBOMIMIC, _LIBERO = "robomimic", "libero"
_BOTH = lambda text: {_ROBOMIMIC: text, _LIBERO: text}  # noqa: E731

#: The paper's headline claims (a)-(j) (Sec. 5.1, 5.2, App. E.4 and the two control predictions), with the
#: paper's number per benchmark (the RoboMimic alignment numbers are those of one ToolHang handoff, Sec. 5.1).
CLAIMS: tuple[Claim, ...] = (
    Claim("a_rfd_recall", "RFD recall relative to VLA self-coverage at d = {d_max} is >= 90%",
          {_ROBOMIMIC: "~100% (raw recall 86.1 vs self-coverage 85.6, one ToolHang handoff, d = 10)"},
          (Check(StateMean("rfd", "relative_recall"), LEVEL, ">=", 0.9),)),
    Claim("b_recall_order", "RFD relative recall above TT-RTC's and RTC's (paired over states)",
          {_ROBOMIMIC: "100% vs 16% and 0% (one ToolHang handoff)"},
          (Check(StateMean("rfd", "relative_recall", minus=("ttrtc", "rtc")), INTERVAL, ">", 0.0),)),
    Claim("c_rtc_collapse", "RTC: raw precision >= 90% and raw recall <= 10%",
          {_ROBOMIMIC: "99.9% / 0.0% (one ToolHang handoff)"},
          (Check(StateMean("rtc", "precision"), LEVEL, ">=", 0.9),
           Check(StateMean("rtc", "recall"), LEVEL, "<=", 0.1))),
    Claim("d_rfd_asymmetry", "RFD precision below VLA self-coverage (relative precision interval below 100%)",
          _BOTH("35-80% of self-coverage (RoboMimic and LIBERO)"),
          (Check(StateMean("rfd", "relative_precision"), INTERVAL, "<", 1.0),)),
    Claim("e_rfd_pr_vs_sync", "RFD+PR (K = {K}) keeps >= 80% of the synchronous VLA's success at d = {d_max}",
          {_ROBOMIMIC: "~80% (K = 32)", _LIBERO: "~100% (K = 32)"}, (Check(SuccessRatio("rfd"), LEVEL, ">=", 0.8),)),
    Claim("f_rfd_pr_best", "RFD+PR (K = {K}) above every other asynchronous method (K = 1 and K = {K}) at "
          "d = {d_max}, paired over episodes", {_ROBOMIMIC: "~30 points above (K = 32)"},
          (Check(SuccessGap("rfd"), INTERVAL, ">", 0.0),)),
    Claim("g_pr_gain", "PR (K = {K} vs K = 1) adds more to RFD than to RTC at d = {d_max}, paired over episodes",
          {_ROBOMIMIC: "+17.2 vs +3.0 points (K = 32)", _LIBERO: "RTC +13.1 points (K = 32; RFD's gain not given)"},
          (Check(GainGap("rfd", "rtc"), INTERVAL, ">", 0.0),)),
    Claim("h_markovian", "Markovian demonstrator: the RFD - TT-RTC relative-recall gap shrinks (Prop. 1, a prediction)",
          {}, (Check(RunShift(StateMean("rfd", "relative_recall", minus=("ttrtc",)), "default", "markovian"),
                     INTERVAL, ">", 0.0),), control="markovian"),
    Claim("i_no_events", "No events ((o-, P) determines o+): RFD relative precision rises toward 100% "
          "(Prop. 2, a prediction)", {},
          (Check(RunShift(StateMean("rfd", "relative_precision"), "no_events", "default"), INTERVAL, ">", 0.0),),
          control="no_events"),
    Claim("j_latency", "Resolution is cheaper than a K = 1 proposal (mean latency)",
          _BOTH("resolve 12.0 ms vs propose 27.0 ms (K = 32: 90.8 ms; SmolVLA on an RTX 4090)"),
          (Check(LatencyGap(1), LEVEL, "<", 0.0),)),
)


def _margin(check: Check, m: Measurement) -> float:
    ci = m.interval
    value = ci.estimate if check.rule == LEVEL else (ci.low if check.op in (">", ">=") else ci.high)
    return (value - check.threshold) * (1 if check.op in (">", ">=") else -1)


def _judge(claim: Claim, runs: Runs) -> ClaimResult:
    res = runs.get("this")
    texts, notes, missing, measurements = [], [], [], []
    failed = unmeasured = undecided = False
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
            outcome = check.outcome(m)
            if outcome == "undecided":
                undecided = True
                notes.append(f"{m.label}: interval straddles {check.threshold_text()}")
            elif outcome == "fail":
                failed = True
                agrees = check.rule == INTERVAL and _OPS[check.op](m.interval.estimate, check.threshold)
                notes.append(f"{m.label}: " + ("direction agrees, not significant" if agrees else "fails"))
    verdict = (NOT_REPRODUCED if failed else NOT_MEASURED if unmeasured else CONSISTENT if undecided
               else REPRODUCED)
    if missing:
        notes.append(f"{NOT_MEASURED}: " + ", ".join(missing))
    if verdict == NOT_MEASURED and claim.control is not None and claim.control not in runs.runs:
        command = res.control_commands.get(claim.control)
        if command:
            notes.append(f"run: {command}")
        elif not res.env:
            notes.append(f"task {res.task!r} has no {claim.control} control (it has no switches)")
        else:
            notes.append(f"run the {claim.control} control: the task's switches set to {VARIANTS[claim.control]}")
    if verdict != NOT_MEASURED and not res.evidence:
        notes.insert(0, f"size={res.size}: the numbers say {verdict!r}")
        verdict = NOT_EVIDENCE
    K = res.pr_K if res.pr_K is not None else "K"
    return ClaimResult(claim.id, claim.statement.format(d_max=res.d_max, K=K), claim.paper_for(res.benchmark),
                       "; ".join(texts) if texts else NOT_MEASURED, verdict, "; ".join(notes), tuple(measurements))


def evaluate_claims(results: Results, controls: Mapping[str, Results] | None = None,
                    claims: Sequence[Claim] = CLAIMS) -> list[ClaimResult]:
    """Each claim's verdict on ``results`` (and on the control runs ``controls`` by variant name).

    Example:
        >>> out = evaluate_claims(Results.empty())
        >>> out[0].id, out[0].verdict, out[0].note
        ('a_rfd_recall', 'not measured', 'level: 95% interval >= 90%; not measured: RFD alignment')
        >>> out[7].note.split("; ")[-1], out[7].paper
        ("run the markovian control: the task's switches set to {'non_markovian': False, 'events': True}", '')
        >>> libero = dataclasses.replace(Results.empty(size="smoke", benchmark="libero"), env={})
        >>> evaluate_claims(libero)[7].note.split("; ")[-1]
        "task 'embedded' has no markovian control (it has no switches)"
    """
    ids = [c.id for c in claims]
    if len(set(ids)) != len(ids):
        raise ValueError(f"claim ids must be unique, got {ids}")
    runs = Runs(results, dict(controls or {}))
    return [_judge(claim, runs) for claim in claims]
