"""SmolVLA adapter costs: proposals at K = 1/8/16/32, resolve, RTC and PAINT versus plain,
an RFD training step versus a flow-matching step, and the memory of sharing the KV cache.

Everything is measured side by side in one run (round-robin repeats, so load drift hits
every candidate alike) and reported as ratios; absolute milliseconds are printed too.
Default: the tiny offline SmolVLA on the CPU (:mod:`rfd_torchrl.models.smolvla_tiny`).
``--full`` builds the full-size ``smolvla_base`` architecture with random weights
(nothing downloaded; meant for a GPU), next to the paper's 27.0 / 39.8 / 56.5 / 90.8 ms
(K = 1/8/16/32) proposal and 12.0 ms resolve latencies.

Usage::

    python benchmarks/bench_smolvla.py                       # tiny model, CPU
    python benchmarks/bench_smolvla.py --full --device cuda  # full-size architecture, GPU

The results (with library versions and the device) go to
``outputs/bench/bench_smolvla[_full].json``.
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path

import torch
from tensordict import TensorDict

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import interleaved  # noqa: E402

from rfd_torchrl import keys  # noqa: E402
from rfd_torchrl.models.smolvla import SmolVLAFlowPolicy  # noqa: E402
from rfd_torchrl.models.smolvla_tiny import (  # noqa: E402
    smolvla_base_config,
    tiny_observation,
    tiny_smolvla,
    write_smolvlm2_500m_config,
)
from rfd_torchrl.modules import NaiveAsyncProposer, PAINTProposer, ProposeResolveActor, Resolver, RTCConfig, RTCProposer  # noqa: E402
from rfd_torchrl.objectives import FlowMatchingLoss, RFDLoss  # noqa: E402
from rfd_torchrl.utils.io import atomic_write_text  # noqa: E402
from rfd_torchrl.utils.versions import library_versions  # noqa: E402

PAPER_MS = {1: 27.0, 8: 39.8, 16: 56.5, 32: 90.8}
PAPER_RESOLVE_MS = 12.0


def build(full: bool, device: str, directory: str) -> SmolVLAFlowPolicy:
    cameras = ("observation.images.image", "observation.images.wrist_image")  # LIBERO's two views
    if full:
        write_smolvlm2_500m_config(Path(directory) / "vlm")
        kwargs = smolvla_base_config()
    else:
        kwargs = dict(chunk_size=50)
    policy, pre, post = tiny_smolvla(directory, action_dim=7, state_dim=8, image_keys=cameras, device=device, **kwargs)
    return SmolVLAFlowPolicy(policy.to(device), pre, post, trainable="none")


def storage_bytes(td) -> int:
    """Bytes of the distinct storages behind a tensordict's leaves (stride-0 views count once)."""
    seen, total = set(), 0
    for t in td.values(include_nested=True, leaves_only=True):
        s = t.untyped_storage()
        if s.data_ptr() not in seen:
            seen.add(s.data_ptr())
            total += s.nbytes()
    return total


