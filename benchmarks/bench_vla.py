"""π0 and π0.5 adapter costs: proposals at K = 1/8/16/32 against LeRobot's own ``sample_actions``,
resolve, and the memory of sharing the KV cache, one table per family.

Everything is measured side by side in one run (round-robin repeats, so load drift hits every
candidate alike) and reported as ratios of medians; absolute milliseconds are printed too. Default: the
tiny offline models of :mod:`rfd_torchrl.models.pi0_tiny` (chunk 50, actions padded to 32, two
cameras, 10 Euler steps). ``--full`` builds LeRobot's full-size architecture (PaliGemma-3B with
a Gemma-300M expert, 224-pixel images; random weights, nothing downloaded; about 3.5 B
parameters, meant for a GPU).

Usage::

    python benchmarks/bench_vla.py                                  # both families, tiny, CPU
    python benchmarks/bench_vla.py --families pi05 --full --device cuda

The results (with library versions and the device) go to ``outputs/bench/bench_vla[_full].json``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import torch
from tensordict import TensorDict

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_smolvla import storage_bytes, summarise  # noqa: E402
from timing import interleaved  # noqa: E402

from rfd_torchrl import keys  # noqa: E402
from rfd_torchrl.models.pi0 import PI0FlowPolicy, PI05FlowPolicy  # noqa: E402
from rfd_torchrl.models.pi0_tiny import tiny_observation, tiny_pi0  # noqa: E402
from rfd_torchrl.modules import NaiveAsyncProposer, ProposeResolveActor, Resolver  # noqa: E402
from rfd_torchrl.utils.io import atomic_write_text  # noqa: E402
from rfd_torchrl.utils.versions import library_versions  # noqa: E402

CLASSES = {"pi0": PI0FlowPolicy, "pi05": PI05FlowPolicy}


def build(family: str, full: bool, device: str, directory: str):
    cameras = ("observation.images.image", "observation.images.wrist_image")  # LIBERO's two views
    kwargs = dict(family=family, action_dim=7, state_dim=8, image_keys=cameras, chunk_size=50, max_dim=32,
                  device=device)
    if full:
        from lerobot.policies.pi0 import modeling_pi0

        kwargs.update(image_size=224, arch={**{v: vars(modeling_pi0.get_gemma_config(v)) for v in
                                               ("gemma_2b", "gemma_300m")},
                                            "vision": dict(hidden_size=1152, intermediate_size=4304,
                                                           num_hidden_layers=27, num_attention_heads=16,
                                                           patch_size=14)})
    policy, pre, post = tiny_pi0(directory, **kwargs)
    return CLASSES[family](policy.to(device), pre, post, trainable="none")


def bench_family(family: str, args) -> dict:
    device = args.device
    sync = torch.cuda.synchronize if torch.device(device).type == "cuda" else (lambda: None)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        vla = build(family, args.full, device, tmp)
        H, A, d, s = vla.horizon, vla.action_dim, args.delay, args.s
        obs = tiny_observation(vla, 1).to(device)
        handoff = TensorDict({keys.OBS_MINUS: obs, keys.OBS_PLUS: obs, keys.PREFIX: torch.randn(1, d, A),
                              keys.DELAY: torch.full((1,), d)}, [1], device=device)
        resolver = Resolver(vla, s=s, hidden=(256, 256)).to(device)

        def timed(fn):
            def run():
                with torch.no_grad():
                    fn(handoff.clone())
                sync()
            return run

        batch, _ = vla.lerobot_batch(obs)
        images, img_masks = vla.policy._preprocess_images(batch)
        lang = (batch[keys.LANG_TOKENS], batch[keys.LANG_MASK])
        state = (vla.policy.prepare_state(batch),) if family == "pi0" else ()

        def lerobot_reference():  # LeRobot's own prefix pass + Euler loop on the same model and input
            with torch.no_grad():
                vla.policy.model.sample_actions(images, img_masks, *lang, *state, num_steps=args.steps)
            sync()

        fns = {"lerobot sample_actions": lerobot_reference}
        for K in args.ks:
            fns[f"plain K={K}"] = timed(NaiveAsyncProposer(vla, num_samples=K, num_steps=args.steps))
        K_max = max(args.ks)
        actor = ProposeResolveActor(NaiveAsyncProposer(vla, num_samples=K_max), resolver, s=s)
        with torch.no_grad():
            with_proposals = NaiveAsyncProposer(vla, num_samples=K_max, num_steps=args.steps)(handoff.clone())
        fns[f"resolve K={K_max}"] = lambda: (actor.resolve(with_proposals.clone()), sync())
        times = interleaved(fns, repeats=args.repeats, warmup=2)
        stats = {name: summarise(t) for name, t in times.items()}

        with torch.no_grad():  # the context of one observation shared by K_max proposals, expanded vs repeated
            ctx = vla.encode(obs)
            expanded = vla.expand_context(ctx, K_max)
            memory = {"context_one_obs_bytes": storage_bytes(ctx), f"expanded_K{K_max}_bytes": storage_bytes(expanded),
                      f"repeated_K{K_max}_bytes": storage_bytes(expanded.contiguous())}
        params = sum(p.numel() for p in vla.parameters())
    med = {name: st["median_ms"] for name, st in stats.items()}  # medians: a load spike on a shared machine hits one call
    plain1 = med["plain K=1"]
    ratios = {"plain K=1 / lerobot sample_actions": plain1 / med["lerobot sample_actions"]} | {
        f"plain K={K} / K=1": med[f"plain K={K}"] / plain1 for K in args.ks
    } | {
        f"resolve / plain K={K_max}": med[f"resolve K={K_max}"] / med[f"plain K={K_max}"],
        f"repeated / expanded context memory (K={K_max})":
            memory[f"repeated_K{K_max}_bytes"] / memory[f"expanded_K{K_max}_bytes"],
    }
    return {"model": f"{'full-size' if args.full else 'tiny'} {family} (random weights)", "parameters": params,
            "horizon": H, "action_dim": A, "max_action_dim": vla.config.max_action_dim, "delay": d, "s": s,
            "num_steps": args.steps, "times": stats, "ratios": ratios, "memory": memory}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--families", nargs="+", default=["pi0", "pi05"], choices=sorted(CLASSES))
    ap.add_argument("--full", action="store_true", help="LeRobot's full-size architecture (random weights)")
    ap.add_argument("--ks", type=int, nargs="+", default=[1, 8, 16, 32])
    ap.add_argument("--delay", type=int, default=10)
    ap.add_argument("--s", type=int, default=25)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    result = {"families": {}, "versions": library_versions(args.device)}
    for family in args.families:
        r = bench_family(family, args)
        result["families"][family] = r
        print(f"\n{r['model']}: {r['parameters'] / 1e6:.2f} M parameters, H={r['horizon']}, A={r['action_dim']} "
              f"(padded to {r['max_action_dim']}), N={args.steps}, {result['versions']['device']}")
        print(f"{'candidate':<26}{'median ms':>10}{'mean ms':>10}{'p99 ms':>10}")
        for name, st in r["times"].items():
            print(f"{name:<26}{st['median_ms']:>10.2f}{st['mean_ms']:>10.2f}{st['p99_ms']:>10.2f}")
        for name, x in r["ratios"].items():
            print(f"{name:<45}{x:>8.2f}")
        for name, b in r["memory"].items():
            print(f"{name:<45}{b / 2**20:>10.3f} MiB")
    out = Path(args.out or f"outputs/bench/bench_vla{'_full' if args.full else ''}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(result, indent=2))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
