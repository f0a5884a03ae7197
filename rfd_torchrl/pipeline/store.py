"""Resumable, cached stages: a stage runs once per (settings, upstream stages) and is then reused.

A stage's folder is named after a hash of its name, its settings and the keys of the
stages it depends on, so changing one stage's settings reruns that stage and
everything downstream, and nothing else. A stage is finished when its ``stage.json``
exists; that file is written atomically after all the stage's outputs, so an
interrupted run resumes at the first unfinished stage.
"""
from __future__ import annotations

import hashlib
import json
import resource
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from ..utils.io import atomic_write_json

__all__ = ["Stage", "StageStore"]


def _canonical(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return repr(obj)


@dataclass
class Stage:
    """One stage: its folder, settings, upstream keys and (once finished) its summary."""

    name: str
    key: str
    path: Path
    config: dict
    deps: list[str] = field(default_factory=list)

    @property
    def done(self) -> bool:
        return (self.path / "stage.json").exists()

    @property
    def summary(self) -> dict:
        """The finished stage's summary (what its function returned)."""
        if not self.done:
            raise RuntimeError(f"stage {self.name!r} at {self.path} is not finished")
        return json.loads((self.path / "stage.json").read_text())["summary"]

    @property
    def seconds(self) -> float:
        """Wall-clock seconds the stage took when it ran."""
        return json.loads((self.path / "stage.json").read_text())["seconds"]


class StageStore:
    """Runs named stages under ``root``, skipping those already finished with the same inputs.

    Example:
        >>> import tempfile
        >>> store = StageStore(tempfile.mkdtemp(), log=lambda msg: None)
        >>> calls = []
        >>> a = store.run("double", {"x": 2}, lambda path: calls.append(1) or {"y": 4})
        >>> b = store.run("double", {"x": 2}, lambda path: calls.append(1) or {"y": 4})
        >>> a.summary, len(calls), a.path == b.path
        ({'y': 4}, 1, True)
        >>> store.run("double", {"x": 3}, lambda path: {"y": 6}).path != a.path
        True
    """

    def __init__(self, root: str | Path, *, log: Callable[[str], None] = print):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.log = log
        self.timings: dict[str, float] = {}
        self.stages: dict[str, Stage] = {}

    def stage(self, name: str, config: Mapping, deps: Sequence[Stage] = ()) -> Stage:
        """The stage ``name`` for these settings and upstream stages (finished or not)."""
        cfg = _canonical(config)
        dep_keys = [d.key for d in deps]
        digest = hashlib.sha256(json.dumps({"name": name, "config": cfg, "deps": dep_keys}, sort_keys=True).encode())
        key = digest.hexdigest()[:12]
        return Stage(name=name, key=key, path=self.root / f"{name}-{key}", config=cfg, deps=dep_keys)

    def run(self, name: str, config: Mapping, fn: Callable[[Path], dict], deps: Sequence[Stage] = ()) -> Stage:
        """Runs ``fn(path) -> summary`` unless the stage is finished; returns the stage.

        A folder left by an interrupted run of the same stage is cleared first, since
        its outputs may be partial (stages that resume internally, such as teacher
        banks, keep their own resumable files outside it or handle this themselves).
        """
        stage = self.stage(name, config, deps)
        self.stages[name] = stage
        if stage.done:
            self.timings[name] = 0.0
            self.log(f"[{name}] reusing {stage.path.name} (ran in {stage.seconds:.1f} s)")
            return stage
        stage.path.mkdir(parents=True, exist_ok=True)
        start = time.perf_counter()
        self.log(f"[{name}] running -> {stage.path.name}")
        summary = fn(stage.path)
        seconds = time.perf_counter() - start
        atomic_write_json(stage.path / "stage.json", {
            "name": name, "config": stage.config, "deps": stage.deps, "summary": _canonical(summary or {}),
            "seconds": seconds, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        })
        self.timings[name] = seconds
        self.log(f"[{name}] done in {seconds:.1f} s")
        return stage

    def stage_seconds(self) -> dict[str, float]:
        """Wall-clock seconds of every stage run through this store, as recorded when it ran."""
        return {name: stage.seconds for name, stage in self.stages.items() if stage.done}

    def peak_memory_mb(self) -> float | None:
        """The largest process peak RSS recorded when this store's stages finished (``None`` if unknown)."""
        peaks = []
        for stage in self.stages.values():
            if stage.done:
                peak = json.loads((stage.path / "stage.json").read_text()).get("peak_rss_mb")
                if peak is not None:
                    peaks.append(float(peak))
        return max(peaks) if peaks else None

    def clear(self, stage: Stage) -> None:
        """Removes a stage's folder (forces it to run again)."""
        shutil.rmtree(stage.path, ignore_errors=True)
