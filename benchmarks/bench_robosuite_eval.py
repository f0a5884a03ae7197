"""Closed-loop evaluation on RoboMimic Lift and Square: robosuite's own path against the fast path, side by side.

Each *path* runs a list of closed-loop conditions one after the other in one fresh
one-thread process, as a stage worker of ``recipes/rfd_pr_robomimic.py`` does:

* ``before``: robosuite's own controllers, a new set of simulators per evaluation wave
  (``robosuite_task(..., fast=False)``);
* ``after``: the exact fast paths (``rfd_torchrl.tasks.robomimic.fast_control``), shared
  compiled models and the process's reused simulators (``fast=True``, the default).

The tasks are built as the recipe builds them (its default config: max_steps, events,
features, control). The policies are the recipe's trained ones when ``--store`` holds a
run (``<store>/<task>/stages/{base_policy,student_*,resolver}-*``), else untrained
networks of the same architecture (their episodes are shorter: missed grasps end them).
Rounds alternate the order of the two paths. Reported per task: seconds, simulated control
steps, **episodes per core-hour** of each path and their ratio, and whether every
per-episode outcome (success, length, return, handoffs, seams) is identical.

    python benchmarks/bench_robosuite_eval.py                                   # 24 episodes per condition
    python benchmarks/bench_robosuite_eval.py --store outputs/rfd_pr_robomimic/default --rounds 2
    python benchmarks/bench_robosuite_eval.py --tasks Lift --episodes 8         # a quick look

Writes ``outputs/bench_robosuite_eval.json`` (with the library and simulator versions).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: The conditions each path evaluates, in order: a cross-section of a default run's closed-loop stages.
CONDITIONS = (("sync", 0, 1), ("naive", 10, 1), ("rfd", 10, 1), ("rtc", 10, 32), ("rfd", 10, 32))

WORKER = r"""
import functools, json, sys, time, torch
torch.set_num_threads(1)
sys.path.insert(0, sys.argv[1])
from benchmarks.bench_robosuite_eval import build_task, load_models
from rfd_torchrl.eval.closed_loop import evaluate
from rfd_torchrl.pipeline.methods import make_actor
name, fast, store, episodes, conditions = sys.argv[2], sys.argv[3] == "1", sys.argv[4], int(sys.argv[5]), json.loads(sys.argv[6])
task, cfg = build_task(name, fast)
policies, resolver, trained = load_models(task, cfg, store)
out = {"trained": trained, "conditions": []}
for method, d, K in conditions:
    actor = make_actor(method, policies, num_samples=K, s=cfg["chunk"]["s"], resolver=resolver if K > 1 else None,
                       num_steps=cfg["chunk"]["N"], generator=torch.Generator().manual_seed(0))
    t0 = time.perf_counter()
    with torch.no_grad():
        r = evaluate(functools.partial(task.eval_env, seed=cfg["seed"]), actor, episodes=episodes, delay=d,
                     s=cfg["chunk"]["s"], H=cfg["chunk"]["H"], seed=cfg["seed"], progress=False,
                     batch_size=task.max_envs)
    seconds = time.perf_counter() - t0
    out["conditions"].append({"condition": [method, d, K], "seconds": seconds,
                              "steps": int(r.per_episode["length"].sum()),
                              "per_episode": {k: v.tolist() for k, v in r.per_episode.items()}})
print("RESULT " + json.dumps(out))
"""


def recipe_config() -> dict:
    """The RoboMimic recipe's default config, composed by hydra as the recipe composes it."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with initialize_config_dir(str(ROOT / "recipes" / "config" / "robomimic"), version_base=None):
        cfg = compose("rfd_pr_robomimic")
    return OmegaConf.to_container(cfg, resolve=True)


def build_task(name: str, fast: bool):
    """``(task, task_cfg)`` of RoboMimic task ``name`` as ``recipes/rfd_pr_robomimic.py`` builds it, with ``fast``."""
    sys.path.insert(0, str(ROOT / "recipes"))
    from rfd_pr_robomimic import task_config

    from rfd_torchrl.tasks.robomimic import robosuite_task

    cfg = recipe_config()
    settings, task_cfg = cfg["robomimic"][name], task_config(cfg, name)
    task = robosuite_task(name, cfg["env"], task_cfg["policy"], horizon=cfg["chunk"]["H"],
                          max_steps=settings["max_steps"], event_prob=settings.get("event_prob"),
                          miss_width=settings.get("miss_width", 0.01), max_envs=cfg["max_envs"],
                          features=settings.get("features", "raw"), recording=settings.get("recording"),
                          control=settings.get("control", "delta"), fast=fast)
    return task, task_cfg


def _latest(stages: Path, prefix: str) -> Path | None:
    found = sorted(stages.glob(f"{prefix}-*"), key=lambda p: p.stat().st_mtime)
    return found[-1] if found else None


