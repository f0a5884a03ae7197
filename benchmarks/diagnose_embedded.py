"""Why does the learned VLA fail on the embedded env where its demonstrator succeeds? (docs/embedded_env.md)

    python benchmarks/diagnose_embedded.py                       # the main job's env and policy
    python benchmarks/diagnose_embedded.py --env hazard_ahead=0.6,0.7 --policy features=relative

Trains (or reuses, cached under ``--out``) the base policy with the main job's stage
functions and default sizes, then measures, synchronously (``d = 0``):

1. closed-loop success and per-event numbers (:mod:`rfd_torchrl.tasks.embedded.diagnostics`) for the
   demonstrator and the VLA, executing ``s = 10`` actions per chunk and replanning every
   step (``s = 1``): blind steps, reaction lag (steps from the hazard's appearance to
   the first command whose ray misses it), hit rate, where hits fall relative to the
   first chunk that saw the hazard;
2. the swerve at the same states: at each hazard's first visible state of demonstrator
   rollouts, the angle of the demonstrator's next ``s`` commands and of ``M`` VLA chunks
   from the direction to the hazard;
3. a ridge probe from the VLA's ``features`` to the hazard's position relative to the
   robot and the distance to its edge (held-out R²), against the same probe on the raw
   observation;
4. the demonstrator's success table (sync, chunked ``d = 0``, stale plans at ``d``).

Prints markdown tables and writes ``diagnosis.json`` and ``reaction_lag.png`` under
``--out/<name>``.
"""
from __future__ import annotations

import argparse
import ast
import json
import time
from pathlib import Path

import torch

from rfd_torchrl.tasks.embedded.demonstrator import DemonstratorConfig, EmbeddedDemonstrator
from rfd_torchrl.tasks.embedded.env import EmbeddedEnv, EmbeddedEnvConfig
from rfd_torchrl.tasks.embedded.diagnostics import (HAZARD, POSITION, chunked_rollout, demonstrator_success, event_table, probe_r2,
                                     signed_angle, summarize_events)
from rfd_torchrl.eval.stats import wilson_interval
from rfd_torchrl.modules.sampler import sample_chunks
from rfd_torchrl.pipeline.stages import load_demonstrations, load_policy, stage_base_policy, stage_demonstrations
from rfd_torchrl.pipeline.store import StageStore
from rfd_torchrl.tasks.embedded import embedded_task
from rfd_torchrl.utils.io import atomic_write_json


def _overrides(text: str | None) -> dict:
    out = {}
    for item in filter(None, (text or "").split(";")):
        k, v = item.split("=", 1)
        try:
            val = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            val = v
        out[k.strip()] = tuple(val) if isinstance(val, list) else val
    return out


def vla_chunks(policy, generator):
    def fn(obs):
        with torch.no_grad():
            ctx = policy.encode(obs)
            return policy.unnormalize_action(sample_chunks(policy, ctx, generator=generator))
    return fn


def demo_chunks(demo, H):
    return lambda obs: demo.plan(H)


