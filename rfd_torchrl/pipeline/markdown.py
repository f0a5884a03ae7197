"""The report's text: markdown tables in the paper's layout (Sec. 5) rendered from :class:`~.schema.Results`.

:func:`render_markdown` lays out the title (a run at a non-default size says so), the
header (task, variant and the task's switches, size, the command that reruns it, seed,
geometry, stage times, memory, the task's own settings), the claims table
(:mod:`.claims`), distribution alignment, closed-loop success with the pre-registered
comparisons pooled over the delay grid (:mod:`.comparisons`), the component ablation,
latency, the control experiments, how to read the report and the figures. Numbers are
printed as given (x100 for rates, one decimal); the only statistics applied here are the
paired PR-gain interval of the ablation table, from
:func:`rfd_torchrl.eval.stats.compare_success`, and the pooled comparisons when the caller
passes none. "not measured" marks what the run did
not do (a section without data, a control not run).
"""
from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

from rfd_torchrl.eval.stats import compare_success

from rfd_torchrl.pipeline.claims import (
    CONSISTENT, NOT_EVIDENCE, NOT_MEASURED, REPRODUCED, ClaimResult, format_measurement,
)
from rfd_torchrl.pipeline.comparisons import (
    baseline_comparisons,
    baselines_markdown,
    comparisons_markdown,
    preregistered_comparisons,
)
from rfd_torchrl.pipeline.methods import METHODS
from rfd_torchrl.pipeline.schema import SPLITS, ClosedLoopRecord, Results, StateSummary, method_label, ordered_methods

__all__ = ["render_markdown", "table", "format_state", "format_record", "title", "flat_settings"]

_WINDOW_EVENT = "handoff/window/event"
_BENCHMARK_NAMES = {"robomimic": "RoboMimic", "libero": "LIBERO"}


def table(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    """A markdown table.

    Example:
        >>> print(table(["a", "b"], [[1, 2]]))
        | a | b |
        |---|---|
        | 1 | 2 |
    """
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in r) + " |" for r in rows])


def format_state(s: StateSummary | None) -> str:
    """An alignment statistic as ``mean ± half-width`` in % (``—`` when absent).

    Example:
        >>> format_state(StateSummary(0.4321, 0.0123, 0.4198, 0.4444, [0.4, 0.4642]))
        '43.2 ± 1.2'
    """
    return "—" if s is None else f"{100 * s.mean:.1f} ± {100 * s.half_width:.1f}"


def format_record(r: ClosedLoopRecord | None) -> str:
    """A closed-loop success rate as ``rate [Wilson low, high]`` in % (``—`` when absent).

    Example:
        >>> r = ClosedLoopRecord(episodes=4, delay="10", success_rate=0.5, success_ci=(0.15, 0.85), mean_return=0.5,
        ...     mean_length=100.0, seam_mean=0.05, seam_max=0.3, seam_violation_rate=0.0, event_counts={},
        ...     unfinished=0, handoffs=40, episode_success=[1, 0, 1, 0])
        >>> format_record(r)
        '50.0 [15.0, 85.0]'
    """
    if r is None:
        return "—"
    lo, hi = r.success_ci
    return f"{100 * r.success_rate:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def title(res: Results) -> str:
    """The report's title: the task, and for a run at a non-default size that its numbers are not evidence.

    Example:
        >>> title(Results.empty(size="smoke"))
        '# Real-time execution report: RFD + Propose-Resolve on embedded, size=smoke (not evidence for the paper)'
    """
    text = f"# Real-time execution report: RFD + Propose-Resolve on {res.task}"
    return text if res.evidence else f"{text}, size={res.size} (not evidence for the paper)"


def flat_settings(settings, prefix: str = "") -> list[tuple[str, object]]:
    """Nested settings as ``(dotted.key, value)`` pairs, in order.

    Example:
        >>> flat_settings({"suites": ["libero_goal"], "dataset": {"repo_id": "x", "root": None}})
        [('suites', ['libero_goal']), ('dataset.repo_id', 'x'), ('dataset.root', None)]
    """
    out = []
    for k, v in settings.items():
        if isinstance(v, Mapping) and v:
            out += flat_settings(v, f"{prefix}{k}.")
        else:
            out.append((f"{prefix}{k}", v))
    return out


