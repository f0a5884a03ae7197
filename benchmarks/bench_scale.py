"""Scaling past one process, measured side by side in one run: evaluation workers and data-parallel ranks.

1. **Evaluation** on robosuite Lift: :func:`~rfd_torchrl.eval.closed_loop.evaluate` of a
   fixed chunk policy (:func:`~rfd_torchrl.envs.testing.lift_servo`, ``d = 2``, ``s = 5``)
   over ``--episodes`` episodes with the envs simulated by 1 and by 2 TorchRL
   ``ParallelEnv`` workers (:meth:`~rfd_torchrl.pipeline.task.Task.eval_env`), rounds
   interleaved; throughput in simulated control steps per second, and a check that both
   gave the same per-episode outcomes.
2. **Training**: the robomimic recipe's backbone (``MixerFlowPolicy`` w64 d3 p5, H = 50,
   global batch 256, flow matching through the library's TorchRL trainer) for ``--steps``
   updates in one process (one thread) and under ``torchrun --nproc_per_node 2`` (gloo,
   one thread per rank, 128 rows each); throughput in updates per second.

    python benchmarks/bench_scale.py                 # about 4 minutes here
    python benchmarks/bench_scale.py --episodes 32 --steps 300

Writes ``outputs/bench_scale.json`` (with the library versions) and prints the ratios.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]

TRAIN = r"""
import sys, time, torch
torch.set_num_threads(1)
from tensordict import TensorDict
from rfd_torchrl.models import MixerFlowPolicy
from rfd_torchrl.objectives import FlowMatchingLoss
from rfd_torchrl.utils.distributed import init_distributed, is_main
from rfd_torchrl.utils.trainer import make_trainer
init_distributed("gloo")
steps = int(sys.argv[1])
torch.manual_seed(0)
obs, chunks = torch.randn(4096, 33), torch.randn(4096, 50, 7)
gen = torch.Generator().manual_seed(0)
def batch(step):
    i = torch.randint(0, 4096, (256,), generator=gen)
    return TensorDict({"observation": obs[i], ("vla_action", "chunk"): chunks[i]}, [256])
loss = FlowMatchingLoss(MixerFlowPolicy(obs_dim=33, action_dim=7, horizon=50, width=64, depth=3, patch=5, time_dim=16))
make_trainer(loss, batch, steps=10, progress=False, generators=[gen]).train()  # warm-up
trainer = make_trainer(loss, batch, steps=steps, progress=False, generators=[gen])
t0 = time.perf_counter(); trainer.train(); seconds = time.perf_counter() - t0
if is_main():
    print("SECONDS", seconds)
"""


def _train_seconds(steps: int, ranks: int) -> float:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-c", TRAIN, str(steps)]
    if ranks > 1:
        script = ROOT / "outputs" / "_bench_scale_train.py"
        script.parent.mkdir(parents=True, exist_ok=True)
        script.write_text(TRAIN)
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(ranks),
               str(script), str(steps)]
    out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, check=True).stdout
    return float(next(line for line in out.splitlines() if line.startswith("SECONDS")).split()[1])


def _evaluate(task, workers: int, episodes: int) -> tuple[float, dict]:
    from rfd_torchrl.envs.testing import lift_servo
    from rfd_torchrl.eval.closed_loop import evaluate

    task = dataclasses.replace(task, eval_workers=workers)
    t0 = time.perf_counter()
    result = evaluate(lambda n: task.eval_env(n, 0), lift_servo, episodes=episodes, delay=2, s=5, H=10, seed=0,
                      progress=False, batch_size=task.max_envs)
    return time.perf_counter() - t0, result.per_episode


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--max-steps", type=int, default=100)
    parser.add_argument("--steps", type=int, default=150, help="training updates per measurement")
    args = parser.parse_args()
    torch.set_num_threads(1)
    from rfd_torchrl.pipeline.task import robosuite_task
    from rfd_torchrl.utils.io import atomic_write_json
    from rfd_torchrl.utils.versions import library_versions

    task = robosuite_task("Lift", {"events": True}, {"width": 8, "depth": 1, "patch": 5}, horizon=10,
                          max_steps=args.max_steps, miss_width=0.03, max_envs=16)
    eval_s: dict[int, list[float]] = {1: [], 2: []}
    outcomes = {}
    for _ in range(args.rounds):
        for w in (1, 2):
            seconds, per_episode = _evaluate(task, w, args.episodes)
            eval_s[w].append(seconds)
            outcomes[w] = per_episode
    same = all(torch.equal(outcomes[1][k], outcomes[2][k]) for k in outcomes[1])
    sim_steps = int(outcomes[1]["length"].sum())
    train_s: dict[int, list[float]] = {1: [], 2: []}
    for _ in range(args.rounds):
        for r in (1, 2):
            train_s[r].append(_train_seconds(args.steps, r))
    best = {k: min(v) for k, v in eval_s.items()}
    best_train = {k: min(v) for k, v in train_s.items()}
    result = {
        "evaluation": {"task": "Lift", "episodes": args.episodes, "max_steps": args.max_steps,
                       "simulated_steps": sim_steps, "seconds": eval_s, "same_outcomes": same,
                       "steps_per_second": {w: sim_steps / s for w, s in best.items()},
                       "speedup_2_workers": best[1] / best[2]},
        "training": {"backbone": "MixerFlowPolicy w64 d3 p5, H=50, obs 33, A=7", "global_batch": 256,
                     "updates": args.steps, "seconds": train_s,
                     "updates_per_second": {r: args.steps / s for r, s in best_train.items()},
                     "speedup_2_ranks": best_train[1] / best_train[2]},
        "cpus": os.cpu_count(), "versions": library_versions(),
    }
    out = ROOT / "outputs" / "bench_scale.json"
    atomic_write_json(out, result)
    print(json.dumps({k: {kk: vv for kk, vv in v.items() if kk != "seconds"} if isinstance(v, dict) else v
                      for k, v in result.items() if k != "versions"}, indent=1))
    print(f"evaluation: {result['evaluation']['speedup_2_workers']:.2f}x with 2 workers (same outcomes: {same}); "
          f"training: {result['training']['speedup_2_ranks']:.2f}x with 2 ranks  -> {out}")


if __name__ == "__main__":
    main()
