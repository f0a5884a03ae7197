"""A main job killed at any stage and resumed gives bit-identical results to an uninterrupted one.

A cache that returns a stage's outputs by its settings' hash is only correct if every
stage seeds all its own randomness (``StageStore.run`` seeds each stage from its own key,
and the stages pass their own generators down). This test runs the main recipe twice in
its tiny size (``size=tiny``, every kind of stage, about a minute on two busy cores):

* straight through, in one process (``workers=1``: the sequential job);
* in four processes with two stage workers each (``workers=2``,
  :class:`~rfd_torchrl.pipeline.lanes.StageLanes`): each of the first three is killed
  with ``SIGKILL`` as soon as it reports its ``n``-th finished stage (so it dies, with its
  workers, inside the next ones: the students' training, the alignment, the closed-loop
  evaluations), and the next one resumes from the cache; the fourth finishes the job.

Then ``results.json`` and every stage's outputs, sequential against killed-and-resumed parallel, (``stage.json`` summaries, tensors such as
``per_episode.pt``, ``alignment.pt`` and policy weights, demonstrations and teacher
banks) must be equal bit for bit, except what measures wall-clock time or memory.
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
#: Stages each killed process finishes before it is killed: 3 (demonstrations, base policy,
#: then the first of the banks and the TT-RTC student) -> killed while the other trains;
#: 3 + 5 = 8 -> among the alignment and closed-loop stages; 8 + 3 = 11 -> in the closed loops.
KILLS = (3, 5, 3)
#: Keys whose values are wall-clock times, memory, the output folder or the worker count, compared by presence only.
VOLATILE = ("timings", "seconds", "out_root", "workers")
VOLATILE_SUFFIXES = ("_seconds", "_ms", "_mb")


def _command(out_root: Path, workers: int) -> list[str]:
    return [sys.executable, "-u", "recipes/rfd_pr.py", "size=tiny", "threads=1", f"workers={workers}",
            "methods.alignment=[rtc,rfd]",
            "methods.closed_loop=[paint,rfd]", f"out_root={out_root}", "progress=false"]


def _run(out_root: Path, kill_after: int | None = None, workers: int = 1) -> list[str]:
    """Runs the job; with ``kill_after = n`` it is killed once it has reported ``n`` finished stages.

    Returns the names of the stages this process finished.
    """
    env = dict(os.environ, HYDRA_FULL_ERROR="1", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(_command(out_root, workers), cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    finished, lines = [], []
    try:
        for line in proc.stdout:
            lines.append(line)
            done = re.match(r"\[(\w+)\] (?:done|worker finished) in", line)
            if done:
                finished.append(done.group(1))
                if kill_after is not None and len(finished) == kill_after:
                    proc.send_signal(signal.SIGKILL)
                    break
        rc = proc.wait(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
    log = "".join(lines)[-4000:]
    if kill_after is None:
        assert rc == 0, log
    else:
        assert rc == -signal.SIGKILL and len(finished) == kill_after, log
    return finished


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    straight_root, resumed_root = tmp_path_factory.mktemp("straight"), tmp_path_factory.mktemp("resumed")
    straight = _run(straight_root)
    resumed = [_run(resumed_root, kill_after=n, workers=2) for n in KILLS] + [_run(resumed_root, workers=2)]
    return straight_root / "default", resumed_root / "default", straight, resumed


def _strip(obj):
    """``obj`` with every volatile entry (:data:`VOLATILE`) replaced by a marker."""
    if isinstance(obj, dict):
        volatile = lambda k: k in VOLATILE or k.endswith(VOLATILE_SUFFIXES)  # noqa: E731
        return {k: "<volatile>" if volatile(k) else _strip(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def _assert_same(a, b, where: str) -> None:
    """Bitwise equality of (nested) saved objects: tensors by dtype, shape and bytes (NaNs included)."""
    assert type(a) is type(b), f"{where}: {type(a).__name__} vs {type(b).__name__}"
    if isinstance(a, torch.Tensor):
        assert (a.dtype, a.shape) == (b.dtype, b.shape), f"{where}: {a.dtype}{tuple(a.shape)} vs {b.dtype}{tuple(b.shape)}"
        same = torch.equal(a.contiguous().view(-1).view(torch.uint8), b.contiguous().view(-1).view(torch.uint8))
        assert same, f"{where}: tensors differ ({(a != b).sum().item()} of {a.numel()} entries)"
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), f"{where}: keys {sorted(a)} vs {sorted(b)}"
        for k in a:
            _assert_same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), f"{where}: lengths {len(a)} vs {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, f"{where}: {a!r} vs {b!r}"


def _outputs(stage: Path) -> list[Path]:
    """A stage folder's files, without the temporary file of an atomic write cut short by a kill."""
    return sorted(p.relative_to(stage.parent) for p in stage.rglob("*")
                  if p.is_file() and not (p.name.startswith(".") and p.name.endswith(".tmp")))


def _load(path: Path):
    if path.suffix == ".pt":
        return torch.load(path, weights_only=False)
    if path.suffix == ".json":
        return _strip(json.loads(path.read_text()))
    return path.read_bytes()


def test_every_stage_ran_once_across_the_killed_processes(runs):
    _, _, straight, resumed = runs
    assert [len(names) for names in resumed[:-1]] == list(KILLS)
    # The stages a process was killed in ran again in the next one; no finished stage ran twice.
    # (A worker may finish in the instant between its parent's kill and its own: the next
    # process then reuses that stage, so it is reported by no process.)
    reported = sum(resumed, [])
    assert len(set(reported)) == len(reported) and set(reported) <= set(straight)
    assert len(reported) >= len(straight) - len(KILLS)
    assert {"closed_loop_paint_d10_K8", "alignment_rollout_d10", "student_ttrtc", "latency"} <= set(straight)
    assert len(straight) == 15


def test_resumed_results_json_is_bit_identical(runs):
    straight, resumed, _, _ = runs
    a, b = (_load(run / "results.json") for run in (straight, resumed))
    _assert_same(a, b, "results.json")
    assert a["closed_loop"]["paint"]["10"]["K8"]["handoffs"] > 0


def test_resumed_stage_outputs_are_bit_identical(runs):
    straight, resumed, _, _ = runs
    stages = sorted(p.name for p in (straight / "stages").iterdir())
    assert stages == sorted(p.name for p in (resumed / "stages").iterdir())
    compared = set()
    for stage in stages:
        files = _outputs(straight / "stages" / stage)
        assert files == _outputs(resumed / "stages" / stage), stage
        for rel in files:
            _assert_same(_load(straight / "stages" / rel), _load(resumed / "stages" / rel), str(rel))
            compared.add(rel.name)
    assert {"stage.json", "policy.pt", "resolver.pt", "alignment.pt", "per_episode.pt"} <= compared
