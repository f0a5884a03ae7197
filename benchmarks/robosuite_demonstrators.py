"""The scripted robosuite demonstrators' success: synchronous, chunked (s = 10), and with stale plans.

This is the first measurement of the robosuite tier, made before any learned method runs
(``docs/robomimic.md``): it fixes the env's parameters (events, horizon, missed-grasp
rule) from the demonstrator alone. For each task and condition the same episodes are run
(episode ``e`` of batch ``b`` has the same initial state and event in every condition), so
the conditions are paired. Conditions: ``sync`` (the demonstrator acts every step),
``d=0`` (chunks of ``s`` actions, planned when they start), and ``d=5..10`` (each chunk
planned ``d`` steps before its handoff, with the ``d`` actions still to run as its prefix).

Usage::

    python benchmarks/robosuite_demonstrators.py                      # Lift and Square, 50 episodes
    python benchmarks/robosuite_demonstrators.py --episodes 10 --delays 10
    python benchmarks/robosuite_demonstrators.py --no-events          # control: no handoff-time events

Writes ``outputs/robomimic/demonstrators[_noevents].json`` (with library versions) and prints
a table. Conditions run in ``--workers`` processes (one simulator thread each).
"""
from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import torch

from rfd_torchrl.eval.stats import wilson_interval
from rfd_torchrl.utils.io import atomic_write_text
from rfd_torchrl.utils.versions import library_versions

#: The recipe's per-task env settings (max_steps, event_prob, miss_width): the defaults here, so that the
#: table and the recipe describe the same env.
RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "config" / "robomimic" / "rfd_pr_robomimic.yaml"


def task_settings(task: str) -> dict:
    """The recipe's ``robomimic.<task>`` settings (``max_steps``, ``event_prob``, ``miss_width``, ``control``)."""
    from omegaconf import OmegaConf

    settings = OmegaConf.to_container(OmegaConf.load(RECIPE).robomimic)
    if task not in settings:
        raise ValueError(f"task {task!r} has no settings in {RECIPE} (known: {sorted(settings)})")
    env = {"max_steps": None, "event_prob": None, "miss_width": 0.01, "control": "delta", **settings[task]}
    return {k: env[k] for k in ("max_steps", "event_prob", "miss_width", "control")}  # not the policy's (features)


def run_condition(task: str, d: int | None, episodes: int, batch: int, s: int, events: bool, markovian: bool,
                  seed: int, max_steps: int, event_prob: float | None = None, miss_width: float = 0.01,
                  control: str = "delta") -> dict:
    torch.set_num_threads(1)
    from rfd_torchrl.tasks.robomimic.env import RobosuiteEnv
    from rfd_torchrl.tasks.robomimic.demonstrators import DEMONSTRATORS
    from rfd_torchrl.tasks.embedded.diagnostics import demonstrator_success

    demo_cls, default_event = DEMONSTRATORS[task]
    event = default_event if event_prob is None else (lambda: replace(default_event(), prob=event_prob))
    successes, failures = [], []
    t0 = time.perf_counter()
    for b, start in enumerate(range(0, episodes, batch)):
        n = min(batch, episodes - start)
        env = RobosuiteEnv(task, n, seed=seed + b, horizon=max_steps, miss_fails=True,
                           miss_width=miss_width, events=event if events else None, control=control)
        demo = demo_cls(env, non_markovian=not markovian, seed=seed)
        ok, failed = demonstrator_success(env, demo, d=d, s=s, horizon=s + (d or 0) if d is not None else s,
                                          max_steps=max_steps)
        successes += ok.tolist()
        failures += failed.tolist()
        env.close()
    return {"task": task, "condition": "sync" if d is None else f"d={d}", "success": successes,
            "missed_grasp": failures, "seconds": time.perf_counter() - t0}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=["Lift", "NutAssemblySquare"])
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--batch", type=int, default=25, help="simulators per env (about 100 MB each)")
    ap.add_argument("--delays", type=int, nargs="+", default=[5, 6, 7, 8, 9, 10])
    ap.add_argument("--s", type=int, default=10)
    ap.add_argument("--no-events", action="store_true")
    ap.add_argument("--markovian", action="store_true", help="control: no route latent")
    ap.add_argument("--event-prob", type=float, default=None, help="the event's arming probability (default: the recipe's)")
    ap.add_argument("--miss-width", type=float, default=None,
                    help="finger opening (m) below which a grasp missed (default: the recipe's)")
    ap.add_argument("--max-steps", type=int, default=None, help="episode length (default: the recipe's)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    jobs = [(task, d) for task in args.tasks for d in [None, 0, *args.delays]]
    env = {}
    for task in args.tasks:  # the recipe's settings unless given here
        given = {"max_steps": args.max_steps, "event_prob": args.event_prob, "miss_width": args.miss_width}
        env[task] = {**task_settings(task), **{k: v for k, v in given.items() if v is not None}}
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        futures = [pool.submit(run_condition, task, d, args.episodes, args.batch, args.s, not args.no_events,
                               args.markovian, args.seed, **env[task]) for task, d in jobs]
        rows = [f.result() for f in futures]
    for row in rows:
        ok = torch.tensor(row["success"], dtype=torch.float32)
        row["success_rate"] = float(ok.mean())
        row["success_ci"] = list(wilson_interval(int(ok.sum()), len(ok)))
        row["missed_grasp_rate"] = float(torch.tensor(row["missed_grasp"], dtype=torch.float32).mean())
    result = {"episodes": args.episodes, "s": args.s, "events": not args.no_events, "markovian": args.markovian,
              "seed": args.seed, "env": env, "rows": rows,
              "wall_seconds": time.perf_counter() - t0, "versions": library_versions()}
    print(f"{'task':<20}{'condition':<10}{'success':>9}   95% interval    missed grasp   seconds")
    for row in rows:
        lo, hi = row["success_ci"]
        print(f"{row['task']:<20}{row['condition']:<10}{100 * row['success_rate']:>8.1f}%   "
              f"[{100 * lo:5.1f}, {100 * hi:5.1f}]   {100 * row['missed_grasp_rate']:>8.1f}%   {row['seconds']:>7.1f}")
    suffix = ("_noevents" if args.no_events else "") + ("_markovian" if args.markovian else "")
    out = Path(args.out or f"outputs/robomimic/demonstrators{suffix}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(result, indent=2))
    print(f"wrote {out} ({result['wall_seconds']:.0f} s)")
    return result


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
