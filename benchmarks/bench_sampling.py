"""Time of one chunk sample for K = 1, 8, 16, 32, relative to K = 1, measured in one run.

    python benchmarks/bench_sampling.py [--repeats 30] [--threads 2]

One "sample" is a full ``ChunkSampler`` call on one observation: one ``encode``
and N = 10 Euler steps over ``K`` chunks sharing the encoded context (H = 50,
A = 2). Reports mean and p99 wall time after warm-up, and the ratio to K = 1. The
machine is noisy: the ratios, interleaved in one run, are the claim; absolute
times are indicative.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from rfd_torchrl import keys
from rfd_torchrl.models import MixerFlowPolicy
from rfd_torchrl.modules import ChunkSampler

BACKBONES = {
    "mixer w64 d3 patch5 (embedded default)": dict(width=64, depth=3, patch=5, time_dim=16),
    "mixer w128 d4 patch1 (RTC-reference-like)": dict(width=128, depth=4, patch=1, time_dim=32),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--ks", type=int, nargs="+", default=[1, 8, 16, 32])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    obs_dim, H, A = 16, 50, 2
    td = TensorDict({keys.OBSERVATION: torch.randn(1, obs_dim)}, batch_size=[1])
    print(f"chunk sampling, H={H}, A={A}, N=10, one observation, {args.threads} threads, {args.repeats} repeats")
    for name, cfg in BACKBONES.items():
        policy = MixerFlowPolicy(obs_dim=obs_dim, action_dim=A, horizon=H, **cfg).eval()
        samplers = {k: ChunkSampler(policy, num_samples=k, num_steps=10) for k in args.ks}
        for s in samplers.values():  # warm-up
            for _ in range(3):
                s(td.clone())
        times = {k: [] for k in args.ks}
        for _ in range(args.repeats):  # interleaved so drift hits every K alike
            for k, s in samplers.items():
                t0 = time.perf_counter()
                s(td.clone())
                times[k].append(time.perf_counter() - t0)
        base = statistics.mean(times[args.ks[0]])
        print(f"\n{name} ({sum(p.numel() for p in policy.parameters()) / 1e6:.2f} M parameters)")
        print(f"{'K':>4} {'mean ms':>9} {'p99 ms':>9} {'vs K=1':>8}")
        for k in args.ks:
            ts = sorted(times[k])
            p99 = ts[min(len(ts) - 1, int(0.99 * len(ts)))]
            print(f"{k:>4} {1e3 * statistics.mean(ts):9.2f} {1e3 * p99:9.2f} {statistics.mean(ts) / base:8.2f}")


if __name__ == "__main__":
    main()
