"""A robosuite Lift closed loop sharded over ranks (``tests/test_distributed.py``); alone, the one-process reference.

    python -m torch.distributed.run --standalone --nproc_per_node 2 tests/sharded_eval_job.py OUT

Six episodes of a fixed servo policy in waves of 3 under a random delay: wave 0 on rank 0,
wave 1 on rank 1 (``evaluate(..., distributed=True)``). Every rank writes the gathered
per-episode outcomes to ``OUT/rank{r}.pt``.
"""
from __future__ import annotations

import sys
from pathlib import Path

import torch

from envs import lift_servo
from rfd_torchrl.delays import DelayDistribution
from rfd_torchrl.envs.delay_strategies import RandomDelay
from rfd_torchrl.eval.closed_loop import evaluate
from rfd_torchrl.tasks.robomimic import robosuite_task
from rfd_torchrl.utils.distributed import init_distributed, world
from rfd_torchrl.utils.io import atomic_save


def outcomes(distributed: bool) -> dict[str, torch.Tensor]:
    """The per-episode outcomes of the six Lift episodes (sharded over the ranks when ``distributed``)."""
    torch.set_num_threads(1)
    task = robosuite_task("Lift", {"events": True}, {"width": 8, "depth": 1, "patch": 5}, horizon=10, max_steps=80,
                          miss_width=0.03)
    with torch.no_grad():
        return evaluate(lambda n: task.eval_env(n, 5), lift_servo, episodes=6, delay=RandomDelay(
            DelayDistribution.uniform(3)), s=5, H=10, seed=5, batch_size=3, progress=False,
            distributed=distributed).per_episode


if __name__ == "__main__":
    init_distributed("gloo")
    atomic_save(Path(sys.argv[1]) / f"rank{world().rank}.pt", outcomes(distributed=True))