def _switches(res: Results) -> str:
    if not res.env:
        return "no switches"
    return "switches " + ", ".join(f"{k} = {v}" for k, v in res.env.items())


def _header(res: Results) -> list[str]:
    demo = res.demonstrations
    total = sum(res.timings.values())
    size = (f"- size: **{res.size}**" if res.evidence else
            f"- size: **{res.size}**: reduced sizes that check the pipeline end to end; its numbers are no evidence "
            f"for or against the paper's claims (rerun without `size=` for that)")
    out = [title(res), "",
           f"- task: **{res.task}**; variant: **{res.variant}** ({_switches(res)})", size]
    if res.recipe:
        rerun = res.recipe + ("" if res.evidence else f" size={res.size}")
        out.append(f"- command: `{rerun}` (with the run's other overrides, if any)")
    out += [f"- seed: {res.seed}; chunk: H = {res.chunk.H}, s = {res.chunk.s}; delays d = {list(res.delays)} "
            f"(d_max = {res.d_max})",
            f"- demonstrations: {demo.episodes} episodes, {demo.steps} steps (mean length {demo.mean_length:.1f}; "
            f"demonstrator success {100 * demo.demonstrator_success_rate:.1f}%)",
            f"- stage time (sum of the stages' times when they ran; with `workers` > 1 they overlap): {total:.1f} s; "
            f"elapsed in this process: {res.wall_seconds:.1f} s; peak memory: {res.peak_memory_mb:.0f} MB"]
    if res.versions:
        out.append("- versions: " + ", ".join(f"{k} {v}" for k, v in res.versions.items()
                                              if v is not None and k not in ("platform",)))
    out.append("")
    if res.settings:
        out += ["<details><summary>the task's settings</summary>", "",
                table(["setting", "value"], [[f"`{k}`", f"`{v}`"] for k, v in flat_settings(res.settings)]), "",
                "</details>", ""]
    if res.timings:
        out += [table(["stage", "seconds"], [[k, f"{v:.1f}"] for k, v in res.timings.items()]), ""]
    return out


def _claims(res: Results, claims: Sequence[ClaimResult]) -> list[str]:
    n_meas = sum(c.verdict != NOT_MEASURED for c in claims)
    if res.evidence:
        n_rep, n_open = (sum(c.verdict == v for c in claims) for v in (REPRODUCED, CONSISTENT))
        summary = (f"{n_rep} of {n_meas} measured claims reproduced, {n_open} consistent but not decided "
                   f"({len(claims) - n_meas} not measured).")
    else:
        summary = (f"size={res.size}: {n_meas} claims measured, none judged ({NOT_EVIDENCE}; the note says what "
                   f"the numbers say); {len(claims) - n_meas} not measured.")
    paper = (f"The paper column quotes the paper's {_BENCHMARK_NAMES[res.benchmark]} numbers (— where it gives "
             "none)." if res.benchmark else f"The paper reports no number for the {res.task} task: its column is "
                                            "empty.")
    rows = [[c.id, c.statement, c.paper or "—", c.measured, f"**{c.verdict}**", c.note] for c in claims]
    return ["## Paper claims vs this run", "", summary, paper, "",
            table(["id", "claim", "paper", "measured (95% CI)", "verdict", "rule and note"], rows), ""]


#: Claims whose every measurement is listed in the paired-comparison section (the claims table shows the closest).
_PAIRED_CLAIMS = ("e_rfd_pr_vs_sync", "f_rfd_pr_best", "g_pr_gain")


