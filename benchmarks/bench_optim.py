"""The embedded base policy trained with the library's optimiser defaults and with the paper's settings.

    python benchmarks/bench_optim.py [--steps 3000] [--episodes 200] [--threads 1] [--out outputs/bench_optim]

Trains the main job's base policy (``fit_base_policy``, width 64, depth 3, patch 5,
H = 50, batch 256) on the demonstrations of the main job's demonstration stage (256
episodes, seed 0; cached under ``--out``), one optimiser configuration after the other,
from the same initial weights and the same batches:

* ``defaults``: the main job's settings (peak lr 1e-3, 200 warm-up steps) with the
  library's defaults: weight decay 1e-4, clip 5, terminal lr 10% of the peak;
* ``paper, peak 1e-3``: the paper's base-VLA recipe (``OptimConfig.paper_vla``: weight
  decay 1e-10, clip 10) with its warm-up scaled to the step count (1,000 of 60,000
  updates -> 50 of 3,000) and its terminal/peak ratio (2.5e-6 / 1e-4 = 2.5%), at our peak;
* ``paper, peak 1e-4``: the same with the paper's own peak 1e-4 and terminal 2.5e-6.

Reported per run: the held-out flow-matching loss with fixed noise and flow times
(4,096 base-policy examples from 64 held-out episodes recorded with seed 1; the same
examples, noise and times for every run; ``± s.e.`` over 64 groups of 64 examples, and
the paired difference to ``defaults``) and the synchronous closed-loop success
(``rfd_torchrl.eval.closed_loop.evaluate``, VLA at ``o+``, ``--episodes`` episodes,
seed 0, the same initial states for every run) with its 95% Wilson interval.
The measured table is in ``docs/results.md`` (entry of 2026-12-15, optimiser settings).
"""
from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from rfd_torchrl import keys
from rfd_torchrl.data.replay import make_training_buffer
from rfd_torchrl.eval.closed_loop import evaluate
from rfd_torchrl.flow import BetaTime
from rfd_torchrl.objectives import FlowMatchingLoss
from rfd_torchrl.pipeline.methods import make_actor
from rfd_torchrl.pipeline.stages import load_demonstrations, stage_demonstrations
from rfd_torchrl.pipeline.store import StageStore
from rfd_torchrl.tasks.embedded import embedded_task
from rfd_torchrl.training import OptimConfig, TrainSettings, fit_base_policy

H, S = 50, 10
POLICY = {"width": 64, "depth": 3, "patch": 5, "time_dim": 16}


def _configs(steps: int) -> dict[str, TrainSettings]:
    common = dict(steps=steps, batch_size=256)
    warmup = round(1000 * steps / 60_000)  # the paper's 1,000 of 60,000 updates
    paper_hi = OptimConfig.paper_vla(lr=1e-3, final_lr=1e-3 * 2.5e-6 / 1e-4, warmup_steps=warmup)
    paper_lo = OptimConfig.paper_vla(lr=1e-4, warmup_steps=warmup)
    as_settings = lambda c: TrainSettings(**common, lr=c.lr, warmup_steps=c.warmup_steps,  # noqa: E731
                                          weight_decay=c.weight_decay, grad_clip=c.grad_clip,
                                          final_lr_fraction=c.final_lr_fraction)
    return {
        "defaults": TrainSettings(**common, lr=1e-3, warmup_steps=200),
        "paper, peak 1e-3": as_settings(paper_hi),
        "paper, peak 1e-4": as_settings(paper_lo),
    }


def _held_out_batch(demos, n: int = 4096) -> TensorDict:
    td = make_training_buffer(demos, horizon=H, batch_size=n, seed=123).sample()  # the former BaseBatchSampler's batch
    g = torch.Generator().manual_seed(321)
    td.set(keys.FLOW_NOISE, torch.randn(n, H, 2, generator=g))
    td.set(keys.FLOW_TIME, BetaTime()((n,), generator=g))
    return td


def _group_losses(policy, td: TensorDict, group: int = 64) -> torch.Tensor:
    """The loss module's value on consecutive groups of ``group`` examples (their mean and s.e. are reported)."""
    loss = FlowMatchingLoss(policy)
    with torch.no_grad():
        return torch.stack([loss(td[i : i + group])["loss_flow"] for i in range(0, td.shape[0], group)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--episodes", type=int, default=200, help="closed-loop episodes (0 skips)")
    parser.add_argument("--threads", type=int, default=1,
                        help="intra-op threads (1: on a shared 2-core machine, 2 threads ran 10x slower)")
    parser.add_argument("--out", default="outputs/bench_optim")
    parser.add_argument("--only", nargs="*", default=None, help="run only these configurations")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    task = embedded_task({}, POLICY, horizon=H)
    store = StageStore(Path(args.out) / "stages")
    demos = load_demonstrations(stage_demonstrations(store, task, episodes=256, num_envs=128, seed=0, progress=False))
    held = load_demonstrations(stage_demonstrations(store, task, episodes=64, num_envs=64, seed=1, progress=False))
    batch = _held_out_batch(held)
    torch.manual_seed(0)
    init = task.make_policy().state_dict()
    reference = None
    for name, settings in _configs(args.steps).items():
        if args.only and name not in args.only:
            continue
        policy = task.make_policy()
        policy.load_state_dict(init)
        t0 = time.perf_counter()
        policy, _ = fit_base_policy(policy, demos, settings, seed=0, progress=False)
        seconds = time.perf_counter() - t0
        groups = _group_losses(policy, batch)
        reference = groups if reference is None else reference
        diff = groups - reference
        final_lr = settings.lr * settings.final_lr_fraction
        line = (f"{name:<18} wd={settings.weight_decay:<7g} clip={settings.grad_clip:<4g} "
                f"warm-up={settings.warmup_steps:<4d} lr={settings.lr:g}->{final_lr:.3g}  "
                f"held-out loss {groups.mean():.4f} ± {groups.std() / math.sqrt(len(diff)):.4f}  "
                f"(vs defaults {diff.mean():+.4f} ± {diff.std() / math.sqrt(len(diff)):.4f})  train {seconds:.0f} s")
        if args.episodes > 0:
            # The proposals' noise: the global RNG, seeded alike for every run (fit_base_policy leaves
            # the caller's RNG alone), so all runs face the same initial states and noise.
            torch.manual_seed(0)
            actor = make_actor("sync", {"vla": policy}, num_samples=1, s=S)
            with torch.no_grad():
                res = evaluate(task.make_env, actor, episodes=args.episodes, delay=0, s=S, H=H, seed=0, progress=False)
            line += f"  sync success {res.success_rate:.3f} [{res.success_ci[0]:.3f}, {res.success_ci[1]:.3f}]"
        print(line, flush=True)
    print(f"\n{args.steps} steps, batch 256, {args.threads} threads; held-out: 4,096 examples of 64 episodes (seed 1)")


if __name__ == "__main__":
    main()
