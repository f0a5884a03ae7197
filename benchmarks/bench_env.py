"""Control steps per second of the embedded env with its scripted demonstrator.

Prints a table for batch sizes 64 and 1024 (and any given on the command line),
measured two ways in one run: a plain ``env.step`` loop (demonstrator + step +
``step_mdp``) and ``env.rollout(T, policy=demonstrator, break_when_any_done=False)``
(auto partial resets included). A control step is one env advancing by one step, so
steps/s = batch * iterations / seconds.

Usage: ``python benchmarks/bench_env.py [--steps 300] [--threads 1] [batch ...]``
"""
from __future__ import annotations

import argparse
import time

import torch
from torchrl.envs.utils import step_mdp

from rfd_torchrl.tasks.embedded.demonstrator import EmbeddedDemonstrator
from rfd_torchrl.tasks.embedded.env import EmbeddedEnv, EmbeddedEnvConfig


def step_loop(n: int, steps: int) -> float:
    """Steps/s of ``demonstrator -> env.step -> step_mdp`` (no resets; episodes truncate at max_steps)."""
    env = EmbeddedEnv(EmbeddedEnvConfig(), n, seed=0)
    demo = EmbeddedDemonstrator(env, seed=0)
    td = env.reset()
    for _ in range(10):  # warm-up
        td = step_mdp(env.step(demo(td)))
    start = time.perf_counter()
    for _ in range(steps):
        td = step_mdp(env.step(demo(td)))
    return n * steps / (time.perf_counter() - start)


def rollout(n: int, steps: int) -> float:
    """Steps/s of ``env.rollout`` with the demonstrator and automatic partial resets."""
    env = EmbeddedEnv(EmbeddedEnvConfig(), n, seed=0)
    demo = EmbeddedDemonstrator(env, seed=0)
    env.rollout(10, policy=demo, break_when_any_done=False)  # warm-up
    start = time.perf_counter()
    env.rollout(steps, policy=demo, break_when_any_done=False)
    return n * steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("batch", nargs="*", type=int, default=[64, 1024])
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (0: leave torch's default)")
    args = parser.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    print(f"torch threads: {torch.get_num_threads()}, steps per measurement: {args.steps}")
    print(f"{'batch':>6} | {'step loop steps/s':>18} | {'rollout steps/s':>16} | {'rollout/loop':>12}")
    for n in args.batch:
        a, b = step_loop(n, args.steps), rollout(n, args.steps)
        print(f"{n:>6} | {a:>18,.0f} | {b:>16,.0f} | {b / a:>12.2f}")


if __name__ == "__main__":
    main()