def _paired(claims: Sequence[ClaimResult]) -> list[str]:
    rows = [[c.id, format_measurement(m)] for c in claims if c.id in _PAIRED_CLAIMS for m in c.measurements]
    out = ["## RFD + PR against the synchronous VLA and every other asynchronous method (paired over episodes)", ""]
    if not rows:
        return out + [f"{NOT_MEASURED}.", ""]
    return out + [table(["claim", "paired comparison (95% CI)"], rows), "",
                  "Every method runs on the same episodes (shared seeds: initial states and event schedules), so "
                  "each row compares the two configurations episode by episode: Newcombe's paired interval and the "
                  "exact McNemar test for a difference, Bonett-Price for a ratio, a paired bootstrap for a difference "
                  "of PR gains.", ""]


def _alignment(res: Results) -> list[str]:
    out = ["## Distribution alignment (support precision / recall, %, mean ± 95% half-width across states)", ""]
    metrics = ("precision", "recall", "relative_precision", "relative_recall")
    for split in SPLITS:
        per_d = res.alignment.get(split)
        if not per_d:
            out += [f"### {split} states", "", f"{NOT_MEASURED}.", ""]
            continue
        for d in sorted(per_d, reverse=True):
            methods = ordered_methods(per_d[d])
            rows = [[method_label(m)] + [format_state(per_d[d][m].metric(k)) for k in metrics]
                    + [format_state(per_d[d][m].self_coverage)] for m in methods]
            n = per_d[d][methods[0]].num_states if methods else 0
            out += [f"### {split} states, d = {d} ({n} states)", "",
                    table(["method", "raw precision", "raw recall", "relative precision", "relative recall",
                           "VLA self-coverage"], rows), ""]
    return out


def _configurations(res: Results) -> list[tuple[str, int]]:
    """The closed-loop rows: each method with ``K = 1`` and with PR's ``K``, then each baseline with every ``K`` run."""
    ks = (1,) if res.pr_K is None else (1, res.pr_K)
    out = []
    for m in ordered_methods(res.closed_loop):
        mks = ks if m in METHODS else sorted({K for per_K in res.closed_loop[m].values() for K in per_K})
        out += [(m, K) for K in mks if any(res.record(m, d, K) for d in res.delays)]
    return out


def _row_label(m: str, K: int) -> str:
    """``"RFD+PR"`` for a paper method with ``K > 1``; a baseline's own name (BID's ``K`` is its own rule's)."""
    return method_label(m) + ("+PR" if K > 1 and m in METHODS else "")


def _detail_row(name: str, K: int, d: int, r: ClosedLoopRecord) -> list:
    ev = r.event_counts.get(_WINDOW_EVENT)  # absent when the env has no events
    frac = f"{100 * ev / r.handoffs:.1f}" if ev is not None and r.handoffs else NOT_MEASURED
    seams = [NOT_MEASURED if v is None else f"{scale * v:.{digits}f}"  # None: the env has no seam entry
             for v, scale, digits in ((r.seam_mean, 1, 3), (r.seam_max, 1, 3), (r.seam_violation_rate, 100, 1))]
    return [name, K, d, r.episodes, r.unfinished, r.handoffs, frac, *seams, f"{r.mean_return:.2f}"]


def _closed_loop(res: Results) -> list[str]:
    out = ["## Closed-loop success (%, 95% Wilson interval per configuration)", ""]
    if not res.closed_loop:
        return out + [f"{NOT_MEASURED}.", ""]
    rows = [["VLA (sync, d = 0)", "1"] + [format_record(res.sync)] * len(res.delays)]
    detail = [] if res.sync is None else [_detail_row("VLA (sync)", 1, 0, res.sync)]
    for m, K in _configurations(res):
        rows.append([_row_label(m, K), K] + [format_record(res.record(m, d, K))
                                                                       for d in res.delays])
        for d in res.delays:
            r = res.record(m, d, K)
            if r is not None:
                detail.append(_detail_row(method_label(m), K, d, r))
    return out + [table(["method", "K"] + [f"d = {d}" for d in res.delays], rows), "",
                  f"Per configuration: handoffs with an event between o- and o+ (`{_WINDOW_EVENT}` / handoffs), "
                  "seam statistics (the jump at the switch) and mean return.", "",
                  table(["method", "K", "d", "episodes", "unfinished", "handoffs", "event in window (%)",
                         "seam mean", "seam max", "seam violations (%)", "mean return"], detail), ""]


