"""Independent cached stages run side by side in forked worker processes ("lanes").

A stage's outputs are a function of its settings and inputs only (every stage seeds
its own randomness, :meth:`~rfd_torchrl.pipeline.store.StageStore.run`), so stages that
do not depend on each other may run in any order, and in parallel. :class:`StageLanes`
does that with the stage functions the recipes already call: ``submit(name, thunk,
after=[...])`` registers a zero-argument callable that runs one stage function
(``lambda: stage_student(store, ...)``); a worker process, forked once the stages in
``after`` have finished, runs it (the stage computes and writes its folder and
``stage.json``); :meth:`StageFuture.result` then calls the thunk again in the main
process, where the stage is a cache hit and returns its :class:`Stage`. With
``workers=1`` every thunk simply runs where it is submitted, exactly the sequential job.

Why processes with one thread each: on the 2-core machine of ``docs/main_job.md`` a
training step of the embedded backbone takes as long with 2 threads as with 1 (87 vs
80 ms) and a large velocity batch is only 1.35x faster, while two one-thread processes
run side by side at full speed each. One thread per worker is also required: forking
after the parent has used GNU OpenMP (PyTorch's CPU wheels) and then running
multi-threaded kernels in the child hangs (reproduced here; the same reason PyTorch's
``DataLoader`` workers run with one thread).

Under ``torchrun`` (``spread=True``; the lanes have no workers) every rank runs the same
stages in the same order, and a stage submitted with ``units`` (the ranks sharding it
could keep busy: a closed loop's waves, an alignment's samplers) is deferred until
something needs it. Then the deferred stages whose inputs are finished run as a
*level*: those with ``units >= world size`` (and a lone other one) one after another,
each sharded over every rank, and the others *spread*: each rank claims the next unclaimed one (a file created
exclusively on the shared filesystem), runs it alone on its own device
(:func:`~rfd_torchrl.utils.distributed.alone`: it writes that stage itself) and claims
again until none is left, so independent stages that would leave ranks idle when
sharded keep every rank busy. Their outcomes are those of one process either way (a
stage's outputs depend on its settings and inputs only); ``stage.json`` records the
ranks each stage ran on.

What a worker prints (progress bars included) goes to ``log_dir/<name>.log``; a
failing worker's traceback is printed in its log and raised in the main process with the log's tail. The
memory of the main process and its live workers is sampled while they run (the sum of
their proportional set sizes, so pages shared copy-on-write count once) and reported by
:attr:`StageLanes.peak_rss_mb`.
"""
from __future__ import annotations

import contextlib
import multiprocessing
import os
import shutil
import signal
import sys
import time
import traceback
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import torch

from rfd_torchrl.utils.checks import check_int
from rfd_torchrl.utils.distributed import alone, gather_objects, group_rank, rank0_value, world

__all__ = ["StageLanes", "StageFuture"]

_PENDING, _RUNNING, _DONE = "pending", "running", "done"


@dataclass(eq=False)
class StageFuture:
    """A stage submitted to :class:`StageLanes`; :meth:`result` returns what its thunk returns.

    Example (one lane: the thunk runs at submission):
        >>> lanes = StageLanes(workers=1, log=lambda msg: None)
        >>> future = lanes.submit("answer", lambda: 42)
        >>> future.done, future.result()
        (True, 42)
    """

    name: str
    thunk: Callable[[], Any]
    after: tuple["StageFuture", ...]
    priority: float
    order: int
    lanes: "StageLanes" = field(repr=False)
    units: int | None = None
    state: str = _PENDING
    process: Any = field(default=None, repr=False)
    started: float = 0.0
    probed: bool = False
    _value: Any = field(default=None, repr=False)
    _has_value: bool = False

    @property
    def done(self) -> bool:
        """Whether the stage has finished (in a worker or here)."""
        return self.state == _DONE

    def _finish(self, value: Any) -> None:
        """Marks the stage finished with ``value`` (what its thunk returned in this process)."""
        self._value, self._has_value, self.state = value, True, _DONE

    def result(self) -> Any:
        """Waits for the stage (running ready stages meanwhile) and returns its thunk's value, computed here.

        The thunk runs again in this process once the worker has finished, so it must be
        a cached stage call (a cache hit now); its value is kept for later calls.
        """
        if not self._has_value:
            self.lanes._run_until(self)
            if not self._has_value:  # a spread stage's level has already taken its value
                self._value, self._has_value = self.thunk(), True
            self.state = _DONE
        return self._value


