"""The data-parallel job of ``tests/test_distributed.py``: run it under ``torchrun`` (or alone, as the reference).

    python -m torch.distributed.run --standalone --nproc_per_node 2 tests/ddp_job.py OUT [KILL_AT]

On every rank: (1) the base policy trained directly with
:func:`~rfd_torchrl.training.fit.fit_base_policy`, its weights saved per rank
(``OUT/direct_rank{r}.pt``); (2) the cached stages of the main job that train or build
banks (demonstrations, base policy, teacher banks, RFD student, resolver) in
``OUT/stages``; rank 1 starts 3 s late (it must still take part in every stage rank 0
runs). With ``KILL_AT = k``, rank 0 kills itself (SIGKILL) after the base policy
stage's ``k``-th update, once a checkpoint has been written; a second run resumes it.

Then two closed-loop stages sharded over the ranks (the VLA at ``K = 1`` and RFD+PR at
``K = 4``, 8 episodes in waves of 3: waves 0 and 2 on rank 0, wave 1 on rank 1). With
``KILL_AT = wave``, rank 1 kills itself right after writing its first wave of the first
closed-loop stage; a second run resumes that stage from the waves on disk. Last, two alignment
stages (demonstration and rollout states, 20 states in blocks of 16), their five samplers
shared out among the ranks. Then spread lanes: three one-wave closed loops at d = 2, each
run by one rank alone (claimed), and the latency stage, its three measurements shared out.
"""
from __future__ import annotations

import dataclasses
import os
import signal
import sys
import time
from pathlib import Path

import torch

from rfd_torchrl.eval import closed_loop as closed_loop_module
from rfd_torchrl.pipeline.lanes import StageLanes
from rfd_torchrl.pipeline.stages import (load_demonstrations, load_policy, load_resolver, stage_alignment,
                                         stage_banks, stage_base_policy, stage_closed_loop, stage_demonstrations,
                                         stage_latency, stage_resolver, stage_student)
from rfd_torchrl.pipeline.store import StageStore
from rfd_torchrl.tasks.embedded import embedded_task
from rfd_torchrl.training.fit import TrainSettings, fit_base_policy
from rfd_torchrl.training import trainer as trainer_module
from rfd_torchrl.utils.distributed import init_distributed, world
from rfd_torchrl.utils.io import atomic_save

TASK = embedded_task({"events": True}, {"width": 16, "depth": 1, "patch": 5}, horizon=10)
BASE = {"steps": 12, "batch_size": 16, "lr": 1e-3, "warmup_steps": 2, "checkpoint_every": 5}
STUDENT = {"steps": 6, "batch_size": 16, "lr": 5e-4, "warmup_steps": 1}
RESOLVER = {"steps": 6, "batch_size": 16, "lr": 3e-4, "warmup_steps": 1, "hidden": [16]}


#: Closed-loop settings: 8 episodes in waves of at most 3 envs (3 waves: two on rank 0, one on rank 1).
WAVES_TASK = dataclasses.replace(TASK, max_envs=3)
CLOSED_LOOP = {"episodes": 8, "s": 5, "horizon": 10, "num_steps": 2, "seed": 0}


def run(out: Path, kill_at: int | str | None = None) -> dict:
    """The job's stages in ``out / "stages"`` (the single-process reference calls this directly)."""
    torch.set_num_threads(1)
    where = world()
    if where.rank == 1:  # late: rank 0 finishes the demonstrations before rank 1 asks whether they are done
        time.sleep(3)
    store = StageStore(out / "stages", log=print if where.main else (lambda msg: None))
    demos = stage_demonstrations(store, TASK, episodes=4, num_envs=4, seed=0, progress=False)
    direct = out / f"direct_rank{where.rank}.pt"
    if where.distributed and not direct.exists():
        torch.manual_seed(0)
        policy, _ = fit_base_policy(TASK.make_policy(), load_demonstrations(demos), TrainSettings(**BASE), seed=0,
                                    progress=False, event_key=TASK.event_key)
        atomic_save(direct, policy.state_dict())  # every rank its own file
    if isinstance(kill_at, int) and where.main:
        _kill_after(kill_at)
    vla = stage_base_policy(store, TASK, demos, BASE, seed=0, progress=False)
    banks = stage_banks(store, TASK, demos, vla, rfd_samples=2, resolver_samples=4, resolver_observations=16,
                        num_steps=2, batch_size=8, seed=0, progress=False)
    rfd = stage_student(store, TASK, "rfd", demos, vla, banks, STUDENT, d_max=3, seed=0, progress=False)
    resolver = stage_resolver(store, TASK, demos, vla, banks, RESOLVER, s=5, seed=0, progress=False)
    trained = {"demos": demos, "base": vla, "banks": banks, "rfd": rfd, "resolver": resolver}
    if kill_at == "wave" and where.rank == 1:
        _kill_after_first_wave()
    return {**trained, **evaluations(store, trained)}


