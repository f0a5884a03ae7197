"""Stages side by side in worker processes: same outputs as the sequential job, dependencies respected."""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from rfd_torchrl.pipeline.lanes import StageLanes
from rfd_torchrl.pipeline.store import StageStore


def _noise_stage(store: StageStore, name: str, n: int = 5, deps=()):
    """A stage whose output is global-RNG noise (seeded by the store) plus its inputs' outputs."""

    def run(path):
        base = sum(float(torch.load(d.path / "x.pt").sum()) for d in deps)
        x = torch.rand(n, dtype=torch.float64) + base
        torch.save(x, path / "x.pt")
        return {"sum": float(x.sum())}

    return store.run(name, {"n": n}, run, deps=list(deps))


def _graph(store: StageStore, lanes: StageLanes):
    a = lanes.submit("a", lambda: _noise_stage(store, "a"))
    b = lanes.submit("b", lambda: _noise_stage(store, "b", 3))
    c = lanes.submit("c", lambda: _noise_stage(store, "c", deps=[a.result(), b.result()]), after=[a, b])
    return {name: f.result() for name, f in zip("abc", (a, b, c))}


def test_two_workers_give_the_sequential_outputs(tmp_path):
    quiet = dict(log=lambda msg: None)
    seq = _graph(StageStore(tmp_path / "seq", **quiet), StageLanes(1, **quiet))
    par_lanes = StageLanes(2, log_dir=tmp_path / "logs", **quiet)
    par = _graph(StageStore(tmp_path / "par", **quiet), par_lanes)
    for name in "abc":
        assert par[name].done and par[name].key == seq[name].key
        assert torch.equal(torch.load(par[name].path / "x.pt"), torch.load(seq[name].path / "x.pt"))
    # c read the outputs of a and b, written by other workers before it started.
    upstream = sum(float(torch.load(seq[n].path / "x.pt").sum()) for n in "ab")
    assert par["c"].summary["sum"] > 5 * upstream
    assert (tmp_path / "logs" / "c.log").exists()
    assert par_lanes.peak_rss_mb > 0


def test_finished_stages_are_reused_without_a_worker(tmp_path):
    store = StageStore(tmp_path / "s", log=lambda msg: None)
    first = _graph(store, StageLanes(2, store=store, log_dir=tmp_path / "logs", log=lambda msg: None))
    messages = []
    again = _graph(store, StageLanes(2, store=store, log_dir=tmp_path / "logs", log=messages.append))
    assert messages == [] and {n: s.key for n, s in again.items()} == {n: s.key for n, s in first.items()}
    # Without the store the lanes cannot tell, and start a worker that finds the cache.
    messages.clear()
    _graph(store, StageLanes(2, log_dir=tmp_path / "logs", log=messages.append))
    assert sum("running in a worker" in m for m in messages) == 3


def test_workers_overlap_in_time_and_start_by_priority(tmp_path):
    store = StageStore(tmp_path / "s", log=lambda msg: None)
    messages = []
    lanes = StageLanes(2, log_dir=tmp_path / "logs", log=messages.append, poll=0.02)

    def sleeper(name):
        def run(path):
            t0 = time.time()
            time.sleep(0.6)
            return {"start": t0, "end": time.time()}

        return lambda: store.run(name, {}, run)

    futures = [lanes.submit(name, sleeper(name), priority=p) for name, p in (("low", 0), ("high", 2), ("mid", 1))]
    lanes.wait()
    started = [m.split("]")[0][1:] for m in messages if "running in a worker" in m]
    assert started == ["high", "mid", "low"]
    spans = {f.name: f.result().summary for f in futures}
    # high and mid ran at the same time, low after one of them had finished.
    assert spans["mid"]["start"] < spans["high"]["end"] and spans["high"]["start"] < spans["mid"]["end"]
    assert spans["low"]["start"] >= min(spans["high"]["end"], spans["mid"]["end"]) - 0.05


def test_a_failing_worker_raises_with_its_log(tmp_path):
    store = StageStore(tmp_path / "s", log=lambda msg: None)
    lanes = StageLanes(2, log_dir=tmp_path / "logs", log=lambda msg: None)

    def boom(path):
        raise ValueError("bad stage input 1234")

    fut = lanes.submit("broken", lambda: store.run("broken", {}, boom))
    with pytest.raises(RuntimeError, match="bad stage input 1234"):
        fut.result()
    assert not store.stage("broken", {}).done


