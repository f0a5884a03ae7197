"""Resumable, cached stages: a stage runs once per (settings, upstream stages) and is then reused.

A stage's folder is named after a hash of its name, its settings, the keys of the
stages it depends on and :data:`CACHE_VERSION`, so changing one stage's settings reruns
that stage and everything downstream, and nothing else. A stage is finished when its ``stage.json``
exists; that file is written atomically after all the stage's outputs, so an
interrupted run resumes at the first unfinished stage.

A cached result is only correct if it is a function of the stage's settings and
inputs, whichever stages ran before it in the same process. The store therefore runs
every stage inside :func:`seeded` with the stage's own seed (:attr:`Stage.seed`, from
its key): the global torch generators (CPU and CUDA) start from that seed and are
restored afterwards, so a stage neither sees nor leaves behind another stage's draws.
Stages that draw noise should still pass their own ``torch.Generator`` down
(:func:`derive_seed`); the global seeding covers whatever is left (weight
initialisation, library code without a ``generator`` argument).
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import resource
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import torch

from rfd_torchrl.utils.distributed import barrier, group_rank, rank0_value, world
from rfd_torchrl.utils.io import atomic_write_json

__all__ = ["Stage", "StageStore", "NotCached", "derive_seed", "seeded", "CACHE_VERSION"]

#: Part of every stage key: bump it when a change of the code alters what stages compute, so
#: that caches written by the old code are not reused (2: every stage seeds its own randomness).
CACHE_VERSION = 2


def _canonical(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return repr(obj)


def derive_seed(seed: int, *labels: Any) -> int:
    """A seed in ``[0, 2**63)`` derived from ``seed`` and ``labels`` (SHA-256 of their canonical JSON).

    Distinct labels give independent streams (one per stage, method, ``K``...) that do
    not depend on the order in which they are drawn.

    Example:
        >>> derive_seed(0, "closed_loop_rfd_d10_K32") == derive_seed(0, "closed_loop_rfd_d10_K32")
        True
        >>> derive_seed(0, "rfd") != derive_seed(1, "rfd") != derive_seed(0, "rtc")
        True
    """
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise ValueError(f"seed must be an int, got {seed!r}")
    payload = json.dumps([seed, *_canonical(list(labels))], sort_keys=True).encode()
    return int.from_bytes(hashlib.sha256(payload).digest()[:8], "big") >> 1


@contextlib.contextmanager
def seeded(seed: int) -> Iterator[None]:
    """Runs a block with the global torch generators seeded with ``seed``, restoring them afterwards.

    ``torch.random.fork_rng`` saves the CPU generator (and every CUDA device's, when
    CUDA is available); ``torch.manual_seed(seed)`` seeds them all. Draws inside the
    block are then the same whatever ran before it, and draws after it are unaffected.

    Example:
        >>> with seeded(3):
        ...     a = torch.rand(2)
        >>> before = torch.random.get_rng_state()
        >>> with seeded(3):
        ...     b = torch.rand(2)
        >>> torch.equal(a, b), torch.equal(before, torch.random.get_rng_state())
        (True, True)
    """
    devices = list(range(torch.cuda.device_count())) if torch.cuda.is_available() else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        yield


class NotCached(LookupError):
    """Raised by :meth:`StageStore.run` inside :meth:`StageStore.cached_only` for a stage that has not finished.

    Example:
        >>> import tempfile
        >>> store = StageStore(tempfile.mkdtemp(), log=lambda msg: None)
        >>> with store.cached_only():
        ...     try:
        ...         store.run("train", {"steps": 10}, lambda path: {})
        ...     except NotCached:
        ...         print("not finished yet")
        not finished yet
    """


@dataclass
class Stage:
    """One stage: its folder, settings, upstream keys and (once finished) its summary.

    Example:
        >>> import tempfile
        >>> store = StageStore(tempfile.mkdtemp(), log=lambda msg: None)
        >>> data = store.run("data", {"n": 3}, lambda path: {"rows": 3})
        >>> model = store.run("model", {"lr": 0.1}, lambda path: {"loss": 0.5}, deps=[data])
        >>> model.done, model.summary, model.deps == [data.key], model.seed == int(model.key, 16)
        (True, {'loss': 0.5}, True, True)
    """

    name: str
    key: str
    path: Path
    config: dict
    deps: list[str] = field(default_factory=list)

    @property
    def done(self) -> bool:
        """Whether the stage finished (its ``stage.json`` exists)."""
        return (self.path / "stage.json").exists()

    @property
    def seed(self) -> int:
        """The stage's own seed, from its key: a function of its name, settings and upstream stages."""
        return int(self.key, 16)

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


