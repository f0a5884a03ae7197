"""RFD's costs, measured side by side in one run.

    python benchmarks/bench_rfd.py [--repeats 30] [--threads 2]

1. Resolution (resolver at ``o+`` + scoring K = 32 proposals) relative to one K = 1
   proposal of the RFD proposer (one encode, N = 10 Euler steps), and K = 32 proposals.
2. One training step of ``RFDLoss`` (student forward/backward + frozen teacher forward),
   of ``TeacherSampleLoss`` and of ``TTRTCLoss``, relative to one ``FlowMatchingLoss``
   step of the base policy, at the same batch size.

The embedded default backbone (H = 50, A = 2, width 64, depth 3, patch 5); the
resolver is the paper's MLP (754-512-256). Timings interleave the variants so drift
affects them alike; ratios are the claim, absolute times indicative.
"""
from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch
from tensordict import TensorDict

from rfd_torchrl import keys
from timing import interleaved
from rfd_torchrl.models import MixerFlowPolicy
from rfd_torchrl.modules import ProposeResolveActor, Resolver, RFDProposer
from rfd_torchrl.objectives import FlowMatchingLoss, RFDLoss, TeacherSampleLoss, TTRTCLoss

OBS, H, A, S, D = 7, 50, 2, 10, 10


def _policy() -> MixerFlowPolicy:
    return MixerFlowPolicy(obs_dim=OBS, action_dim=A, horizon=H, width=64, depth=3, patch=5, time_dim=16)


def _interleaved(fns: dict, repeats: int, warmup: int = 3) -> dict[str, list[float]]:
    """Milliseconds per call, measured round-robin (:func:`timing.interleaved`)."""
    return {name: [1e3 * t for t in ts] for name, ts in interleaved(fns, repeats, warmup).items()}


def _row(name: str, ts: list[float], ref: float) -> str:
    ts = sorted(ts)
    p99 = ts[min(len(ts) - 1, int(0.99 * len(ts)))]
    return f"{name:<34} {statistics.mean(ts):9.2f} {p99:9.2f} {statistics.mean(ts) / ref:8.2f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch", type=int, default=256, help="training batch size")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    vla, student = _policy().eval(), _policy().eval()
    handoff = TensorDict({keys.OBS_MINUS: torch.randn(1, OBS), keys.OBS_PLUS: torch.randn(1, OBS),
                          keys.PREFIX: torch.randn(1, D, A), keys.DELAY: torch.tensor([D])}, [1])

    # 1. Resolution versus proposal.
    resolver = Resolver(vla, s=S).eval()
    p1, p32 = RFDProposer(student, num_samples=1), RFDProposer(student, num_samples=32)
    actor = ProposeResolveActor(p32, resolver, s=S)
    proposed = p32(handoff.copy())
    with torch.no_grad():
        times = _interleaved({
            "propose K=1": lambda: p1(handoff.copy()),
            "propose K=32": lambda: p32(handoff.copy()),
            "resolve K=32 (features + scoring)": lambda: actor.resolve(proposed.copy()),
        }, args.repeats)
    ref = statistics.mean(times["propose K=1"])
    print(f"Propose-Resolve latency, one handoff, {args.threads} threads, {args.repeats} repeats")
    print(f"{'':<34} {'mean ms':>9} {'p99 ms':>9} {'vs K=1':>8}")
    for name, ts in times.items():
        print(_row(name, ts, ref))

    # 2. Training steps.
    B = args.batch
    g = torch.Generator().manual_seed(1)
    # A handoff batch (o-, P, d, o+, B_D at DEMO_CHUNK, B_V) and a base-policy batch (o_t, a_{t:t+H}).
    handoff = TensorDict({
        keys.OBS_MINUS: torch.randn(B, OBS, generator=g), keys.OBS_PLUS: torch.randn(B, OBS, generator=g),
        keys.PREFIX: torch.randn(B, D, A, generator=g), keys.DELAY: torch.randint(0, D + 1, (B,), generator=g),
        keys.DEMO_CHUNK: torch.randn(B, H, A, generator=g), keys.TEACHER_CHUNK: torch.randn(B, H, A, generator=g),
    }, [B])
    base = TensorDict({keys.OBSERVATION: torch.randn(B, OBS, generator=g),
                       keys.ACTION_CHUNK: torch.randn(B, H, A, generator=g)}, [B])
    losses = {
        "flow matching (base policy)": FlowMatchingLoss(_policy()),
        "TT-RTC": TTRTCLoss(_policy()),
        "TSS": TeacherSampleLoss(_policy()),
        "RFD (student + frozen teacher)": RFDLoss(_policy(), copy.deepcopy(vla)),
    }
    optims = {name: torch.optim.AdamW([p for p in loss.parameters() if p.requires_grad], 1e-4)
              for name, loss in losses.items()}

    def step(name):
        out = losses[name](base if name.startswith("flow matching") else handoff)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optims[name].zero_grad()
        total.backward()
        optims[name].step()

    times = _interleaved({name: (lambda n=name: step(n)) for name in losses}, max(5, args.repeats // 3))
    ref = statistics.mean(times["flow matching (base policy)"])
    print(f"\nTraining step, batch {B}, {args.threads} threads")
    print(f"{'':<34} {'mean ms':>9} {'p99 ms':>9} {'vs FM':>8}")
    for name, ts in times.items():
        print(_row(name, ts, ref))


if __name__ == "__main__":
    main()