def load_models(task, cfg: dict, store: str):
    """The VLA, students and resolver of a run's stage store (the latest of each), or untrained ones; and which."""
    import torch

    from rfd_torchrl.modules.resolver import Resolver

    stages = Path(store) / task.name / "stages"
    torch.manual_seed(0)
    names = ("vla", "rfd", "ttrtc", "tss")
    dirs = {"vla": _latest(stages, "base_policy"), **{k: _latest(stages, f"student_{k}") for k in names[1:]}}
    policies, trained = {}, {}
    for key in names:
        policy = task.make_policy()
        if dirs[key] is not None:
            policy.load_state_dict(torch.load(dirs[key] / "policy.pt", weights_only=True))
        trained[key] = str(dirs[key]) if dirs[key] else None
        policies[key] = policy.requires_grad_(False).eval()
    resolver = Resolver(policies["vla"], s=cfg["chunk"]["s"], hidden=tuple(cfg["resolver"]["hidden"]))
    where = _latest(stages, "resolver")
    if where is not None:
        resolver.load_state_dict(torch.load(where / "resolver.pt", weights_only=True))
    trained["resolver"] = str(where) if where else None
    return policies, resolver.eval(), trained


def run_path(name: str, fast: bool, store: str, episodes: int, conditions) -> dict:
    """One path's conditions in a fresh one-thread process; its per-condition seconds and outcomes."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-c", WORKER, str(ROOT), name, "1" if fast else "0", store, str(episodes),
           json.dumps([list(c) for c in conditions])]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"the {'after' if fast else 'before'} path on {name} failed:\n{done.stderr[-3000:]}")
    line = next(x for x in done.stdout.splitlines() if x.startswith("RESULT "))
    out = json.loads(line[len("RESULT "):])
    out["process_seconds"] = time.perf_counter() - t0
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["Lift", "NutAssemblySquare"])
    parser.add_argument("--episodes", type=int, default=24, help="episodes per condition (the default run's 24)")
    parser.add_argument("--rounds", type=int, default=1, help="rounds per path; the order alternates")
    parser.add_argument("--store", default=str(ROOT / "outputs" / "rfd_pr_robomimic" / "default"),
                        help="a RoboMimic run's <out_root>/<variant> with trained models (else untrained ones)")
    parser.add_argument("--out", default=str(ROOT / "outputs" / "bench_robosuite_eval.json"))
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.rounds < 1:
        parser.error(f"--episodes and --rounds must be >= 1, got {args.episodes} and {args.rounds}")

    from rfd_torchrl.utils.versions import library_versions

    report = {"versions": library_versions(), "episodes": args.episodes, "conditions": [list(c) for c in CONDITIONS],
              "store": args.store, "tasks": {}}
    for name in args.tasks:
        runs = {"before": [], "after": []}
        for r in range(args.rounds):
            order = ("before", "after") if r % 2 == 0 else ("after", "before")
            for path in order:
                runs[path].append(run_path(name, path == "after", args.store, args.episodes, CONDITIONS))
        best = {p: min(v, key=lambda x: sum(c["seconds"] for c in x["conditions"])) for p, v in runs.items()}
        seconds = {p: sum(c["seconds"] for c in b["conditions"]) for p, b in best.items()}
        episodes = args.episodes * len(CONDITIONS)
        identical = all(a["per_episode"] == b["per_episode"]
                        for run_a in runs["before"] for run_b in runs["after"]
                        for a, b in zip(run_a["conditions"], run_b["conditions"]))
        entry = {
            "trained": best["after"]["trained"],
            "seconds": seconds,
            "steps": sum(c["steps"] for c in best["after"]["conditions"]),
            "episodes_per_core_hour": {p: episodes / s * 3600 for p, s in seconds.items()},
            "ratio": seconds["before"] / seconds["after"],
            "identical_outcomes": identical,
            "per_condition": [{"condition": a["condition"], "before_s": a["seconds"], "after_s": b["seconds"],
                               "steps": a["steps"]}
                              for a, b in zip(best["before"]["conditions"], best["after"]["conditions"])],
            "rounds": {p: [sum(c["seconds"] for c in x["conditions"]) for x in v] for p, v in runs.items()},
        }
        report["tasks"][name] = entry
        trained = "trained" if all(entry["trained"].values()) else "UNTRAINED (no store)"
        print(f"{name} ({trained} policies, {episodes} episodes, {entry['steps']} control steps per path):")
        for c in entry["per_condition"]:
            print(f"  {c['condition']}: {c['before_s']:.1f} s -> {c['after_s']:.1f} s ({c['steps']} steps)")
        print(f"  episodes per core-hour: {entry['episodes_per_core_hour']['before']:.0f} -> "
              f"{entry['episodes_per_core_hour']['after']:.0f}, {entry['ratio']:.2f}x; "
              f"identical per-episode outcomes: {identical}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(report, indent=1))
    os.replace(tmp, out)
    print(f"wrote {out}")
    return report


if __name__ == "__main__":
    main()
