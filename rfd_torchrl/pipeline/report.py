"""The main job's report (paper Sec. 5, Fig. 3-5; docs/method.md "Metrics" and "headline numbers").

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
from rfd_torchrl.pipeline.comparisons import preregistered_comparisons
from rfd_torchrl.pipeline.figures import FIGURES
from rfd_torchrl.pipeline.markdown import render_markdown
from rfd_torchrl.pipeline.schema import BENCHMARKS, DEFAULT_SIZE, ReportArrays, Results

__all__ = ["write_report", "finish_job", "run_size", "benchmark_of"]

#: The paper's benchmarks by task name (the RoboMimic tasks are robosuite's env names).
_BENCHMARK_OF_TASK = {"libero": "libero", **dict.fromkeys(
    ("Lift", "PickPlaceCan", "NutAssemblySquare", "ToolHang", "TwoArmTransport"), "robomimic")}


def run_size(cfg: Mapping[str, Any]) -> str:
    """The run's size: ``cfg["size"]`` if the config has it, else the ``size`` group hydra composed, else ``"default"``.

    Example:
        >>> run_size({"size": "smoke"}), run_size({})
        ('smoke', 'default')
    """
    if cfg.get("size"):
        return str(cfg["size"])
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        return str(HydraConfig.get().runtime.choices.get("size") or DEFAULT_SIZE)
    return DEFAULT_SIZE


def benchmark_of(task: str) -> str | None:
    """The paper's benchmark that ``task`` belongs to (``"libero"``, ``"robomimic"``), ``None`` for another task.

    Example:
        >>> benchmark_of("libero"), benchmark_of("NutAssemblySquare"), benchmark_of("embedded")
        ('libero', 'robomimic', None)
    """
    return _BENCHMARK_OF_TASK.get(task)


def write_report(results: Results, arrays: ReportArrays | None, out_dir: str | os.PathLike, *,
                 controls: Mapping[str, Results] | None = None) -> Path:
    """Writes ``out_dir/report.md`` and the PNG figures for one run of the main recipe.

    Sections: title (with the size when it is not the default), header (task, variant and
    switches, size, command, seed, geometry, per-stage times, memory, the task's settings), paper
    claims vs this run (:func:`~.claims.evaluate_claims`, with the control runs
    ``controls`` by variant name), distribution alignment, closed-loop success, component
    ablation, latency, control experiments, how to read. Figures (:data:`~.figures.FIGURES`):
    ``success_vs_delay.png`` (Fig. 5 top), ``ablation.png`` (Fig. 5 bottom),
    ``precision_recall_hist.png`` (Fig. 4 left), ``handoff_pca.png`` (Fig. 3); a figure
    whose data is absent is skipped (an older file of that name is removed) and the report
    says so. ``comparisons.json`` holds the pre-registered comparisons pooled over the delay
    grid (:func:`~.comparisons.preregistered_comparisons`), shown after the closed-loop
    tables. Every file goes through a temporary file and a rename; ``report.md`` is last.

    Example:
        >>> import tempfile
        >>> p = write_report(Results.empty(), None, tempfile.mkdtemp())
        >>> p.name, "## Paper claims vs this run" in p.read_text(), (p.parent / "ablation.png").exists()
        ('report.md', True, False)
        >>> (p.parent / "comparisons.json").exists()
        True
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
    comparisons = preregistered_comparisons(results)
    atomic_write_json(out / "comparisons.json", comparisons)
    text = render_markdown(results, evaluate_claims(results, controls), controls=controls, figures=drawn,
                           comparisons=comparisons)
    return atomic_write_text(out / "report.md", text)


def finish_job(out_dir: str | os.PathLike, outputs: Mapping[str, Any], *, cfg: dict, variant: str, store, lanes,
               start: float, task: str = "embedded", versions: Mapping[str, str | None] | None = None,
               controls: Mapping[str, Results] | None = None, size: str | None = None,
               benchmark: str | None = "auto", recipe: str | None = None, switches: Mapping | None = None,
               settings: Mapping | None = None, control_commands: Mapping[str, str] | None = None,
               ) -> tuple[Results, Path]:
    """A recipe's last step: ``out_dir/results.json`` and ``out_dir/report.md`` from one job's finished stages.

    ``outputs`` is :meth:`~.job.JobFutures.results`; ``start`` the recipe's
    ``time.perf_counter()`` at launch. The peak memory is the largest of the stages' own
    records, this process's and the lanes' sampled sum
    (:func:`~.results.assemble_results` builds the typed results). Returns the results and
    the report's path.

    What the report says about the run (recorded in ``results.json``): ``size`` (default
    :func:`run_size`), ``benchmark`` (default ``"auto"``: :func:`benchmark_of` the task;
    ``None``: no paper number), ``recipe`` (the command without overrides, e.g.
    ``"python recipes/rfd_pr.py"``), ``switches`` (the task's switches that define
    ``variant``; default the config's ``env`` section; switches that do not give
    ``variant``, like a fixed ``env`` block of a task without controls, are dropped),
    ``settings`` (the task's own settings, :attr:`~rfd_torchrl.tasks.base.Task.settings`)
    and ``control_commands`` (default :func:`~.results.control_commands` of ``recipe`` and
    the switches).

    Example (the end of ``recipes/rfd_pr.py``)::

        job = submit_job(lanes, store, task, cfg)
        results, report = finish_job(out_dir, job.results(), cfg=cfg, variant="default", store=store,
                                     lanes=lanes, start=start)
    """
    from rfd_torchrl.pipeline.results import assemble_results, control_commands as commands_of, variant_name

    switches = dict(cfg.get("env") or {}) if switches is None else dict(switches)
    if variant_name(switches) != variant:  # not the switches that chose this variant (e.g. a dataset's run)
        switches = {}
    if control_commands is None:
        control_commands = commands_of(recipe, switches) if recipe else {}
    if benchmark == "auto":
        benchmark = benchmark_of(task)
    elif benchmark is not None and benchmark not in BENCHMARKS:
        raise ValueError(f"benchmark must be one of {BENCHMARKS} or None, got {benchmark!r}")
    peak_mb = max(store.peak_memory_mb() or 0.0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  lanes.peak_rss_mb)
    results, arrays = assemble_results(cfg=cfg, variant=variant, store=store, demos=outputs["demos"],
                                       alignment=outputs["alignment"], closed_loop=outputs["closed_loop"],
                                       latency=outputs["latency"], wall_seconds=time.perf_counter() - start,
                                       peak_memory_mb=peak_mb, task=task, versions=versions, switches=switches,
                                       size=run_size(cfg) if size is None else size, benchmark=benchmark,
                                       recipe=recipe, settings=settings, control_commands=control_commands)
    out_dir = Path(out_dir)
    atomic_write_json(out_dir / "results.json", results.to_dict())
    return results, write_report(results, arrays, out_dir, controls=controls)
