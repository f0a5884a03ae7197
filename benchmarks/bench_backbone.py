"""Training throughput of backbone configurations at H = 50, measured side by side in one run.

    python benchmarks/bench_backbone.py [--steps 15] [--batch 256]

One flow-matching step (forward, backward, AdamW) per configuration, interleaved.
Prints examples/s and the ratio to the RTC-reference-like configuration (4 layers of
128 channels, one token per action). This is the measurement behind the embedded
default (patch tokens): the main job trains several policies in its time budget.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from rfd_torchrl import keys
from rfd_torchrl.models import MixerFlowPolicy
from rfd_torchrl.objectives import FlowMatchingLoss

CONFIGS = {
    "w128 d4 patch1": dict(width=128, depth=4, patch=1, time_dim=32),
    "w128 d4 patch5": dict(width=128, depth=4, patch=5, time_dim=16),
    "w96 d3 patch5": dict(width=96, depth=3, patch=5, time_dim=16),
    "w64 d3 patch5": dict(width=64, depth=3, patch=5, time_dim=16),
    "w64 d2 patch5": dict(width=64, depth=2, patch=5, time_dim=16),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=15)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    obs_dim, H, A, B = 16, 50, 2, args.batch
    td = TensorDict({keys.OBSERVATION: torch.randn(B, obs_dim), keys.ACTION_CHUNK: torch.randn(B, H, A)}, batch_size=[B])
    runs = {}
    for name, cfg in CONFIGS.items():
        policy = MixerFlowPolicy(obs_dim=obs_dim, action_dim=A, horizon=H, **cfg)
        loss = FlowMatchingLoss(policy)
        runs[name] = (policy, loss, torch.optim.AdamW(policy.parameters(), 1e-3))

    def step(name):
        _, loss, opt = runs[name]
        out = loss(td)["loss_flow"]
        opt.zero_grad()
        out.backward()
        opt.step()

    for name in runs:
        for _ in range(2):
            step(name)
    times = {name: [] for name in runs}
    for _ in range(args.steps):
        for name in runs:
            t0 = time.perf_counter()
            step(name)
            times[name].append(time.perf_counter() - t0)
    ref = statistics.mean(times["w128 d4 patch1"])
    print(f"flow-matching training step, H={H}, batch {B}, {args.threads} threads")
    print(f"{'config':<16} {'params M':>9} {'ms/step':>9} {'examples/s':>11} {'speed-up':>9}")
    for name, ts in times.items():
        m = statistics.mean(ts)
        n = sum(p.numel() for p in runs[name][0].parameters()) / 1e6
        print(f"{name:<16} {n:9.2f} {1e3 * m:9.1f} {B / m:11.0f} {ref / m:9.2f}")


if __name__ == "__main__":
    main()