def stale_table(env_cfg: EmbeddedEnvConfig, delays, *, episodes: int, H: int, s: int, seed: int,
                demo_cfg: DemonstratorConfig | None = None) -> dict:
    """Demonstrator success, synchronous and with stale plans at each delay (:func:`demonstrator_success`)."""
    out = {}
    for d in [None, *delays]:
        env = EmbeddedEnv(env_cfg, num_envs=episodes, seed=seed)
        ok, _ = demonstrator_success(env, EmbeddedDemonstrator(env, demo_cfg, seed=seed), d=d, s=s, horizon=H)
        k = int(ok.sum())
        out["sync" if d is None else f"d={d}"] = {"success": k / episodes, "ci": wilson_interval(k, episodes)}
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="", help="EmbeddedEnvConfig overrides, e.g. 'hazard_ahead=(0.6,0.7)'")
    ap.add_argument("--demo", default="", help="DemonstratorConfig overrides, e.g. \"pass_side='route'\"")
    ap.add_argument("--recording", default="", help="recording overrides, e.g. 'late_lag=9;late_prob=0.5'")
    ap.add_argument("--policy", default="", help="MixerFlowPolicy overrides, e.g. 'width=96'")
    ap.add_argument("--base", default="", help="base training overrides, e.g. 'steps=4000'")
    ap.add_argument("--name", default="default")
    ap.add_argument("--out", default="outputs/diagnose")
    ap.add_argument("--episodes", type=int, default=400)
    ap.add_argument("--demos", type=int, default=256)
    ap.add_argument("--samples", type=int, default=8, help="VLA chunks per state for the swerve")
    ap.add_argument("--stale", default="0,5,8,10", help="delays of the demonstrator's stale-plan table")
    ap.add_argument("--skip-vla", action="store_true", help="only the demonstrator's tables")
    ap.add_argument("--quick", action="store_true", help="skip the s = 1 runs")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    H, s, seed = 50, 10, 0
    env_over = _overrides(args.env)
    policy_kwargs = {"width": 64, "depth": 3, "patch": 5, "time_dim": 16, **_overrides(args.policy)}
    base_cfg = {"steps": 3000, "batch_size": 256, "lr": 1.0e-3, "warmup_steps": 200, **_overrides(args.base)}
    env_cfg = EmbeddedEnvConfig(**env_over)
    demo_over = _overrides(args.demo)
    demo_cfg = DemonstratorConfig(**demo_over)
    out = Path(args.out) / args.name
    results: dict = {"env": {k: list(v) if isinstance(v, tuple) else v for k, v in env_over.items()},
                     "demonstrator": demo_over, "recording": _overrides(args.recording), "policy": policy_kwargs,
                     "base": base_cfg}
    t0 = time.perf_counter()

    delays = [int(x) for x in args.stale.split(",")]
    results["demonstrator_table"] = stale_table(env_cfg, delays, episodes=512, H=H, s=s, seed=seed,
                                                 demo_cfg=demo_cfg)
    print("| demonstrator | " + " | ".join(results["demonstrator_table"]) + " |")
    print("|---|" + "---|" * len(results["demonstrator_table"]))
    print("| success | " + " | ".join(f"{100 * v['success']:.1f}% [{100 * v['ci'][0]:.1f}, {100 * v['ci'][1]:.1f}]"
                                        for v in results["demonstrator_table"].values()) + " |")
    if args.skip_vla:
        atomic_write_json(out / "diagnosis.json", results)
        return

    task = embedded_task(env_over, policy_kwargs, horizon=H, demonstrator=demo_over,
                         recording=_overrides(args.recording))
    store = StageStore(Path(args.out) / "stages")
    demos_stage = stage_demonstrations(store, task, episodes=args.demos, num_envs=128, seed=seed, progress=False)
    vla = load_policy(task, stage_base_policy(store, task, demos_stage, base_cfg, seed=seed, progress=True))
    gen = torch.Generator().manual_seed(seed)

    # 1. closed loop, synchronous, s = 10 and s = 1
    rows = {}
    for who in ("demonstrator", "vla"):
        for s_exec in (s,) if args.quick else (s, 1):
            env = EmbeddedEnv(env_cfg, num_envs=args.episodes, seed=seed)
            fn = demo_chunks(EmbeddedDemonstrator(env, demo_cfg, seed=seed), H) if who == "demonstrator" else vla_chunks(vla, gen)
            traj = chunked_rollout(env, fn, s=s_exec, max_steps=env_cfg.max_steps)
            table = event_table(traj, hazard_radius=env_cfg.hazard_radius, s=s_exec)
            rows[f"{who} s={s_exec}"] = summ = summarize_events(table, traj)
            results.setdefault("lags", {})[f"{who} s={s_exec}"] = table["lag"].tolist()
            results.setdefault("blind", {})[f"{who} s={s_exec}"] = table["blind"].tolist()
            results.setdefault("failed", {})[f"{who} s={s_exec}"] = table["failed"].tolist()
    results["closed_loop"] = rows
    cols = ["success_rate", "events", "hit_rate", "no_reaction_rate", "mean_blind", "mean_lag", "mean_lag_after_replan",
            "hits_before_replan_share", "mean_steps_to_hit", "hit_rate_blind_short", "hit_rate_blind_long"]
    print("\n| run | " + " | ".join(cols) + " |\n|---|" + "---|" * len(cols))
    for name, r in rows.items():
        print(f"| {name} | " + " | ".join(f"{r[c]:.3g}" for c in cols) + " |")

    # 2. swerves at the same states: the first visible state of each hazard in demonstrator rollouts
    env = EmbeddedEnv(env_cfg, num_envs=args.episodes, seed=seed + 1)
    demo = EmbeddedDemonstrator(env, demo_cfg, seed=seed + 1)
    td = env.reset()
    alive = torch.ones(args.episodes, dtype=torch.bool)
    states, demo_dirs = [], []
    for _ in range(env_cfg.max_steps):
        td = demo(td)
        nxt = env.step(td)["next"]
        fired = nxt["info", "event"].reshape(-1) & alive
        if bool(fired.any()):
            plan = demo.plan(s, noise=False)  # from the state after the step: the hazard is visible
            states.append(nxt["observation"][fired])
            demo_dirs.append(plan[fired].mean(1))
        alive &= ~nxt["done"].reshape(-1)
        td = nxt.clone()
        if not bool(alive.any()):
            break
    obs, demo_dir = torch.cat(states), torch.cat(demo_dirs)
    with torch.no_grad():
        ctx = vla.expand_context(vla.encode(obs), args.samples)
        chunks = vla.unnormalize_action(sample_chunks(vla, ctx, generator=gen))  # [n, M, H, 2]
    vla_dir = chunks[..., :s, :].mean(-2)
    h_hat = obs[:, HAZARD] - obs[:, POSITION]
    ang_demo = signed_angle(demo_dir, h_hat)
    ang_vla = signed_angle(vla_dir, h_hat[:, None].expand_as(vla_dir))
    need = torch.rad2deg(torch.asin((env_cfg.hazard_radius / h_hat.norm(dim=-1)).clamp(max=1)))
    swerve = {
        "states": len(obs),
        "demo_abs_angle": float(ang_demo.abs().mean()),
        "vla_abs_angle": float(ang_vla.abs().mean()),
        "needed_angle": float(need.mean()),
        "demo_clears": float((ang_demo.abs() >= need).float().mean()),
        "vla_clears": float((ang_vla.abs() >= need[:, None]).float().mean()),
        "vla_same_side": float((ang_vla.sign() == ang_demo.sign()[:, None]).float().mean()),
        "vla_speed": float(vla_dir.norm(dim=-1).mean()), "demo_speed": float(demo_dir.norm(dim=-1).mean()),
    }
    # the VLA's angle with the demonstrator's side counted positive: quantiles 10 / 50 / 90 %
    on_side = (ang_vla * ang_demo.sign()[:, None]).flatten()
    for q in (0.1, 0.5, 0.9):
        swerve[f"vla_angle_demo_side_q{int(100 * q)}"] = float(on_side.quantile(q))
        swerve[f"demo_angle_q{int(100 * q)}"] = float(ang_demo.abs().quantile(q))
    results["swerve"] = swerve
    print("\n| swerve at the same states | value |\n|---|---|")
    for k, v in swerve.items():
        print(f"| {k} | {v:.3g} |")

    # 3. probe: the hazard relative to the robot from the VLA's features
    demos = load_demonstrations(demos_stage)
    o = demos.data["observation"][:].float()
    o = o[o[:, 6] > 0.5]
    rel = o[:, HAZARD] - o[:, POSITION]
    edge = rel.norm(dim=-1, keepdim=True) - env_cfg.hazard_radius
    with torch.no_grad():
        feats = vla.features(vla.encode(o))
    probe = {"states": len(o),
             "features->hazard-position R2": probe_r2(feats, rel), "features->edge-distance R2": probe_r2(feats, edge),
             "raw obs->hazard-position R2": probe_r2(o, rel), "raw obs->edge-distance R2": probe_r2(o, edge)}
    results["probe"] = probe
    print("\n| probe (held-out R²) | value |\n|---|---|")
    for k, v in probe.items():
        print(f"| {k} | {v:.3g} |")
    results["seconds"] = time.perf_counter() - t0
    atomic_write_json(out / "diagnosis.json", results)
    _plot(results, out / "reaction_lag.png")
    print(f"\nwrote {out / 'diagnosis.json'} ({results['seconds']:.0f} s)")


def _plot(results: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for name, lags in results["lags"].items():
        if not name.endswith("s=10"):
            continue
        lag = torch.tensor(lags)
        failed = torch.tensor(results["failed"][name])
        axes[0].hist(lag[lag >= 0].tolist(), bins=range(0, 31), alpha=0.5, label=name)
        blind = torch.tensor(results["blind"][name])
        rate = [float(failed[blind == b].float().mean()) if bool((blind == b).any()) else float("nan") for b in range(10)]
        axes[1].plot(range(10), rate, marker="o", label=name)
    axes[0].set_xlabel("steps from hazard appearance to first avoiding command")
    axes[0].set_ylabel("events")
    axes[0].legend()
    axes[1].set_xlabel("blind steps (commands decided before the hazard appeared)")
    axes[1].set_ylabel("hit rate")
    axes[1].legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
