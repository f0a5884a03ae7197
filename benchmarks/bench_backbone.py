"""Training throughput of backbone configurations at H = 50, measured side by side in one run.

    python benchmarks/bench_backbone.py [--steps 15] [--batch 256]

One flow-matching step (forward, backward, AdamW) per configuration, interleaved.
Prints examples/s and the ratio to the RTC-reference-like configuration (4 layers of
128 channels, one token per action, per-token adaLN), and inference velocity
evaluations per second (64 observations x K = 32). This is the measurement behind the embedded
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

TOKEN = dict(time_conditioning="token_adaln")
CONFIGS = {
    "w128 d4 patch1 token-adaLN": dict(width=128, depth=4, patch=1, time_dim=32, **TOKEN),
    "w128 d4 patch5 token-adaLN": dict(width=128, depth=4, patch=5, time_dim=16, **TOKEN),
    "w64 d3 patch5 token-adaLN": dict(width=64, depth=3, patch=5, time_dim=16, **TOKEN),
    "w128 d4 patch1 input-time": dict(width=128, depth=4, patch=1, time_dim=32),
    "w64 d3 patch5 input-time": dict(width=64, depth=3, patch=5, time_dim=16),
    "w64 d3 patch10 input-time": dict(width=64, depth=3, patch=10, time_dim=16),
}
REFERENCE = "w128 d4 patch1 token-adaLN"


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
    ref = statistics.mean(times[REFERENCE])
    # Inference: one velocity call on 64 observations x K = 32 samples sharing a context.
    infer = {}
    with torch.no_grad():
        for name, (policy, _, _) in runs.items():
            ctx = policy.expand_context(policy.encode(torch.randn(64, obs_dim)), 32)
            z, tau = torch.randn(64, 32, H, A), torch.rand(64, 32, 1).expand(64, 32, H)
            policy.velocity(z, tau, ctx)
            t0 = time.perf_counter()
            for _ in range(5):
                policy.velocity(z, tau, ctx)
            infer[name] = 5 * 64 * 32 / (time.perf_counter() - t0)
    print(f"flow-matching training step, H={H}, batch {B}, {args.threads} threads")
    print(f"{'config':<28} {'params M':>9} {'ms/step':>9} {'examples/s':>11} {'speed-up':>9} {'infer evals/s':>14}")
    for name, ts in times.items():
        m = statistics.mean(ts)
        n = sum(p.numel() for p in runs[name][0].parameters()) / 1e6
        print(f"{name:<28} {n:9.2f} {1e3 * m:9.1f} {B / m:11.0f} {ref / m:9.2f} {infer[name]:14.0f}")


if __name__ == "__main__":
    main()