def _ranks(collective: bool) -> dict:
    """``{"ranks": [...]}``: the ranks of the process group that ran a stage (nothing outside one)."""
    rank, size = group_rank()
    if size == 1:
        return {}
    if not world().distributed:  # alone (a spread stage, StageLanes)
        return {"ranks": [rank]}
    return {"ranks": list(range(size)) if collective else [0]}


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
        self._cached_only = False

    @contextlib.contextmanager
    def cached_only(self) -> Iterator[None]:
        """Within the block, :meth:`run` returns finished stages and raises :class:`NotCached` for the others.

        :class:`~rfd_torchrl.pipeline.lanes.StageLanes` calls a stage function this way
        first, so that a finished stage is reused here instead of in a worker process.

        Example:
            >>> import tempfile
            >>> store = StageStore(tempfile.mkdtemp(), log=lambda msg: None)
            >>> with store.cached_only():
            ...     try:
            ...         store.run("a", {}, lambda path: {})
            ...     except NotCached as missing:
            ...         print(missing)
            a
        """
        previous, self._cached_only = self._cached_only, True
        try:
            yield
        finally:
            self._cached_only = previous

    def stage(self, name: str, config: Mapping, deps: Sequence[Stage] = ()) -> Stage:
        """The stage ``name`` for these settings and upstream stages (finished or not)."""
        cfg = _canonical(config)
        dep_keys = [d.key for d in deps]
        payload = {"name": name, "config": cfg, "deps": dep_keys, "version": CACHE_VERSION}
        digest = hashlib.sha256(json.dumps(payload, sort_keys=True).encode())
        key = digest.hexdigest()[:12]
        return Stage(name=name, key=key, path=self.root / f"{name}-{key}", config=cfg, deps=dep_keys)

    def run(self, name: str, config: Mapping, fn: Callable[[Path], dict], deps: Sequence[Stage] = (), *,
            collective: bool = False) -> Stage:
        """Runs ``fn(path) -> summary`` unless the stage is finished; returns the stage.

        Several ranks (``torch.distributed``, e.g. under ``torchrun``): a ``collective`` stage
        (data-parallel training) runs ``fn`` on every rank, which must write its outputs on
        rank 0 only (:func:`~rfd_torchrl.utils.distributed.is_main`); any other stage runs on
        rank 0 alone. Either way rank 0 alone writes ``stage.json`` and every rank returns
        once it is written, so the stage is finished for all of them.

        ``fn`` runs inside :func:`seeded` with :attr:`Stage.seed`, so its results do not
        depend on the stages run before it in this process. A folder left by an
        interrupted run of the same stage is reused: outputs are written atomically
        (complete or absent) and a rerun overwrites them; stages that resume
        internally (teacher banks: per-batch completion flags) keep their finished parts.
        """
        stage = self.stage(name, config, deps)
        if self._cached_only and not stage.done:
            raise NotCached(name)
        self.stages[name] = stage
        if rank0_value(stage.done):  # several ranks: rank 0 decides for all
            self.timings[name] = 0.0
            self.log(f"[{name}] reusing {stage.path.name} (ran in {stage.seconds:.1f} s)")
            return stage
        where = world()
        runs_here = where.main or collective
        start = time.perf_counter()
        if runs_here:
            stage.path.mkdir(parents=True, exist_ok=True)
            if where.main:
                self.log(f"[{name}] running -> {stage.path.name}")
            with seeded(stage.seed):
                summary = fn(stage.path)
        seconds = time.perf_counter() - start
        if where.main:
            atomic_write_json(stage.path / "stage.json", {
                "name": name, "config": stage.config, "deps": stage.deps, "summary": _canonical(summary or {}),
                "seconds": seconds, "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                **_ranks(collective),
            })
            self.log(f"[{name}] done in {seconds:.1f} s")
        barrier()  # the other ranks return once rank 0 has written stage.json
        if not stage.done:
            raise RuntimeError(f"stage {name!r}: rank {where.rank} found no stage.json in {str(stage.path)!r} after "
                               "rank 0 finished it (the ranks need one shared filesystem)")
        self.timings[name] = seconds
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