def _ablation(res: Results) -> list[str]:
    d, K = res.d_max, res.pr_K
    head = [f"## Component ablation at d = {d}", ""]
    if K is None:
        return head + [f"{NOT_MEASURED} (no Propose-Resolve run).", ""]
    rows = []
    for m in (m for m in ordered_methods(res.closed_loop) if m in METHODS):
        r1, rk = res.record(m, d, 1), res.record(m, d, K)
        if r1 is None and rk is None:
            continue
        gain = "—"
        if r1 is not None and rk is not None:
            c = compare_success(rk.episode_success, r1.episode_success)
            ci = c.difference
            gain = (f"{100 * ci.estimate:+.1f} [{100 * ci.low:+.1f}, {100 * ci.high:+.1f}] "
                    f"(McNemar p = {c.mcnemar.p_value:.2g})")
        rows.append([method_label(m), format_record(r1), format_record(rk), gain])
    body = table(["method", "K = 1", f"K = {K} + PR", "PR gain (points, paired 95% CI)"], rows) if rows \
        else f"{NOT_MEASURED}."
    return head + [body, "", "The PR gain pairs each episode with K = 1 and with PR (shared seeds): Newcombe's "
                             "paired interval and the exact McNemar test.", ""]


def _latency(res: Results) -> list[str]:
    lat = res.latency
    out = ["## Compute latency of Propose-Resolve (ms)", ""]
    if lat is None:
        return out + [f"{NOT_MEASURED}.", ""]
    r = lat.resolve
    rows = [[K, f"{p.mean_ms:.1f} / {p.p99_ms:.1f}",
             f"{r.mean_ms:.1f} / {r.p99_ms:.1f}" if K > 1 else "— (nothing to resolve)",
             f"{p.mean_ms + (r.mean_ms if K > 1 else 0.0):.1f}"] for K, p in sorted(lat.propose.items())]
    where = f"device: {lat.device}"
    if lat.measured_on:  # under torchrun: the measurements shared out among the ranks, at the same time
        where = "measured at the same time on " + ", ".join(
            f"{name} on rank {m.rank} ({m.device})" for name, m in lat.measured_on.items())
    return out + [f"Method: {method_label(lat.method)}; {where}. Mean / p99 of {r.repeats} calls after "
                  f"{r.warmup} warm-up calls.", "",
                  table(["K", "propose mean / p99", "resolve mean / p99", "total mean"], rows), ""]


def _controls(res: Results, controls: Mapping[str, Results]) -> list[str]:
    commands = {k: v for k, v in res.control_commands.items() if k != "default"}
    if not commands and not controls:
        why = "it has no switches" if not res.env else "no control command was recorded with this run"
        return ["## Control experiments", "", f"- task {res.task!r}: no control variants ({why}).", ""]
    out = ["## Control experiments", "",
           "- **Markovian demonstrator** (`env.non_markovian=false`). Proposition 1: when the demonstrator is "
           "Markovian, the demonstrated continuation and the VLA at o+ agree, so TT-RTC's target equals the "
           "VLA's and TT-RTC's relative recall should rise toward RFD's. A residual gap is learning efficiency "
           "from single demonstrated samples, isolated by TSS vs RFD.",
           "- **No events** (`env.events=false`). o+ is determined by (o-, P), so Proposition 2 says RFD matches "
           "the VLA at o+: RFD's relative precision should rise toward 100% (self-coverage).", ""]
    variants = [(f"{res.variant} (this run)", res)] + [(name, run) for name, run in controls.items()
                                                        if name != res.variant]
    methods = ("rfd", "ttrtc", "tss")
    rows = []
    for name, run in variants:
        cells = []
        for m in methods:
            a = run.alignment_of("demo", run.d_max, m)
            cells += [format_state(None if a is None else a.metric(k))
                      for k in ("relative_precision", "relative_recall")]
        rows.append([name, run.d_max] + cells)
    header = ["variant", "d_max"] + [f"{method_label(m)} rel. {k}" for m in methods for k in ("precision", "recall")]
    out += ["Relative precision / recall (%, demo states, each run's d_max):", "", table(header, rows), ""]
    for name, cmd in commands.items():
        if name not in controls and name != res.variant:
            out.append(f"- {name}: {NOT_MEASURED}; run `{cmd}`, then this run's command again (its stages are "
                       f"cached) to read `{name}/results.json` next to this run's folder into this report.")
    return out + [""]