class StageLanes:
    """Runs submitted stage thunks in up to ``workers`` forked processes, respecting ``after`` dependencies.

    Ready stages (all of ``after`` finished) start in order of decreasing ``priority``,
    then submission; they start only while the main process waits in
    :meth:`StageFuture.result` or :meth:`wait`, which keeps every worker busy until the
    awaited stage is done. Stages run in workers with one torch thread; the main
    process keeps its own thread count.

    Args:
        workers: number of worker processes (``1``: no worker, thunks run at submission).
        store: the :class:`~rfd_torchrl.pipeline.store.StageStore` (or a list of them,
            e.g. one per task) the thunks run their stages in; given, a thunk whose stages
            are all finished is reused here (:meth:`StageStore.cached_only`) instead of
            starting a worker.
        log_dir: folder of the workers' logs (``<name>.log``).
        log: where the start/finish lines go.
        poll: seconds between checks of the workers (and memory samples).
        spread: under ``torchrun`` (``workers=1``), run the stages submitted with ``units``
            level by level, spread over the ranks where sharding them would leave ranks
            idle (module doc; needs ``log_dir`` on the shared filesystem for the claims).

    Example:
        >>> import tempfile
        >>> from rfd_torchrl.pipeline.store import StageStore
        >>> root = tempfile.mkdtemp()
        >>> store = StageStore(root, log=lambda msg: None)
        >>> with StageLanes(workers=2, log_dir=root + "/logs", log=lambda msg: None) as lanes:
        ...     a = lanes.submit("a", lambda: store.run("a", {}, lambda path: {"x": 1}))
        ...     b = lanes.submit("b", lambda: store.run("b", {}, lambda path: {"y": a.result().summary["x"] + 1}),
        ...                      after=[a])
        ...     b.result().summary
        {'y': 2}
    """

    def __init__(self, workers: int = 1, *, store=None, log_dir: str | Path | None = None,
                 log: Callable[[str], None] = print, poll: float = 0.1, spread: bool = False):
        if not isinstance(workers, int):
            raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
        check_int("workers", workers, 1)
        if workers > 1 and not hasattr(os, "fork"):
            raise ValueError(f"workers={workers} needs os.fork (POSIX); use workers=1 on this platform")
        if workers > 1 and log_dir is None:
            raise ValueError("workers > 1 needs a log_dir for the workers' output")
        if spread and workers > 1:
            raise ValueError(f"spread=True shares stages among torchrun's ranks, which run no workers; got workers={workers}")
        if spread and log_dir is None:
            raise ValueError("spread=True needs a log_dir on the ranks' shared filesystem (its stage claims)")
        self.workers = workers
        self.spread = bool(spread) and world().distributed
        self.store = store
        self.log_dir = None if log_dir is None else Path(log_dir)
        self.log = log
        self.poll = float(poll)
        self.futures: list[StageFuture] = []
        self.peak_rss_mb = _rss_mb(os.getpid()) or 0.0
        self._in_worker = False
        self._main_pid = os.getpid()
        if workers > 1:
            # tqdm's multiprocessing lock, created here once and inherited: a lock created in
            # each worker would be left to the resource tracker when the worker exits.
            from tqdm.auto import tqdm

            tqdm.get_lock()

    # -- public API -------------------------------------------------------------------
    def submit(self, name: str, thunk: Callable[[], Any], *, after: Sequence[StageFuture] = (),
               priority: float = 0.0, units: int | None = None) -> StageFuture:
        """Registers ``thunk`` (one cached stage call) to run once every future in ``after`` is done.

        ``units``: how many ranks sharding the stage keeps busy (its waves, its samplers);
        given, spread lanes defer the stage to its level (class doc), other lanes ignore it.
        """
        if not callable(thunk):
            raise TypeError(f"thunk of stage {name!r} must be callable, got {type(thunk).__name__}")
        after = tuple(after)
        for dep in after:
            if not isinstance(dep, StageFuture) or dep.lanes is not self:
                raise ValueError(f"after= of stage {name!r} must hold futures of these lanes, got {dep!r}")
        if units is not None:
            check_int(f"units of stage {name!r}", units, 1)
        fut = StageFuture(name=name, thunk=thunk, after=after, priority=float(priority), order=len(self.futures),
                          lanes=self, units=units)
        self.futures.append(fut)
        if self._deferred(fut):
            return fut  # runs with its level (_run_levels), when something needs it
        if self.workers == 1:
            fut.result()  # sequential: its dependencies were submitted, and ran, before it
        return fut

    def run_here(self, name: str, thunk: Callable[[], Any], *, after: Sequence[StageFuture] = ()) -> StageFuture:
        """Runs ``thunk`` in this process (with its threads) once ``after`` is done; returns its finished future.

        For stages that gain more from this process's threads than from a worker of their
        own (large batched inference, ``docs/main_job.md``). Workers already running go on
        meanwhile; no new one starts until the thunk returns.
        """
        for dep in after:
            dep.result()
        fut = StageFuture(name=name, thunk=thunk, after=tuple(after), priority=0.0, order=len(self.futures),
                          lanes=self)
        fut._finish(thunk())  # finished before the scheduler sees it: a pending future would be forked into a worker
        self.futures.append(fut)
        return fut

    def wait(self) -> None:
        """Runs every submitted stage to completion."""
        for fut in self.futures:
            if not fut.done:
                self._run_until(fut)

    def close(self) -> None:
        """Stops (SIGTERM) and reaps any worker still running."""
        for fut in self.futures:
            if fut.state == _RUNNING and fut.process is not None:
                fut.process.terminate()
                fut.process.join()
                fut.state = _PENDING

    def __enter__(self) -> "StageLanes":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.wait()
        else:
            self.close()

    # -- scheduling -------------------------------------------------------------------
    def _run_until(self, target: StageFuture) -> None:
        """Makes ``target`` finished: here (sequential), or by running workers until it is."""
        if target.done:
            return
        missing = [d.name for d in target.after if not d.done]
        if self._in_worker:
            raise RuntimeError(f"stage {target.name!r} is not finished in this worker: a stage that needs it "
                               f"must list it in after= (waiting on: {missing or 'nothing'})")
        if self.workers == 1:
            if self.spread and (self._deferred(target) or any(self._deferred(d) for d in target.after)):
                self._run_levels()
                missing = [d.name for d in target.after if not d.done]
            if missing:
                raise RuntimeError(f"stage {target.name!r} needs {missing} first")
            return  # result() runs the thunk here (a spread stage's level has taken its value)
        try:
            while not target.done:
                self._start_ready()
                if target.state == _PENDING and not self._running() and not self._ready():
                    raise RuntimeError(f"stage {target.name!r} can never start: {self._blocked(target)}")
                self._reap()
                self._sample_memory()
                if not target.done:
                    time.sleep(self.poll)
        except BaseException:
            self.close()
            raise

    # -- spread over torchrun's ranks ------------------------------------------------------
    def _deferred(self, fut: StageFuture) -> bool:
        return self.spread and fut.units is not None and not fut.done

    def _run_levels(self) -> None:
        """Runs every deferred stage, level by level (a level: the deferred stages whose inputs are finished)."""
        while True:
            pending = [f for f in self.futures if self._deferred(f)]
            if not pending:
                return
            level = [f for f in pending if all(d.done for d in f.after)]
            if not level:
                raise RuntimeError(f"stages {[f.name for f in pending]} can never start: "
                                   + "; ".join(f"{f.name} waits on {self._blocked(f)}" for f in pending))
            self._run_level(sorted(level, key=lambda f: (-f.priority, f.order)))

    def _run_level(self, level: list[StageFuture]) -> None:
        """Sharded stages together on every rank, then the others spread: claimed one at a time (class doc)."""
        ranks = world().size
        spread = [f for f in level if f.units < ranks]
        if len(spread) < 2:  # a stage alone gains nothing from running alone: sharded, it keeps `units` ranks busy
            spread = []
        for fut in [f for f in level if f not in spread]:  # one after another, each sharded over every rank
            fut._finish(fut.thunk())
        if not spread:
            return
        claims = self.log_dir / "claims" / rank0_value(uuid.uuid4().hex)  # this level's, on every rank
        claims.mkdir(parents=True, exist_ok=True)
        mine = []
        for fut in spread:
            if _claim(claims / fut.name):
                self.log(f"[{fut.name}] on rank {group_rank()[0]} alone")
                with alone():
                    fut.thunk()
                mine.append(fut.name)
        ran = gather_objects(mine)  # every rank has finished its stages
        if world().main:
            shutil.rmtree(claims, ignore_errors=True)
            self.log(f"[spread] {len(spread)} stages over {ranks} ranks: "
                     + "; ".join(f"rank {r} ran {len(names)}" for r, names in enumerate(ran)))
        for fut in spread:  # finished on some rank: a cache hit here, one decision for all ranks
            fut._finish(fut.thunk())

    def _running(self) -> list[StageFuture]:
        return [f for f in self.futures if f.state == _RUNNING]

    def _ready(self) -> list[StageFuture]:
        ready = [f for f in self.futures if f.state == _PENDING and all(d.done for d in f.after)]
        return sorted(ready, key=lambda f: (-f.priority, f.order))

    def _blocked(self, fut: StageFuture) -> str:
        return ", ".join(f"{d.name} ({d.state})" for d in fut.after if not d.done) or "no pending dependency"

    def _start_ready(self) -> None:
        for fut in self._ready():
            if self._reuse(fut):
                continue
            if len(self._running()) < self.workers:
                self._fork(fut)

    def _reuse(self, fut: StageFuture) -> bool:
        """Whether ``fut``'s stages are all finished: then its value is taken here, without a worker."""
        if self.store is None or fut.probed:
            return False
        from rfd_torchrl.pipeline.store import NotCached

        fut.probed = True  # an unfinished stage only finishes by running: probe once
        try:
            with contextlib.ExitStack() as stack:
                for store in self.store if isinstance(self.store, (list, tuple)) else (self.store,):
                    stack.enter_context(store.cached_only())
                fut._value = fut.thunk()
        except NotCached:
            return False
        fut._has_value, fut.state = True, _DONE
        return True

    def _fork(self, fut: StageFuture) -> None:
        self.log_dir.mkdir(parents=True, exist_ok=True)
        log_path = self.log_dir / f"{fut.name}.log"
        sys.stdout.flush()
        sys.stderr.flush()
        # multiprocessing's fork context: the closure is inherited, not pickled, and the worker
        # runs multiprocessing's own start/exit handling (finalizers of the locks it creates).
        proc = multiprocessing.get_context("fork").Process(target=self._worker, args=(fut, log_path),
                                                           name=f"stage-{fut.name}")
        proc.start()
        fut.process, fut.state, fut.started = proc, _RUNNING, time.perf_counter()
        self.log(f"[{fut.name}] running in a worker (log: {log_path})")

    def _worker(self, fut: StageFuture, log_path: Path) -> None:
        """The worker process: dies with the main process, output to the stage's log, one torch thread, the stage."""
        _die_with_parent(self._main_pid)
        fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        # Python-level streams too (they may be replaced objects, e.g. under pytest's capture).
        sys.stdout = open(1, "w", buffering=1, closefd=False)
        sys.stderr = open(2, "w", buffering=1, closefd=False)
        torch.set_num_threads(1)
        self._in_worker = True
        for f in self.futures:  # finished stages are cache hits here; the running ones belong to other workers
            if f.state == _RUNNING:
                f.state = _PENDING
        try:
            fut.thunk()
        except BaseException:
            traceback.print_exc()  # into the log, which the main process quotes
            raise SystemExit(1) from None
        finally:
            sys.stdout.flush()
            sys.stderr.flush()

    def _reap(self) -> None:
        for fut in self._running():
            if fut.process.is_alive():
                continue
            fut.process.join()
            code = fut.process.exitcode
            if code != 0:
                fut.state = _PENDING
                log_path = self.log_dir / f"{fut.name}.log"
                raise RuntimeError(f"stage {fut.name!r} failed in its worker (exit code {code}); log {log_path}:\n"
                                   f"{_tail(log_path)}")
            fut.state = _DONE
            self.log(f"[{fut.name}] worker finished in {time.perf_counter() - fut.started:.1f} s")

    def _sample_memory(self) -> None:
        pids = [os.getpid()] + [f.process.pid for f in self._running()]
        total = sum(_rss_mb(pid) or 0.0 for pid in pids)
        self.peak_rss_mb = max(self.peak_rss_mb, total)


