"""The main job's report (paper Sec. 5, Fig. 3-5; method.md "Metrics" and "headline numbers").

:func:`write_report` orchestrates: it draws the figures (:mod:`.figures`), judges the
paper's claims (:mod:`.claims`, statistics from :mod:`rfd_torchrl.eval.stats`) and writes
the markdown (:mod:`.markdown`) for one run's typed :class:`~.schema.Results`. It
computes nothing itself.
"""
from __future__ import annotations

import os
import resource
import time
from pathlib import Path
from typing import Any, Mapping

from rfd_torchrl.utils.io import atomic_write_json, atomic_write_text

from rfd_torchrl.pipeline.claims import evaluate_claims
from rfd_torchrl.pipeline.figures import FIGURES
from rfd_torchrl.pipeline.markdown import render_markdown
from rfd_torchrl.pipeline.schema import ReportArrays, Results

__all__ = ["write_report", "finish_job"]


def write_report(results: Results, arrays: ReportArrays | None, out_dir: str | os.PathLike, *,
                 controls: Mapping[str, Results] | None = None) -> Path:
    """Writes ``out_dir/report.md`` and the PNG figures for one run of the main recipe.

    Sections: header (variant, switches, seed, geometry, per-stage times, memory), paper
    claims vs this run (:func:`~.claims.evaluate_claims`, with the control runs
    ``controls`` by variant name), distribution alignment, closed-loop success, component
    ablation, latency, control experiments, how to read. Figures (:data:`~.figures.FIGURES`):
    ``success_vs_delay.png`` (Fig. 5 top), ``ablation.png`` (Fig. 5 bottom),
    ``precision_recall_hist.png`` (Fig. 4 left), ``handoff_pca.png`` (Fig. 3); a figure
    whose data is absent is skipped (an older file of that name is removed) and the report
    says so. Every file goes through a temporary file and a rename; ``report.md`` is last.

    Example:
        >>> import tempfile
        >>> p = write_report(Results.empty(), None, tempfile.mkdtemp())
        >>> p.name, "## Paper claims vs this run" in p.read_text(), (p.parent / "ablation.png").exists()
        ('report.md', True, False)
    """
    if not isinstance(results, Results):
        raise TypeError(f"results must be a Results (see Results.from_dict), got {type(results).__name__}")
    if arrays is not None and not isinstance(arrays, ReportArrays):
        raise TypeError(f"arrays must be a ReportArrays or None, got {type(arrays).__name__}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    controls = dict(controls or {})
    drawn = {}
    for spec in FIGURES:
        path = spec.draw(results, arrays, out / spec.filename)
        if path is None:
            (out / spec.filename).unlink(missing_ok=True)  # no stale figure from an earlier run next to this report
        title = spec.title
        if spec.filename == "handoff_pca.png" and arrays is not None and arrays.handoff_note:
            title = f"{title} ({arrays.handoff_note})"
        drawn[spec.filename] = (title, path)
    text = render_markdown(results, evaluate_claims(results, controls), controls=controls, figures=drawn)
    return atomic_write_text(out / "report.md", text)


def finish_job(out_dir: str | os.PathLike, outputs: Mapping[str, Any], *, cfg: dict, variant: str, store, lanes,
               start: float, task: str = "embedded", versions: Mapping[str, str | None] | None = None,
               controls: Mapping[str, Results] | None = None) -> tuple[Results, Path]:
    """A recipe's last step: ``out_dir/results.json`` and ``out_dir/report.md`` from one job's finished stages.

    ``outputs`` is :meth:`~.job.JobFutures.results`; ``start`` the recipe's
    ``time.perf_counter()`` at launch. The peak memory is the largest of the stages' own
    records, this process's and the lanes' sampled sum
    (:func:`~.results.assemble_results` builds the typed results). Returns the results and
    the report's path.

    Example (the end of ``recipes/rfd_pr.py``)::

        job = submit_job(lanes, store, task, cfg)
        results, report = finish_job(out_dir, job.results(), cfg=cfg, variant="default", store=store,
                                     lanes=lanes, start=start)
    """
    from rfd_torchrl.pipeline.results import assemble_results

    peak_mb = max(store.peak_memory_mb() or 0.0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  lanes.peak_rss_mb)
    results, arrays = assemble_results(cfg=cfg, variant=variant, store=store, demos=outputs["demos"],
                                       alignment=outputs["alignment"], closed_loop=outputs["closed_loop"],
                                       latency=outputs["latency"], wall_seconds=time.perf_counter() - start,
                                       peak_memory_mb=peak_mb, task=task, versions=versions)
    out_dir = Path(out_dir)
    atomic_write_json(out_dir / "results.json", results.to_dict())
    return results, write_report(results, arrays, out_dir, controls=controls)