_GUIDE = ("Precision is the fraction of a method's proposals inside the VLA's support at o+; recall the fraction of "
          "fresh VLA samples inside the proposals' support; self-coverage is the recall of a second VLA bank, the "
          "ceiling finite banks allow (~85% in the paper). Relative values divide by the state's self-coverage, so "
          "100% means 'as good as the VLA itself' (they can exceed 100%). Success intervals in tables and plots are "
          "95% Wilson intervals per configuration. Comparisons between methods are paired, because every method "
          "is scored on the same alignment states and the same closed-loop episodes (shared seeds): per-state "
          "differences with a normal interval, Newcombe's paired interval and the exact McNemar test for success "
          "rates, the Bonett-Price interval for a ratio of success rates, a paired bootstrap over episodes for a "
          "difference of PR gains; a control run against the default run is independent. A level claim is "
          "reproduced when its whole 95% interval lies on the claimed side, not reproduced when it lies wholly on "
          "the other side, and 'consistent, not decided' when it straddles the threshold; an ordering or difference "
          "claim is reproduced only when its 95% interval excludes the opposite, so 'not reproduced' can mean 'not "
          "significant'; see the note column. A run at a non-default size (size=smoke, size=tiny) checks the "
          "pipeline: its claims read 'not evidence at this size'.")


def _comparisons(res: Results, entries: Sequence[Mapping] | None) -> list[str]:
    """The pre-registered comparisons pooled over the delay grid (:mod:`.comparisons`), after the closed-loop tables."""
    if entries is None:
        entries = preregistered_comparisons(res)
    note = "" if res.evidence else (f"size={res.size}: these numbers are no evidence for or against the paper's "
                                    "claims.")
    out = [comparisons_markdown(entries, size_note=note)]
    baselines = baselines_markdown(baseline_comparisons(res), size_note=note)
    return out + ([baselines] if baselines else [])


def render_markdown(results: Results, claims: Sequence[ClaimResult], *, controls: Mapping[str, Results],
                    figures: Mapping[str, tuple[str, Path | None]],
                    comparisons: Sequence[Mapping] | None = None) -> str:
    """The whole ``report.md`` text; ``figures`` maps file names to ``(title, path or None if not drawn)``.

    ``comparisons`` are the entries of :func:`~.comparisons.preregistered_comparisons` shown right
    after the closed-loop tables (``None``: computed here from ``results``).

    Example:
        >>> from rfd_torchrl.pipeline.claims import evaluate_claims
        >>> res = Results.empty()
        >>> text = render_markdown(res, evaluate_claims(res), controls={}, figures={"a.png": ("A plot", None)})
        >>> "0 of 0 measured claims reproduced, 0 consistent but not decided (10 not measured)." in text
        True
        >>> "`a.png`): not measured" in text, text.splitlines()[0]
        (True, '# Real-time execution report: RFD + Propose-Resolve on embedded')
    """
    lines = _header(results) + _claims(results, claims) + _paired(claims) + _alignment(results) + _closed_loop(results)
    lines += _comparisons(results, comparisons) + _ablation(results)
    lines += _latency(results) + _controls(results, controls) + ["## How to read this report", "", _GUIDE, ""]
    for name, (title, path) in figures.items():
        shown = f"![{title}]({name})" if path is not None else f"- {title} (`{name}`): {NOT_MEASURED} (no data)."
        lines += [shown, ""]
    return "\n".join(lines)