def test_an_undeclared_dependency_fails_instead_of_running_twice(tmp_path):
    store = StageStore(tmp_path / "s", log=lambda msg: None)
    lanes = StageLanes(2, log_dir=tmp_path / "logs", log=lambda msg: None, poll=0.02)

    def slow(path):
        time.sleep(0.5)
        return {}

    a = lanes.submit("a", lambda: store.run("a", {}, slow))
    b = lanes.submit("b", lambda: store.run("b", {"a": a.result().key}, lambda path: {}))  # no after=[a]
    with pytest.raises(RuntimeError, match="must list it in after="):
        b.result()
    lanes.close()


def test_sequential_lanes_run_at_submission(tmp_path):
    store = StageStore(tmp_path / "s", log=lambda msg: None)
    lanes = StageLanes(1)
    fut = lanes.submit("a", lambda: _noise_stage(store, "a"))
    assert fut.done and json.loads((fut.result().path / "stage.json").read_text())["name"] == "a"


@pytest.mark.parametrize("workers", [0, -1, 1.5, True])
def test_bad_worker_counts_are_refused(workers):
    with pytest.raises(ValueError, match=repr(workers)):
        StageLanes(workers)


def test_workers_need_a_log_dir():
    with pytest.raises(ValueError, match="log_dir"):
        StageLanes(2)


def test_run_here_runs_in_this_process_while_workers_go_on(tmp_path):
    """``run_here`` with workers: the thunk runs in the main process (its threads), after its dependency."""
    import os

    store = StageStore(tmp_path / "s", log=lambda msg: None)
    with StageLanes(workers=2, store=store, log_dir=tmp_path / "logs", log=lambda msg: None) as lanes:
        a = lanes.submit("a", lambda: store.run("a", {}, lambda path: {"pid": os.getpid()}))
        here = lanes.run_here("b", lambda: store.run("b", {}, lambda path: {
            "pid": os.getpid(), "a": a.result().summary["pid"]}), after=[a])
        assert here.done
    assert here.result().summary["pid"] == os.getpid() != here.result().summary["a"]  # a ran in a worker
    assert not (tmp_path / "logs" / "b.log").exists()


def test_spread_lanes_in_one_process_run_at_submission(tmp_path):
    """Outside torchrun a stage's ``units`` change nothing: it runs at submission, alone writes nothing else."""
    store = StageStore(tmp_path / "s", log=lambda msg: None)
    lanes = StageLanes(1, log_dir=tmp_path / "logs", spread=True)
    assert not lanes.spread  # one process: nothing to spread
    fut = lanes.submit("a", lambda: _noise_stage(store, "a"), units=1)
    assert fut.done and "ranks" not in json.loads((fut.result().path / "stage.json").read_text())
    assert not (tmp_path / "logs").exists()  # no claims
    with pytest.raises(ValueError, match="units of stage 'b'.*0"):
        lanes.submit("b", lambda: None, units=0)


def test_spread_lanes_need_one_process_per_rank_and_a_log_dir(tmp_path):
    with pytest.raises(ValueError, match="workers=2"):
        StageLanes(2, log_dir=tmp_path, spread=True)
    with pytest.raises(ValueError, match="log_dir"):
        StageLanes(1, spread=True)


def _running(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie waiting to be reaped does not count)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            return not any(line.startswith("State:") and "Z" in line.split()[1] for line in f)
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux-only")
def test_killing_the_main_process_kills_its_workers(tmp_path):
    pid_file = tmp_path / "worker.pid"
    script = f"""
import os, time
from rfd_torchrl.pipeline.lanes import StageLanes
lanes = StageLanes(2, log_dir={str(tmp_path / 'logs')!r}, log=lambda msg: None)
def long():
    open({str(pid_file)!r}, "w").write(str(os.getpid()))
    time.sleep(120)
lanes.submit("long", long).result()
"""
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=Path(__file__).resolve().parents[1])
    try:
        deadline = time.time() + 60
        while not (pid_file.exists() and pid_file.read_text()) and time.time() < deadline:
            time.sleep(0.05)
        worker = int(pid_file.read_text())
        assert _running(worker)
    finally:
        proc.kill()
        proc.wait()
    deadline = time.time() + 10
    while _running(worker) and time.time() < deadline:
        time.sleep(0.05)
    assert not _running(worker), f"worker {worker} outlived its killed parent"
