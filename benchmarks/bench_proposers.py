"""Cost of one proposal of RTC, TT-RTC and PAINT relative to plain sampling, K = 1 and 32.

One run measures every method on the same policy, device and handoff batch, so the
ratios are comparable (method.md, Metrics: latency after warm-up). "plain" is the
naive asynchronous proposer (one encode, N Euler steps). Expected ratios: TT-RTC ~1
(the clamp is a ``where``), PAINT ~3 (3N evaluations), RTC ~2-3 (a forward and a
reverse pass per step); RTC with ``stop_gradient`` is shown for comparison.

Usage::

    python benchmarks/bench_proposers.py                # CPU, MixerFlowPolicy H=50
    python benchmarks/bench_proposers.py --device cuda --repeats 200
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from rfd_torchrl import keys
from rfd_torchrl.models import MixerFlowPolicy
from rfd_torchrl.modules.proposers import NaiveAsyncProposer, PAINTProposer, RTCConfig, RTCProposer, TTRTCProposer


def make_handoff(batch: int, obs_dim: int, horizon: int, action_dim: int, d: int, device) -> TensorDict:
    return TensorDict(
        {
            keys.OBS_MINUS: torch.randn(batch, obs_dim),
            keys.PREFIX: torch.randn(batch, d, action_dim),
            keys.DELAY: torch.full((batch,), d),
            keys.PREV_CHUNK: torch.randn(batch, horizon, action_dim),
            keys.PREV_VALID: torch.ones(batch, horizon, dtype=torch.bool),
        },
        batch_size=[batch],
    ).to(device)


def time_interleaved(fns: dict, td, *, warmup: int, repeats: int, device) -> dict[str, list[float]]:
    """Times each callable ``repeats`` times, round-robin, so load drift hits all alike."""
    sync = torch.cuda.synchronize if torch.device(device).type == "cuda" else (lambda: None)
    for fn in fns.values():
        for _ in range(warmup):
            fn(td.clone())
    sync()
    out = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            inp = td.clone()
            sync()
            t0 = time.perf_counter()
            fn(inp)
            sync()
            out[name].append((time.perf_counter() - t0) * 1e3)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--action-dim", type=int, default=7)
    ap.add_argument("--obs-dim", type=int, default=32)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--depth", type=int, default=4)
    ap.add_argument("--steps", type=int, default=10, help="Euler steps N")
    ap.add_argument("--delay", type=int, default=10)
    ap.add_argument("--s", type=int, default=25)
    ap.add_argument("--batch", type=int, default=1, help="handoffs per call (B)")
    ap.add_argument("--ks", type=int, nargs="+", default=[1, 32])
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (CPU)")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    policy = MixerFlowPolicy(
        obs_dim=args.obs_dim, action_dim=args.action_dim, horizon=args.horizon, width=args.width, depth=args.depth
    ).to(args.device).eval()
    td = make_handoff(args.batch, args.obs_dim, args.horizon, args.action_dim, args.delay, args.device)
    rtc_cfg = RTCConfig(s=args.s)
    methods = {
        "plain": lambda K: NaiveAsyncProposer(policy, num_samples=K, num_steps=args.steps),
        "RTC": lambda K: RTCProposer(policy, rtc_cfg, num_samples=K, num_steps=args.steps),
        "RTC (stop-grad)": lambda K: RTCProposer(
            policy, RTCConfig(s=args.s, stop_gradient=True), num_samples=K,
            num_steps=args.steps,
        ),
        "TT-RTC": lambda K: TTRTCProposer(policy, num_samples=K, num_steps=args.steps),
        "PAINT": lambda K: PAINTProposer(policy, num_samples=K, num_steps=args.steps),
    }
    print(
        f"device={args.device} threads={torch.get_num_threads()} H={args.horizon} A={args.action_dim} "
        f"width={args.width} depth={args.depth} N={args.steps} d={args.delay} s={args.s} "
        f"B={args.batch} repeats={args.repeats}"
    )
    print(f"{'method':<16}{'K':>4}{'mean ms':>10}{'p99 ms':>10}{'x plain':>9}")
    for K in args.ks:
        fns = {name: make(K) for name, make in methods.items()}
        timings = time_interleaved(fns, td, warmup=args.warmup, repeats=args.repeats, device=args.device)
        base = None
        for name, times in timings.items():
            mean = statistics.fmean(times)
            p99 = sorted(times)[min(len(times) - 1, int(0.99 * len(times)))]
            base = mean if base is None else base
            print(f"{name:<16}{K:>4}{mean:>10.2f}{p99:>10.2f}{mean / base:>9.2f}")


if __name__ == "__main__":
    main()
