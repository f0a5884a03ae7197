"""Gathering the stages' outputs into typed :class:`~.schema.Results` and :class:`~.schema.ReportArrays`.

Nothing is computed here: summaries are the stages' own, per-state alignment values come
from each alignment stage's ``alignment.pt`` and per-episode successes from each
closed-loop stage's ``per_episode.pt``; the report's statistics are applied later
(:mod:`.claims`, :mod:`rfd_torchrl.eval.stats`).
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Mapping

import torch

from rfd_torchrl.utils.versions import library_versions
from rfd_torchrl.pipeline.schema import DEFAULT_SIZE, VARIANTS, ReportArrays, Results, SchemaError
from rfd_torchrl.pipeline.store import Stage, StageStore

__all__ = ["figure_state", "variant_name", "control_commands", "assemble_results", "load_control_results", "VARIANTS"]


def variant_name(switches: Mapping | None, variants: Mapping[str, Mapping] = VARIANTS) -> str:
    """The name of the variant that ``switches`` (the task's switches) select among ``variants``.

    Empty or ``None`` switches are ``"default"`` (a task without switches, such as LIBERO).
    A switch left out takes the ``"default"`` variant's value; switches that match no
    variant, or that the variants do not know, are ``"custom"``. With the default
    :data:`VARIANTS` (the embedded and RoboMimic tiers): ``"default"``, ``"markovian"``
    (demonstrator without latent) or ``"no_events"``.

    Example:
        >>> variant_name({"non_markovian": False, "events": True}), variant_name({"events": False}), variant_name(None)
        ('markovian', 'no_events', 'default')
        >>> variant_name({"non_markovian": True, "events": True, "max_steps": 10})
        'custom'
    """
    if not switches:
        return "default"
    base = dict(variants.get("default", {}))
    chosen = {**base, **dict(switches)}
    if set(chosen) != set(base):
        return "custom"
    return next((name for name, v in variants.items() if {**base, **dict(v)} == chosen), "custom")


def control_commands(recipe: str, switches: Mapping | None, variants: Mapping[str, Mapping] = VARIANTS, *,
                     section: str = "env") -> dict[str, str]:
    """Each control variant of a task with the command that runs it: ``recipe`` with the switches it changes.

    Only a task whose ``switches`` are those of ``variants`` has controls (none for empty
    switches); ``section`` is the config section that holds the switches.

    Example:
        >>> control_commands("python recipes/rfd_pr.py", {"non_markovian": True, "events": True})["markovian"]
        'python recipes/rfd_pr.py env.non_markovian=false'
        >>> control_commands("python recipes/rfd_pr_libero.py", {})
        {}
    """
    base = dict(variants.get("default", {}))
    if not switches or set(switches) != set(base):
        return {}
    out = {}
    for name, v in variants.items():
        changed = {k: x for k, x in {**base, **dict(v)}.items() if x != base[k]}
        out[name] = " ".join([recipe] + [f"{section}.{k}={str(x).lower() if isinstance(x, bool) else x}"
                                         for k, x in changed.items()])
    return out


def _tolist(x) -> list:
    return x.detach().cpu().tolist() if isinstance(x, torch.Tensor) else list(x)


def figure_state(per_state: dict, kept: int, delay: int, *, min_precision: float = 0.8) -> tuple[int, str]:
    """The state of the one-handoff figure (paper Fig. 3) and the rule that chose it, as a caption.

    Rule: among the first ``kept`` states (those whose samples were saved) where RFD's and
    TT-RTC's relative precision are both at least ``min_precision`` (both stay inside the
    VLA's support at ``o+``, so a recall gap means a mode that TT-RTC misses, not
    proposals elsewhere), the one with the largest RFD-minus-TT-RTC relative recall.
    Without such a state the precision condition is dropped (and the caption says so);
    without both methods, state 0.

    Example:
        >>> per_state = {"rfd": {"relative_recall": torch.tensor([0.9, 1.0, 0.8]),
        ...                      "relative_precision": torch.tensor([0.9, 0.3, 0.9])},
        ...              "ttrtc": {"relative_recall": torch.tensor([0.5, 0.0, 0.7]),
        ...                        "relative_precision": torch.tensor([1.0, 1.0, 1.0])}}
        >>> figure_state(per_state, 3, 10)[1]
        'demonstration state 0 of 3 at d = 10: the largest RFD - TT-RTC relative recall (90% vs 50%) where both keep >= 80% relative precision'
    """
    if kept < 1:
        raise ValueError(f"no state has saved samples (kept={kept!r})")
    try:
        rfd, tt = (per_state[m]["relative_recall"][:kept].double() for m in ("rfd", "ttrtc"))
        inside = ((per_state["rfd"]["relative_precision"][:kept] >= min_precision)
                  & (per_state["ttrtc"]["relative_precision"][:kept] >= min_precision))
    except KeyError:
        return 0, f"demonstration state 0 at d = {delay} (RFD and TT-RTC not both aligned)"
    gap = torch.nan_to_num(rfd - tt, nan=-float("inf"))
    condition = f" where both keep >= {100 * min_precision:.0f}% relative precision"
    if bool(inside.any()):
        gap = torch.where(inside, gap, torch.full_like(gap, -float("inf")))
    else:
        condition = f" (no state has both relative precisions >= {100 * min_precision:.0f}%)"
    i = int(gap.argmax())
    return i, (f"demonstration state {i} of {kept} at d = {delay}: the largest RFD - TT-RTC relative recall "
               f"({100 * float(rfd[i]):.0f}% vs {100 * float(tt[i]):.0f}%){condition}")


def assemble_results(
    *,
    cfg: dict,
    variant: str,
    store: StageStore,
    demos: Stage,
    alignment: Mapping[tuple[str, int], Stage],
    closed_loop: Mapping[tuple[str, int, int], Stage],
    latency: Stage | None,
    wall_seconds: float,
    peak_memory_mb: float,
    task: str = "embedded",
    versions: Mapping[str, str | None] | None = None,
    switches: Mapping | None = None,
    size: str = DEFAULT_SIZE,
    benchmark: str | None = None,
    recipe: str | None = None,
    settings: Mapping | None = None,
    control_commands: Mapping[str, str] | None = None,
) -> tuple[Results, ReportArrays]:
    """Builds ``(results, arrays)`` for :func:`~rfd_torchrl.pipeline.report.write_report` from finished stages.

    ``alignment`` maps ``(split, d)`` and ``closed_loop`` maps ``(method, d, K)`` to their
    stages; ``switches`` are the task's switches that define ``variant`` (``None``: the
    config's ``env`` section, empty if it has none), and ``size``, ``benchmark``,
    ``recipe``, ``settings`` and ``control_commands`` are recorded as given (see
    :class:`Results`). ``results`` (:class:`Results`) holds every summary with the per-state and
    per-episode values paired tests need (``results.to_dict()`` is ``results.json``);
    ``arrays`` (:class:`ReportArrays`) one handoff's normalised segments for the PCA
    figure, at the demonstration state chosen by :func:`figure_state` (largest delay). A stage summary with a field
    the schema does not know, or without one it needs, raises :class:`SchemaError`.

    Example:
        >>> import tempfile
        >>> store = StageStore(tempfile.mkdtemp(), log=lambda msg: None)
        >>> demos = store.run("demonstrations", {}, lambda path: {"episodes": 4, "steps": 80, "mean_length": 20.0,
        ...                                                       "demonstrator_success_rate": 1.0, "seed": 0, "extra": 1})
        >>> assemble_results(cfg={"seed": 0, "env": {}, "chunk": {"H": 8, "s": 2}}, variant="default", store=store,
        ...                  demos=demos, alignment={}, closed_loop={}, latency=None, wall_seconds=1.0, peak_memory_mb=1.0)
        Traceback (most recent call last):
        ...
        rfd_torchrl.pipeline.codecs.SchemaError: Results.demonstrations: DemoSummary got unknown field(s) ['extra'] and lacks []; expected exactly ['episodes', 'steps', 'mean_length', 'demonstrator_success_rate', 'seed']
    """
    delays = sorted({d for (_, d) in alignment} | {d for (_, d, _) in closed_loop if d > 0})
    aligned: dict = {}
    handoff: dict = {}
    note = ""
    largest = max((d for (_, d) in alignment), default=None)
    for (split, d), stage in alignment.items():
        saved = torch.load(stage.path / "alignment.pt", weights_only=False)
        per_state = saved["per_state"]
        aligned.setdefault(split, {})[d] = {
            method: {name: {**stats, "per_state": _tolist(per_state[method][name])} for name, stats in metrics.items()}
            for method, metrics in stage.summary.items()
        }
        if split == "demo" and d == largest and saved["samples"]:
            kept = min(len(seg) for seg in saved["samples"].values())
            index, note = figure_state(per_state, kept, d)
            handoff = {name: seg[index].flatten(-2) for name, seg in saved["samples"].items()}
    closed: dict = {}
    for (method, d, K), stage in closed_loop.items():
        per_episode = torch.load(stage.path / "per_episode.pt", weights_only=False)
        summary = {k: v for k, v in stage.summary.items() if k != "world_size"}  # how it ran, not what it found
        closed.setdefault(method, {}).setdefault(d, {})[K] = {**summary, "episode_success": _tolist(per_episode["success"])}
    results = Results.from_dict({
        "seed": cfg.get("seed"),
        "config": cfg,
        "variant": variant,
        "env": dict(cfg.get("env") or {}) if switches is None else dict(switches),
        "chunk": {"H": cfg["chunk"]["H"], "s": cfg["chunk"]["s"]},
        "delays": delays,
        "demonstrations": demos.summary,
        "timings": store.stage_seconds(),
        "wall_seconds": wall_seconds,
        "peak_memory_mb": peak_memory_mb,
        "alignment": aligned,
        "closed_loop": closed,
        "latency": None if latency is None else latency.summary,
        "task": task,
        "versions": dict(library_versions() if versions is None else versions),
        "size": size,
        "benchmark": benchmark,
        "recipe": recipe,
        "settings": json.loads(json.dumps(dict(settings or {}), default=str)),  # JSON values (paths as text)
        "control_commands": dict(control_commands or {}),
    })
    return results, ReportArrays(handoff, note)


def load_control_results(out_root: str | Path, variant: str,
                         commands: Mapping[str, str] | None = None) -> dict[str, Results]:
    """The other variants' :class:`Results` found under ``out_root/<variant>/results.json`` (for the controls).

    ``commands`` maps each control variant of the task to the command that runs it
    (:func:`control_commands`; ``None``: those of ``python recipes/rfd_pr.py``). A file that
    does not match the schema (written by an older version) is skipped with a warning
    naming the command that rewrites it, so the report marks that control as not measured
    rather than stopping at the end of a run.

    Example:
        >>> import tempfile
        >>> load_control_results(tempfile.mkdtemp(), "default")
        {}
    """
    if commands is None:
        commands = control_commands("python recipes/rfd_pr.py", VARIANTS["default"])
    controls = {}
    for name, command in commands.items():
        path = Path(out_root) / name / "results.json"
        if name == variant or not path.exists():
            continue
        try:
            controls[name] = Results.load(path)
        except SchemaError as err:
            warnings.warn(f"ignoring the {name} control: {err}; rerun `{command}` to rewrite it", stacklevel=2)
    return controls
