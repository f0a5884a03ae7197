"""Gathering the stages' outputs into the report's ``results`` and ``arrays`` (schema in :mod:`.report`)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping

import torch

from .store import Stage, StageStore

__all__ = ["variant_name", "assemble_results", "load_control_results", "VARIANTS"]

#: Env switches of the default run and of the two control experiments.
VARIANTS = {"default": (True, True), "markovian": (False, True), "no_events": (True, False)}


def variant_name(env: Mapping) -> str:
    """``"default"``, ``"markovian"`` (demonstrator without latent) or ``"no_events"``; otherwise ``"custom"``.

    Example:
        >>> variant_name({"non_markovian": False, "events": True})
        'markovian'
    """
    switches = (bool(env.get("non_markovian", True)), bool(env.get("events", True)))
    others = {k for k in env if k not in ("non_markovian", "events")}
    for name, value in VARIANTS.items():
        if value == switches and not others:
            return name
    return "custom"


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
) -> tuple[dict, dict]:
    """Builds ``(results, arrays)`` for :func:`~rfd_torchrl.pipeline.report.write_report`.

    ``results`` is JSON-serialisable (summaries, CIs, timings); ``arrays`` holds the
    per-state alignment values of every split and delay and one handoff's normalised
    segments (the largest delay's first demonstration state) for the PCA figure.
    """
    delays = sorted({d for (_, d) in alignment} | {d for (_, d, _) in closed_loop if d > 0})
    results: dict = {
        "seed": cfg.get("seed"),
        "config": cfg,
        "variant": variant,
        "env": {"non_markovian": cfg["env"].get("non_markovian", True), "events": cfg["env"].get("events", True)},
        "chunk": {"H": cfg["chunk"]["H"], "s": cfg["chunk"]["s"]},
        "delays": delays,
        "demonstrations": demos.summary,
        "timings": store.stage_seconds(),
        "wall_seconds": wall_seconds,
        "peak_memory_mb": peak_memory_mb,
        "alignment": {},
        "closed_loop": {},
        "latency": None if latency is None else latency.summary,
    }
    arrays: dict = {"alignment_per_state": {}, "pca": {}}
    largest = max((d for (_, d) in alignment), default=None)
    for (split, d), stage in alignment.items():
        results["alignment"].setdefault(split, {})[str(d)] = stage.summary
        saved = torch.load(stage.path / "alignment.pt", weights_only=False)
        arrays["alignment_per_state"].setdefault(split, {})[str(d)] = saved["per_state"]
        if split == "demo" and d == largest and saved["samples"]:
            arrays["pca"] = {name: seg[0].flatten(-2) for name, seg in saved["samples"].items()}
    for (method, d, K), stage in closed_loop.items():
        results["closed_loop"].setdefault(method, {}).setdefault(str(d), {})[f"K{K}"] = stage.summary
    return results, arrays


def load_control_results(out_root: Path, variant: str) -> dict[str, dict]:
    """Results of the other variants' runs under ``out_root`` (for the control-experiment section)."""
    controls = {}
    for name in VARIANTS:
        path = Path(out_root) / name / "results.json"
        if name != variant and path.exists():
            controls[name] = json.loads(path.read_text())
    return controls
