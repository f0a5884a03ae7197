"""Overhead of the TorchRL-trainer loop (``rfd_torchrl.training.trainer``) against the plain loop ``tests/loop.py``.

    python benchmarks/bench_trainer.py [--steps 10] [--repeats 3] [--tiny-steps 60] [--floor-steps 500]
                                       [--ckpt-saves 2] [--threads 1]

The same loss, batches, optimiser settings and seed for every candidate; each timed call
builds a fresh copy of the initial loss module and trains it from scratch:

* ``train``: the plain loop ``tests/loop.py::train`` (the tests' reference);
* ``trainer``: :func:`rfd_torchrl.training.trainer.make_trainer` ``(...).train()``, no checkpoints;
* ``trainer+ckpt``: the same, writing ``--ckpt-saves`` checkpoints per call into a fresh
  directory (``checkpoint_every = ceil(steps / saves)``: far more often than a real run
  would); the cost of one save is printed under the table.

Three models: the main job's base policy (``MixerFlowPolicy(obs_dim=7, action_dim=2,
horizon=50, width=64, depth=3, patch=5, time_dim=16)``, FlowMatchingLoss, 4 fixed random
batches of 256, ``--steps`` steps per call) and a tiny one (width 16, depth 1, H = 4,
batch 16, ``--tiny-steps``), and a linear regression (``--floor-steps``), whose step is so
cheap that the trainer's fixed per-step cost (hooks, tick, detach) is most of the
difference: the "extra ms/step" column of that row is the overhead floor. Calls are interleaved round-robin (``timing.interleaved``, one warm-up each) so
load drift on the shared machine hits every candidate alike; the ratio is per round
(candidate time / ``train`` time of the same round), reported as median [min, max].
"""
from __future__ import annotations

import argparse
import copy
import statistics
import sys
import tempfile
from pathlib import Path

import torch
from tensordict import TensorDict

from torchrl.objectives import LossModule

from rfd_torchrl.models import MixerFlowPolicy
from rfd_torchrl.objectives import FlowMatchingLoss
from rfd_torchrl.training import OptimConfig, make_trainer
from timing import interleaved

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from loop import train  # noqa: E402  (the plain loop: a test reference, not library API)

CONFIG = OptimConfig(lr=1e-3, warmup_steps=4)


def _candidates(loss0, batches, steps: int, ckpt_every: int) -> dict:
    def run_train():
        loss = copy.deepcopy(loss0)
        torch.manual_seed(0)
        train(loss, lambda step: batches[step % len(batches)], steps=steps, config=CONFIG, progress=False)

    def run_trainer(checkpoint: bool):
        def fn():
            loss = copy.deepcopy(loss0)
            torch.manual_seed(0)
            with tempfile.TemporaryDirectory() as d:
                make_trainer(loss, lambda step: batches[step % len(batches)], steps=steps, config=CONFIG, progress=False,
                             checkpoint_dir=d if checkpoint else None, checkpoint_every=ckpt_every).train()
        return fn

    return {"train": run_train, "trainer": run_trainer(False), "trainer+ckpt": run_trainer(True)}


class _LinearLoss(LossModule):
    """Mean squared output of a linear layer: a step costs almost nothing but the loop around it."""

    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(7, 2)

    def forward(self, td):
        return TensorDict({"loss_mse": self.lin(td["observation"]).pow(2).mean()}, [])


def _model(kind: str):
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    if kind == "floor":
        return _LinearLoss(), [TensorDict({"observation": torch.randn(16, 7, generator=g)}, [16]) for _ in range(4)]
    if kind == "tiny":
        policy = MixerFlowPolicy(obs_dim=7, action_dim=2, horizon=4, width=16, depth=1)
        b, h = 16, 4
    else:
        policy = MixerFlowPolicy(obs_dim=7, action_dim=2, horizon=50, width=64, depth=3, patch=5, time_dim=16)
        b, h = 256, 50
    batches = [TensorDict({"observation": torch.randn(b, 7, generator=g),
                           ("vla_action", "chunk"): torch.randn(b, h, 2, generator=g)}, [b]) for _ in range(4)]
    return FlowMatchingLoss(policy), batches


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=10, help="steps per call, main model")
    parser.add_argument("--tiny-steps", type=int, default=60, help="steps per call, tiny model (0: skip)")
    parser.add_argument("--floor-steps", type=int, default=500, help="steps per call, linear model (0: skip)")
    parser.add_argument("--repeats", type=int, default=3, help="interleaved rounds")
    parser.add_argument("--ckpt-saves", type=int, default=2, help="checkpoints per call of trainer+ckpt")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    for name in ("steps", "repeats", "ckpt_saves", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)!r}")
    torch.set_num_threads(args.threads)

    runs = [("base policy (w64 d3 H50, B256)", "base", args.steps)]
    if args.tiny_steps > 0:
        runs.append(("tiny (w16 d1 H4, B16)", "tiny", args.tiny_steps))
    if args.floor_steps > 0:
        runs.append(("linear 7->2 (B16, floor)", "floor", args.floor_steps))
    print(f"torch {torch.__version__}, {args.threads} thread(s), {args.repeats} interleaved rounds, 1 warm-up each")
    print(f"{'model':32s} {'candidate':16s} {'steps':>6s} {'steps/s':>9s} {'ms/step':>9s} "
          f"{'ratio vs train: median [min, max]':>36s} {'extra ms/step':>14s}")
    per_save = []
    for label, kind, steps in runs:
        loss0, batches = _model(kind)
        every = -(-steps // args.ckpt_saves)
        saves = -(-steps // every)  # every `every` steps, and at the end
        times = interleaved(_candidates(loss0, batches, steps, every), repeats=args.repeats, warmup=1)
        base = times["train"]
        ckpt = times["trainer+ckpt"]
        per_save.append((label, saves, statistics.median(
            [(c - t) / saves * 1e3 for c, t in zip(ckpt, times["trainer"])])))
        for name, ts in times.items():
            med = statistics.median(ts)
            ratios = [t / b for t, b in zip(ts, base)]
            ratio = f"{statistics.median(ratios):.3f} [{min(ratios):.3f}, {max(ratios):.3f}]"
            extra = (med - statistics.median(base)) / steps * 1e3
            print(f"{label:32s} {name:16s} {steps:6d} {steps / med:9.2f} {med / steps * 1e3:9.3f} {ratio:>36s} "
                  f"{extra:14.3f}")
            label = ""
    for label, saves, ms in per_save:
        print(f"checkpoint cost, {label}: {ms:.1f} ms per save (median over rounds, {saves} saves per call)")


if __name__ == "__main__":
    main()
