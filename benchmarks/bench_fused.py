"""AdamW's per-parameter loop (CPU default) against the foreach and fused kernels, side by side.

The main job's backbone (``MixerFlowPolicy`` w64 d3 p5, H = 50), flow matching on a fixed
random batch of 256, gradient clipping as in training; interleaved repeats in one run.
Prints ms per whole training step and per optimiser step alone.

    python benchmarks/bench_fused.py [--threads 2] [--repeats 3] [--steps 20]
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from rfd_torchrl.models import MixerFlowPolicy
from rfd_torchrl.objectives import FlowMatchingLoss

KERNELS = {"loop (CPU default)": {"foreach": False}, "foreach": {"foreach": True}, "fused": {"fused": True}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--steps", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    policy = MixerFlowPolicy(obs_dim=7, action_dim=2, horizon=50, width=64, depth=3, patch=5, time_dim=16)
    loss = FlowMatchingLoss(policy)
    batch = TensorDict({"observation": torch.randn(256, 7), ("vla_action", "chunk"): torch.randn(256, 50, 2)}, [256])
    params = [p for p in loss.parameters() if p.requires_grad]
    opts = {k: torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.95), **kw) for k, kw in KERNELS.items()}
    step_ms: dict = {}
    opt_ms: dict = {}
    for _ in range(args.repeats):
        for name, opt in opts.items():
            for _ in range(3):
                out = loss(batch)["loss_flow"]
                opt.zero_grad()
                out.backward()
                opt.step()
            start = time.perf_counter()
            for _ in range(args.steps):
                out = loss(batch)["loss_flow"]
                opt.zero_grad()
                out.backward()
                torch.nn.utils.clip_grad_norm_(params, 5.0)
                opt.step()
            step_ms.setdefault(name, []).append(1e3 * (time.perf_counter() - start) / args.steps)
            start = time.perf_counter()
            for _ in range(args.steps):
                opt.step()
            opt_ms.setdefault(name, []).append(1e3 * (time.perf_counter() - start) / args.steps)
    base = statistics.median(step_ms["loop (CPU default)"])
    print(f"AdamW kernels, {args.threads} thread(s), median of {args.repeats}:")
    for name in KERNELS:
        med = statistics.median(step_ms[name])
        print(f"  {name:20s} training step {med:6.1f} ms ({base / med:.2f}x)   optimiser step "
              f"{statistics.median(opt_ms[name]):5.1f} ms")


if __name__ == "__main__":
    main()
