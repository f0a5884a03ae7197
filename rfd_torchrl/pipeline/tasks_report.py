"""The index report of a several-task run (``recipes/rfd_pr_robomimic.py``): each task's closed loop side by side.

Every task has its own full report (:func:`~.report.write_report`); this page lists, per
task, the synchronous VLA's success and every method's success at the largest delay with
``K = 1`` and with ``K`` proposals + PR, and links to the task reports. Nothing is
computed beyond reading the :class:`~.schema.Results`.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping

from rfd_torchrl.utils.io import atomic_write_text

from rfd_torchrl.pipeline.methods import METHODS
from rfd_torchrl.pipeline.markdown import table
from rfd_torchrl.pipeline.schema import Results, method_label, ordered_methods

__all__ = ["write_tasks_report"]


def _cell(res: Results, method: str, d: int, K: int) -> str:
    rec = res.record(method, d, K)
    if rec is None:
        return "-"
    lo, hi = rec.success_ci
    return f"{100 * rec.success_rate:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"


def write_tasks_report(results: Mapping[str, Results], out_dir: str | os.PathLike, *,
                       wall_seconds: float | None = None) -> Path:
    """Writes ``out_dir/report.md``: one row per task and (method, K) at each task's largest delay.

    Example:
        >>> import tempfile
        >>> p = write_tasks_report({"Lift": Results.empty(size="smoke")}, tempfile.mkdtemp())
        >>> text = p.read_text()
        >>> "[Lift](Lift/report.md)" in text, text.splitlines()[0].endswith("(not evidence for the paper)")
        (True, True)
    """
    if not results:
        raise ValueError("no task results to report")
    out = Path(out_dir)
    first = next(iter(results.values()))
    title = "# Real-time execution on RoboMimic tasks (robosuite): the tasks side by side"
    if not first.evidence:
        title += f", size={first.size} (not evidence for the paper)"
    lines = [title, ""]
    if wall_seconds is not None:
        lines.append(f"- elapsed: {wall_seconds / 60:.1f} min")
    if first.versions:
        lines.append("- versions: " + ", ".join(f"{k} {v}" for k, v in first.versions.items()
                                                if v is not None and k != "platform"))
    lines += [f"- variant: **{first.variant}**; size: **{first.size}**; chunk: H = {first.chunk.H}, "
              f"s = {first.chunk.s}", "",
              "Success rate (95% Wilson interval) at each task's largest delay; every method of a task runs on "
              "the same episodes (paired comparisons in the task's report).", ""]
    rows = []
    for name, res in results.items():
        d = res.d_max
        rows.append([f"[{name}]({name}/report.md)", "sync VLA (d = 0)", _cell(res, "sync", 0, 1), ""])
        K = res.pr_K
        for method in ordered_methods(m for m in res.closed_loop if m != "sync"):
            if method not in METHODS:  # a baseline: one row per K it ran with, in the K = 1 column's place
                for k in sorted(res.closed_loop[method].get(d, {})):
                    rows.append(["", f"{method_label(method)}, K = {k} (d = {d})", _cell(res, method, d, k), ""])
                continue
            rows.append(["", f"{method_label(method)} (d = {d})", _cell(res, method, d, 1),
                         _cell(res, method, d, K) if K is not None else "-"])
    K = first.pr_K
    lines += [table(["task", "method", "K = 1 (a baseline: its own K)", f"K = {K} + PR" if K else "K + PR"], rows),
              ""]
    return atomic_write_text(out / "report.md", "\n".join(lines))