def summarise(seconds: list[float]) -> dict:
    ms = sorted(1e3 * t for t in seconds)
    p99 = ms[min(len(ms) - 1, int(round(0.99 * (len(ms) - 1))))]
    return {"mean_ms": statistics.fmean(ms), "median_ms": statistics.median(ms), "p99_ms": p99, "n": len(ms)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--full", action="store_true", help="full-size smolvla_base architecture (random weights)")
    ap.add_argument("--ks", type=int, nargs="+", default=[1, 8, 16, 32])
    ap.add_argument("--delay", type=int, default=10)
    ap.add_argument("--s", type=int, default=25)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--train-batch", type=int, default=8)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    device = args.device
    sync = torch.cuda.synchronize if torch.device(device).type == "cuda" else (lambda: None)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        vla = build(args.full, device, tmp)
        H, A, d, s = vla.horizon, vla.action_dim, args.delay, args.s
        obs = tiny_observation(vla, 1).to(device)
        handoff = TensorDict({keys.OBS_MINUS: obs, keys.OBS_PLUS: obs, keys.PREFIX: torch.randn(1, d, A),
                              keys.DELAY: torch.full((1,), d), keys.PREV_CHUNK: torch.randn(1, H, A),
                              keys.PREV_VALID: torch.ones(1, H, dtype=torch.bool)}, [1], device=device)
        resolver = Resolver(vla, s=s, hidden=(256, 256)).to(device)

        def timed(fn):
            def run():
                with torch.no_grad():
                    fn(handoff.clone())
                sync()
            return run

        fns = {}
        lerobot_batch, _ = vla.lerobot_batch(obs)

        def lerobot_reference():  # LeRobot's own prefix pass + Euler loop on the same model and input
            with torch.no_grad():
                vla.policy.model.sample_actions(*vla.policy.prepare_images(lerobot_batch),
                                                lerobot_batch["observation.language.tokens"],
                                                lerobot_batch["observation.language.attention_mask"],
                                                vla.policy.prepare_state(lerobot_batch))
            sync()

        fns["lerobot sample_actions"] = lerobot_reference
        for K in args.ks:
            fns[f"plain K={K}"] = timed(NaiveAsyncProposer(vla, num_samples=K, num_steps=args.steps))
        K_max = max(args.ks)
        fns[f"rtc K={K_max}"] = timed(RTCProposer(vla, RTCConfig(s=s), num_samples=K_max, num_steps=args.steps))
        fns[f"paint K={K_max}"] = timed(PAINTProposer(vla, num_samples=K_max, num_steps=args.steps))
        fns["rtc K=1"] = timed(RTCProposer(vla, RTCConfig(s=s), num_samples=1, num_steps=args.steps))
        fns["paint K=1"] = timed(PAINTProposer(vla, num_samples=1, num_steps=args.steps))
        actor = ProposeResolveActor(NaiveAsyncProposer(vla, num_samples=K_max), resolver, s=s)
        with torch.no_grad():
            with_proposals = NaiveAsyncProposer(vla, num_samples=K_max, num_steps=args.steps)(handoff.clone())
        fns[f"resolve K={K_max}"] = lambda: (actor.resolve(with_proposals.clone()), sync())

        # training: one RFD step (teacher encode + velocity at o+, student backward) vs one flow-matching step
        student = copy.deepcopy(vla)
        student.set_trainable("expert")
        student.train()
        n = args.train_batch
        batch = TensorDict({
            keys.OBS_MINUS: tiny_observation(vla, n, seed=1), keys.OBS_PLUS: tiny_observation(vla, n, seed=2),
            keys.PREFIX: torch.randn(n, d, A), keys.DELAY: torch.randint(0, d + 1, (n,)),
            keys.TEACHER_CHUNK: torch.randn(n, H, A),
        }, [n]).to(device)
        base_batch = TensorDict({"observation": tiny_observation(vla, n, seed=3),
                                 ("vla_action", "chunk"): torch.randn(n, H, A)}, [n]).to(device)
        losses = {"rfd step": (RFDLoss(student, vla), batch), "flow-matching step": (FlowMatchingLoss(student), base_batch)}
        opt = torch.optim.AdamW([p for p in student.parameters() if p.requires_grad], lr=1e-5)
        for name, (loss_fn, td) in losses.items():
            def step(loss_fn=loss_fn, td=td):
                out = loss_fn(td)
                loss = sum(v for k, v in out.items() if k.startswith("loss_"))
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sync()
            fns[name] = step

        times = interleaved(fns, repeats=args.repeats, warmup=2)
        stats = {name: summarise(t) for name, t in times.items()}

        # memory: the context of one observation shared by K_max proposals, expanded vs repeated
        with torch.no_grad():
            ctx = vla.encode(obs)
            expanded = vla.expand_context(ctx, K_max)
            repeated = expanded.contiguous()
            memory = {"context_one_obs_bytes": storage_bytes(ctx), f"expanded_K{K_max}_bytes": storage_bytes(expanded),
                      f"repeated_K{K_max}_bytes": storage_bytes(repeated)}
            if torch.device(device).type == "cuda":
                z = torch.randn(1, K_max, H, A, device=device)
                tau = torch.rand(1, K_max, H, device=device)
                for name, c in (("expanded", expanded), ("repeated", repeated)):
                    torch.cuda.reset_peak_memory_stats()
                    base = torch.cuda.memory_allocated()
                    vla.velocity(z, tau, c)
                    memory[f"velocity_peak_{name}_bytes"] = torch.cuda.max_memory_allocated() - base

    plain1 = stats["plain K=1"]["mean_ms"]
    ratios = {"plain K=1 / lerobot sample_actions": plain1 / stats["lerobot sample_actions"]["mean_ms"]} | {
        f"plain K={K} / K=1": stats[f"plain K={K}"]["mean_ms"] / plain1 for K in args.ks
    } | {
        "rtc / plain (K=1)": stats["rtc K=1"]["mean_ms"] / plain1,
        "paint / plain (K=1)": stats["paint K=1"]["mean_ms"] / plain1,
        f"rtc / plain (K={K_max})": stats[f"rtc K={K_max}"]["mean_ms"] / stats[f"plain K={K_max}"]["mean_ms"],
        f"paint / plain (K={K_max})": stats[f"paint K={K_max}"]["mean_ms"] / stats[f"plain K={K_max}"]["mean_ms"],
        "rfd step / flow-matching step": stats["rfd step"]["mean_ms"] / stats["flow-matching step"]["mean_ms"],
        f"resolve / plain K={K_max}": stats[f"resolve K={K_max}"]["mean_ms"] / stats[f"plain K={K_max}"]["mean_ms"],
        f"repeated / expanded context memory (K={K_max})":
            memory[f"repeated_K{K_max}_bytes"] / memory[f"expanded_K{K_max}_bytes"],
    }
    result = {"model": "smolvla_base architecture (random weights)" if args.full else "tiny SmolVLA (random weights)",
              "parameters": sum(p.numel() for p in vla.parameters()), "horizon": H, "action_dim": A, "delay": d, "s": s,
              "num_steps": args.steps, "train_batch": args.train_batch, "times": stats, "ratios": ratios,
              "memory": memory,
              "paper_ms": {"propose": PAPER_MS, "resolve": PAPER_RESOLVE_MS}, "versions": library_versions(device)}
    print(f"{result['model']}: {result['parameters'] / 1e6:.2f} M parameters, H={H}, N={args.steps}, "
          f"{result['versions']['device']}")
    print(f"{'candidate':<24}{'mean ms':>10}{'p99 ms':>10}{'paper ms':>10}")
    for name, st in stats.items():
        paper = PAPER_MS.get(int(name.split("=")[1]), "") if name.startswith("plain K=") else (
            PAPER_RESOLVE_MS if name.startswith("resolve") else "")
        print(f"{name:<24}{st['mean_ms']:>10.2f}{st['p99_ms']:>10.2f}{paper!s:>10}")
    for name, r in ratios.items():
        print(f"{name:<45}{r:>8.2f}")
    for name, b in memory.items():
        print(f"{name:<45}{b / 2**20:>10.2f} MiB")
    out = Path(args.out or f"outputs/bench/bench_smolvla{'_full' if args.full else ''}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(result, indent=2))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