def _claim(path: Path) -> bool:
    """Whether this rank is the first to claim ``path`` (created exclusively; it holds the claiming rank)."""
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    os.write(fd, f"{group_rank()[0]}\n".encode())
    os.close(fd)
    return True


def _die_with_parent(parent: int) -> None:
    """Asks Linux to SIGKILL this process when its parent dies (``prctl(PR_SET_PDEATHSIG)``; no-op elsewhere).

    A killed job must not leave workers behind that go on writing a stage the resumed
    job is about to run again.
    """
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # 1 = PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - not Linux (no prctl): the workers then outlive a killed job
        return
    if os.getppid() != parent:  # the parent died before the request took effect
        os._exit(1)


def _rss_mb(pid: int) -> float | None:
    """Memory of a process in MiB: its proportional set size (shared pages split between their users), else RSS.

    Linux ``/proc/<pid>/smaps_rollup`` (``Pss``), then ``/proc/<pid>/status`` (``VmRSS``);
    ``None`` where neither exists.
    """
    for path, field_name in ((f"/proc/{pid}/smaps_rollup", "Pss:"), (f"/proc/{pid}/status", "VmRSS:")):
        try:
            with open(path) as f:
                for line in f:
                    if line.startswith(field_name):
                        return int(line.split()[1]) / 1024
        except OSError:
            continue
    return None


def _tail(path: Path, lines: int = 25) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"