def alignments(store: StageStore, trained: dict, policies: dict) -> dict:
    """The alignment stages at d = 3 on demonstration and rollout states (samplers shared out among the ranks)."""
    vla, rfd, resolver = trained["base"], trained["rfd"], trained["resolver"]
    demos = trained["demos"]
    return {f"alignment_{split}": stage_alignment(store, TASK, policies, [vla, rfd, resolver], demos, split=split,
                                                  delay=3, methods=["naive", "rtc", "rfd"], num_states=20,
                                                  num_samples=8, k=2, s=5, horizon=10, num_steps=2, seed=0,
                                                  keep_samples=4, progress=False)
            for split in ("demo", "rollout")}


def load_models(trained: dict) -> dict:
    """The VLA and the RFD student of the trained stages (loaded once for every evaluation stage)."""
    return {"vla": load_policy(TASK, trained["base"]), "rfd": load_policy(TASK, trained["rfd"])}


def evaluations(store: StageStore, trained: dict) -> dict:
    """The closed-loop, alignment and spread stages with the trained stages' models."""
    policies = load_models(trained)
    return {**closed_loops(store, trained, policies), **alignments(store, trained, policies),
            **spread_stages(store, trained, policies)}


def spread_stages(store: StageStore, trained: dict, policies: dict) -> dict:
    """Three one-wave closed loops at d = 2 (spread lanes: each on one rank) and latency (3 measurements, sharded)."""
    vla, rfd, resolver = trained["base"], trained["rfd"], trained["resolver"]
    resolver_model = load_resolver(TASK, resolver, policies["vla"], s=5, hidden=RESOLVER["hidden"])
    lanes = StageLanes(1, log_dir=store.root / "lanes", spread=True, log=print if world().main else (lambda msg: None))
    loops = {f"one_wave_{method}_K{K}": lanes.submit(
        f"closed_loop_{method}_d2_K{K}", lambda method=method, K=K: stage_closed_loop(
            store, TASK, policies, resolver_model, [vla, rfd, resolver], method=method, delay=2, num_samples=K,
            progress=False, **CLOSED_LOOP), units=1) for method, K in (("rtc", 1), ("rfd", 1), ("naive", 2))}
    latency = lanes.submit("latency", lambda: stage_latency(
        store, TASK, policies, resolver_model, [vla, rfd, resolver], trained["demos"], method="rfd", ks=[1, 2],
        delay=3, s=5, horizon=10, num_steps=2, repeats=2, warmup=0, seed=0), after=list(loops.values()), units=3)
    return {**{name: f.result() for name, f in loops.items()}, "latency": latency.result()}


def closed_loops(store: StageStore, trained: dict, policies: dict) -> dict:
    """The closed-loop stages (sharded over the ranks, if any) with the trained stages' models."""
    vla, rfd, resolver = trained["base"], trained["rfd"], trained["resolver"]
    resolver_model = load_resolver(TASK, resolver, policies["vla"], s=5, hidden=RESOLVER["hidden"])
    return {f"{method}_K{K}": stage_closed_loop(store, WAVES_TASK, policies, resolver_model, [vla, rfd, resolver],
                                                method=method, delay=3, num_samples=K, progress=False, **CLOSED_LOOP)
            for method, K in (("naive", 1), ("rfd", 4))}


def _kill_after(updates: int) -> None:
    """SIGKILL this process right after its ``updates``-th optimiser update (a crash, not a clean stop)."""
    step = trainer_module.LossSumStepper.step
    count = [0]

    def killing_step(self, trainer, sub_batch):
        out = step(self, trainer, sub_batch)
        count[0] += 1
        if count[0] == updates:
            os.kill(os.getpid(), signal.SIGKILL)
        return out

    trainer_module.LossSumStepper.step = killing_step


def _kill_after_first_wave() -> None:
    """SIGKILL this process right after it has written its first wave of a closed-loop stage."""
    save = closed_loop_module.atomic_save

    def killing_save(path, obj):
        out = save(path, obj)
        os.kill(os.getpid(), signal.SIGKILL)
        return out

    closed_loop_module.atomic_save = killing_save


if __name__ == "__main__":
    init_distributed("gloo")
    arg = sys.argv[2] if len(sys.argv) > 2 else None
    run(Path(sys.argv[1]), arg if arg in (None, "wave") else int(arg))
