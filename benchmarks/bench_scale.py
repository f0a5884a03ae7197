"""Scaling past one process, measured side by side in one run: evaluation workers and data-parallel ranks.

1. **Evaluation** on robosuite Lift: :func:`~rfd_torchrl.eval.closed_loop.evaluate` of a
   fixed chunk policy (``lift_servo`` of ``tests/envs.py``, ``d = 2``, ``s = 5``)
   over ``--episodes`` episodes with the envs simulated by 1 and by 2 TorchRL
   ``ParallelEnv`` workers (:meth:`~rfd_torchrl.tasks.Task.eval_env`, shared-memory
   buffers; the delay transform inside the workers, the default, and in this process,
   which steps the workers once per control step), rounds interleaved;
   throughput in simulated control steps per second, and a check that all gave the same
   per-episode outcomes. Beside them, the machine's ceiling: the evaluation's
   two waves of 16 as two independent one-process evaluations run at the same time (the
   same episodes, no pipes, no waiting for the slower slice); its ratio bounds what a
   2-process evaluation can reach here. And the same evaluation sharded over 2
   ``torchrun`` ranks (``evaluate(..., distributed=True)``: wave 0 on rank 0, wave 1 on
   rank 1, one env process each, gathered on every rank), as a share of that ceiling, once
   under ``torchrun`` and once launched directly (``RANK`` / ``WORLD_SIZE`` / ``MASTER_*`` set
   here, no elastic agent), which tells the launcher's cost from the sharding's.
2. **Stages side by side**: ``--stages`` independent one-wave Lift evaluations (the same
   policy, ``--episodes / 2`` episodes each, seeds 0, 1, ...) as cached stages of spread
   lanes (:class:`~rfd_torchrl.pipeline.lanes.StageLanes`): one after another in one
   process, and on 2 ranks (each rank claims the next stage and runs it alone), launched
   directly and under ``torchrun``, beside the ceiling: two independent processes, each
   running half of the stages.
3. **Training**: the robomimic recipe's backbone (``MixerFlowPolicy`` w64 d3 p5, H = 50,
   flow matching through the library's TorchRL trainer) for ``--steps`` updates at global
   batches 256 (the recipes') and 1024, in one process (one thread) and under
   ``torchrun --nproc_per_node 2`` (gloo, one thread per rank, half the rows each);
   throughput in updates per second.

    python benchmarks/bench_scale.py                 # about 24 minutes here (22 with --batches 256)
    python benchmarks/bench_scale.py --parts evaluation   # the sharded evaluation only (about 8 minutes)
    python benchmarks/bench_scale.py --parts stages       # stages side by side only (about 8 minutes)
    python benchmarks/bench_scale.py --rounds 3 --steps 300   # episodes: two waves of 16 (the ceiling splits them)

Writes ``outputs/bench_scale.json`` (with the library versions) and prints the ratios.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]

TRAIN = r"""
import sys, time, torch
torch.set_num_threads(1)
from tensordict import TensorDict
from rfd_torchrl.models import MixerFlowPolicy
from rfd_torchrl.objectives import FlowMatchingLoss
from rfd_torchrl.utils.distributed import init_distributed, is_main
from rfd_torchrl.training.trainer import make_trainer
init_distributed("gloo")
steps, B = int(sys.argv[1]), int(sys.argv[2])
torch.manual_seed(0)
obs, chunks = torch.randn(4096, 33), torch.randn(4096, 50, 7)
gen = torch.Generator().manual_seed(0)
def batch(step):
    i = torch.randint(0, 4096, (B,), generator=gen)
    return TensorDict({"observation": obs[i], ("vla_action", "chunk"): chunks[i]}, [B])
loss = FlowMatchingLoss(MixerFlowPolicy(obs_dim=33, action_dim=7, horizon=50, width=64, depth=3, patch=5, time_dim=16))
make_trainer(loss, batch, steps=10, progress=False, generators=[gen]).train()  # warm-up
trainer = make_trainer(loss, batch, steps=steps, progress=False, generators=[gen])
t0 = time.perf_counter(); trainer.train(); seconds = time.perf_counter() - t0
if is_main():
    print("SECONDS", seconds)
"""


def _train_seconds(steps: int, ranks: int, batch: int) -> float:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-c", TRAIN, str(steps), str(batch)]
    if ranks > 1:
        script = ROOT / "outputs" / "_bench_scale_train.py"
        script.parent.mkdir(parents=True, exist_ok=True)
        script.write_text(TRAIN)
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(ranks),
               str(script), str(steps), str(batch)]
    out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, check=True).stdout
    return float(next(line for line in out.splitlines() if line.startswith("SECONDS")).split()[1])


EVAL = r"""
import dataclasses, functools, os, sys, time, torch
torch.set_num_threads(1)
sys.path.insert(0, os.path.join(os.getcwd(), "tests"))  # the fixed policy is a test helper (tests/envs.py)
from envs import lift_servo
from rfd_torchrl.eval.closed_loop import evaluate
from rfd_torchrl.tasks.robomimic import robosuite_task
from rfd_torchrl.utils.distributed import init_distributed
workers, episodes, max_steps, out = int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
seed = int(sys.argv[5]) if len(sys.argv) > 5 else 0
mode = sys.argv[6] if len(sys.argv) > 6 else "inside"
where = init_distributed("gloo")  # under torchrun ("ranks"): the waves are sharded over the ranks
task = robosuite_task("Lift", {"events": True}, {"width": 8, "depth": 1, "patch": 5}, horizon=10,
                      max_steps=max_steps, miss_width=0.03, max_envs=16)
task = dataclasses.replace(task, eval_workers=workers, eval_buffers=mode != "pipes")
# "inside": the factory takes slice_transform, so the delay transform runs in the workers (the job's path)
factory = (functools.partial(task.eval_env, seed=seed) if mode in ("inside", "ranks")
           else (lambda n: task.eval_env(n, seed)))
t0 = time.perf_counter()
result = evaluate(factory, lift_servo, episodes=episodes, delay=2, s=5, H=10, seed=seed,
                  progress=False, batch_size=task.max_envs, distributed=where.distributed)
seconds = time.perf_counter() - t0
if where.main:
    torch.save({"seconds": seconds, "per_episode": result.per_episode}, out)
"""


def _direct_rank_env(rank: int, port: str) -> dict:
    """This process's environment plus torchrun's variables for ``rank`` of 2 (a rank launched without the agent)."""
    return {**os.environ, "RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": "2",
            "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": port}


def _evaluate(workers: int, episodes: int, max_steps: int, mode: str = "inside") -> tuple[float, dict]:
    """One evaluation in a fresh process (each robosuite simulator keeps ~1.4 GB of address space mapped).

    ``mode``: ``"inside"`` (the delay transform in the workers, one exchange per handoff; the
    default path), ``"outside"`` (the delay transform in this process, one exchange per
    control step, shared buffers) or ``"pipes"`` (as ``"outside"``, through the pipes).
    """
    out = ROOT / "outputs" / f"_bench_scale_eval_{workers}_{mode}.pt"
    out.parent.mkdir(parents=True, exist_ok=True)
    args = [str(workers), str(episodes), str(max_steps), str(out), "0", mode]
    if mode == "ranks":  # 2 torchrun ranks of one env process each; evaluate shards the waves over them
        script = ROOT / "outputs" / "_bench_scale_eval.py"
        script.write_text(EVAL)
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(script)]
    elif mode == "ranks_direct":  # the same 2 ranks launched here, with torchrun's variables but not its agent
        port = str(29500 + os.getpid() % 1000)
        procs = [subprocess.Popen([sys.executable, "-c", EVAL, *args[:5], "ranks"], cwd=ROOT,
                                  env=_direct_rank_env(r, port), stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL) for r in range(2)]
        if any(p.wait() != 0 for p in procs):
            raise RuntimeError("a directly launched rank failed")
        cmd = None
    else:
        cmd = [sys.executable, "-c", EVAL]
    if cmd is not None:
        subprocess.run(cmd + args, cwd=ROOT, capture_output=True, text=True, check=True)
    got = torch.load(out, weights_only=True)
    out.unlink()
    return got["seconds"], got["per_episode"]


STAGES = r"""
import os, sys, time, torch
torch.set_num_threads(1)
sys.path.insert(0, os.path.join(os.getcwd(), "tests"))  # the fixed policy is a test helper (tests/envs.py)
from envs import lift_servo
from rfd_torchrl.eval.closed_loop import evaluate
from rfd_torchrl.pipeline.lanes import StageLanes
from rfd_torchrl.pipeline.store import StageStore
from rfd_torchrl.tasks.robomimic import robosuite_task
from rfd_torchrl.utils.distributed import init_distributed
from rfd_torchrl.utils.io import atomic_save
root, episodes, max_steps, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
seeds = [int(x) for x in sys.argv[5].split(",")]
where = init_distributed("gloo")
task = robosuite_task("Lift", {"events": True}, {"width": 8, "depth": 1, "patch": 5}, horizon=10,
                      max_steps=max_steps, miss_width=0.03)
store = StageStore(root + "/stages", log=lambda msg: None)
lanes = StageLanes(1, log_dir=root + "/logs", spread=True, log=lambda msg: None)
def stage(seed):
    def run(path):
        result = evaluate(lambda n: task.eval_env(n, seed), lift_servo, episodes=episodes, delay=2, s=5, H=10,
                          seed=seed, progress=False)
        atomic_save(path / "per_episode.pt", result.per_episode)
        return {"success_rate": result.success_rate}
    return lambda: store.run(f"lift_seed{seed}", {"episodes": episodes, "seed": seed, "max_steps": max_steps}, run)
t0 = time.perf_counter()
futures = [lanes.submit(f"lift_seed{seed}", stage(seed), units=1) for seed in seeds]
stages = [f.result() for f in futures]
seconds = time.perf_counter() - t0
if where.main:
    torch.save({"seconds": seconds, "per_episode": [torch.load(st.path / "per_episode.pt") for st in stages],
                "ranks": [__import__("json").loads((st.path / "stage.json").read_text()).get("ranks") for st in stages]},
               out)
"""


def _stage_runs(mode: str, stages: int, episodes: int, max_steps: int) -> tuple[float, list, list]:
    """``stages`` one-wave Lift stages: ``"one"`` process, 2 ranks ``"direct"`` / ``"torchrun"``, or ``"ceiling"``.

    Returns the seconds (the ceiling: its slower process), the per-episode outcomes of each
    stage in seed order and the ranks each ran on.
    """
    import shutil
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="bench_scale_stages_"))
    seeds = list(range(stages))
    base = [str(tmp), str(episodes), str(max_steps)]
    try:
        if mode == "one":
            subprocess.run([sys.executable, "-c", STAGES, *base, str(tmp / "out.pt"), ",".join(map(str, seeds))],
                           cwd=ROOT, check=True, capture_output=True)
            got = [torch.load(tmp / "out.pt", weights_only=True)]
        elif mode == "torchrun":
            script = tmp / "stages.py"
            script.write_text(STAGES)
            subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                            str(script), *base, str(tmp / "out.pt"), ",".join(map(str, seeds))],
                           cwd=ROOT, check=True, capture_output=True)
            got = [torch.load(tmp / "out.pt", weights_only=True)]
        else:  # "direct": 2 ranks with torchrun's variables, no agent; "ceiling": 2 processes, half the stages each
            port = str(29500 + os.getpid() % 1000)
            halves = [seeds] * 2 if mode == "direct" else [seeds[: stages // 2], seeds[stages // 2:]]
            procs = []
            for r, part in enumerate(halves):
                env = _direct_rank_env(r, port) if mode == "direct" else dict(os.environ)
                root = str(tmp) if mode == "direct" else str(tmp / f"p{r}")
                procs.append(subprocess.Popen([sys.executable, "-c", STAGES, root, *base[1:], str(tmp / f"out{r}.pt"),
                                               ",".join(map(str, part))], cwd=ROOT, env=env,
                                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            if any(p.wait() != 0 for p in procs):
                raise RuntimeError(f"a process of the {mode!r} stages run failed")
            got = [torch.load(tmp / f"out{r}.pt", weights_only=True) for r in range(2 if mode == "ceiling" else 1)]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return (max(g["seconds"] for g in got), [pe for g in got for pe in g["per_episode"]],
            [r for g in got for r in g["ranks"]])


def _stages(args) -> dict:
    """Stages side by side: one process, 2 spread ranks (direct, torchrun), and the 2-process ceiling."""
    modes = ("one", "direct", "torchrun", "ceiling")
    secs: dict[str, list[float]] = {m: [] for m in modes}
    outcomes, ranks = {}, {}
    for _ in range(args.rounds):
        for m in modes:
            seconds, outcomes[m], ranks[m] = _stage_runs(m, args.stages, args.episodes // 2, args.max_steps)
            secs[m].append(seconds)
    same = all(torch.equal(a[k], b[k]) for m in modes for a, b in zip(outcomes["one"], outcomes[m]) for k in a)
    best = {m: min(v) for m, v in secs.items()}
    ceiling = best["one"] / best["ceiling"]
    return {"task": "Lift", "stages": args.stages, "episodes_per_stage": args.episodes // 2,
            "max_steps": args.max_steps, "seconds": secs, "same_outcomes": same, "ranks": ranks,
            "ceiling_2_processes": ceiling, "speedup_2_ranks_direct": best["one"] / best["direct"],
            "speedup_2_ranks_torchrun": best["one"] / best["torchrun"],
            "direct_share_of_ceiling": best["one"] / best["direct"] / ceiling,
            "torchrun_share_of_ceiling": best["one"] / best["torchrun"] / ceiling}


def _evaluate_side_by_side(episodes: int, max_steps: int, wave: int) -> tuple[float, dict]:
    """The machine's ceiling: the evaluation's two waves as two independent one-process evaluations, at once.

    Process ``i`` evaluates wave ``i`` alone (``wave`` episodes seeded with
    :func:`~rfd_torchrl.eval.closed_loop.wave_seed`), so together they do exactly the
    work of the evaluation of ``episodes`` (returned per episode, for the check), with no
    pipes and no waiting for the slower slice. Returns the slower one's seconds.
    """
    from rfd_torchrl.eval.closed_loop import wave_seed

    if episodes != 2 * wave:
        raise ValueError(f"the side-by-side ceiling splits the episodes into two waves: {episodes} != 2 x {wave}")
    outs = [ROOT / "outputs" / f"_bench_scale_side_{i}.pt" for i in range(2)]
    procs = [subprocess.Popen([sys.executable, "-c", EVAL, "1", str(wave), str(max_steps), str(out),
                               str(wave_seed(0, i))], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
             for i, out in enumerate(outs)]
    if any(p.wait() != 0 for p in procs):
        raise RuntimeError("a side-by-side evaluation failed")
    got = [torch.load(out, weights_only=True) for out in outs]
    for out in outs:
        out.unlink()
    per_episode = {k: torch.cat([g["per_episode"][k] for g in got]) for k in got[0]["per_episode"]}
    return max(g["seconds"] for g in got), per_episode


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--episodes", type=int, default=32)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--max-steps", type=int, default=150)
    parser.add_argument("--steps", type=int, default=100, help="training updates per measurement")
    parser.add_argument("--batches", type=int, nargs="+", default=[256, 1024], help="global batch sizes")
    parser.add_argument("--stages", type=int, default=4, help="independent stages of the stages part (even)")
    parser.add_argument("--parts", nargs="+", choices=["evaluation", "stages", "training"],
                        default=["evaluation", "stages", "training"])
    args = parser.parse_args()
    torch.set_num_threads(1)
    from rfd_torchrl.utils.io import atomic_write_json
    from rfd_torchrl.utils.versions import library_versions

    result: dict = {"cpus": os.cpu_count(), "versions": library_versions()}
    if "evaluation" in args.parts:
        result["evaluation"] = _evaluation(args)
    if "stages" in args.parts:
        if args.stages < 2 or args.stages % 2:
            raise SystemExit(f"--stages must be even and >= 2 (the ceiling runs half on each process), got {args.stages}")
        result["stages"] = _stages(args)
    if "training" in args.parts:
        result["training"] = _training(args)
    out = ROOT / "outputs" / "bench_scale.json"
    atomic_write_json(out, result)
    if "evaluation" in result:
        ev = result["evaluation"]
        sps = ev["steps_per_second"]
        print(f"evaluation (Lift, {args.episodes} episodes, {ev['simulated_steps']} simulated steps): "
              f"{sps['1']:.1f} -> {sps['2']:.1f} steps/s, {ev['speedup_2_workers']:.2f}x with 2 workers "
              f"(the delay transform in the workers; stepped from this process {sps['2_outside']:.1f} steps/s, "
              f"{ev['speedup_2_workers_delay_outside']:.2f}x); 2 torchrun ranks {sps['2_ranks']:.1f} steps/s, "
              f"{ev['speedup_2_ranks']:.2f}x; its two waves as two independent processes: "
              f"{ev['ceiling_2_processes']:.2f}x (this machine's ceiling), so 2 ranks reach "
              f"{100 * ev['ranks_share_of_ceiling']:.0f}% of it under torchrun and "
              f"{100 * ev['ranks_direct_share_of_ceiling']:.0f}% launched without its agent, 2 workers "
              f"{100 * ev['workers_share_of_ceiling']:.0f}%; same outcomes: {ev['same_outcomes']}")
    if "stages" in result:
        st = result["stages"]
        print(f"stages side by side ({st['stages']} one-wave Lift stages of {st['episodes_per_stage']} episodes): "
              f"2 spread ranks {st['speedup_2_ranks_direct']:.2f}x launched directly, "
              f"{st['speedup_2_ranks_torchrun']:.2f}x under torchrun; ceiling (2 processes, half the stages each) "
              f"{st['ceiling_2_processes']:.2f}x, so {100 * st['direct_share_of_ceiling']:.0f}% / "
              f"{100 * st['torchrun_share_of_ceiling']:.0f}% of it; ranks {st['ranks']['direct']}; "
              f"same outcomes: {st['same_outcomes']}")
    for b, t in result.get("training", {}).get("by_global_batch", {}).items():
        ups = t["updates_per_second"]
        print(f"training, global batch {b}: {ups[1]:.1f} -> {ups[2]:.1f} updates/s, {t['speedup_2_ranks']:.2f}x with 2 ranks")
    print(f"-> {out}")


def _evaluation(args) -> dict:
    """The evaluation half: 1 process, 2 workers (delay transform inside / outside), 2 ranks, the ceiling."""
    # 1 process; 2 workers running the delay transform (the default); 2 workers stepped control step by control
    # step from this process's delay transform (shared buffers); 2 torchrun ranks of one env process each
    runs = {"1": (1, "inside"), "2": (2, "inside"), "2_outside": (2, "outside"), "2_ranks": (1, "ranks"),
            "2_ranks_direct": (1, "ranks_direct")}
    eval_s: dict[str, list[float]] = {k: [] for k in runs}
    side_s: list[float] = []
    outcomes = {}
    for _ in range(args.rounds):
        for k, (w, transport) in runs.items():
            seconds, per_episode = _evaluate(w, args.episodes, args.max_steps, transport)
            eval_s[k].append(seconds)
            outcomes[k] = per_episode
        seconds, outcomes["side"] = _evaluate_side_by_side(args.episodes, args.max_steps, wave=16)
        side_s.append(seconds)
    same = all(torch.equal(outcomes["1"][k], other[k]) for other in outcomes.values() for k in outcomes["1"])
    sim_steps = int(outcomes["1"]["length"].sum())
    best = {k: min(v) for k, v in eval_s.items()}
    ceiling = best["1"] / min(side_s)
    return {"task": "Lift", "episodes": args.episodes, "max_steps": args.max_steps,
            "simulated_steps": sim_steps, "seconds": eval_s, "same_outcomes": same,
            "steps_per_second": {k: sim_steps / s for k, s in best.items()},
            "speedup_2_workers": best["1"] / best["2"],
            "speedup_2_workers_delay_outside": best["1"] / best["2_outside"],
            "speedup_2_ranks": best["1"] / best["2_ranks"],
            "side_by_side_seconds": side_s, "ceiling_2_processes": ceiling,
            "ranks_share_of_ceiling": best["1"] / best["2_ranks"] / ceiling,
            "ranks_direct_share_of_ceiling": best["1"] / best["2_ranks_direct"] / ceiling,
            "workers_share_of_ceiling": best["1"] / best["2"] / ceiling}


def _training(args) -> dict:
    """The training half: updates per second with 1 and 2 gloo ranks at each global batch."""
    train_s = {b: {1: [], 2: []} for b in args.batches}
    for _ in range(args.rounds):
        for b in args.batches:
            for r in (1, 2):
                train_s[b][r].append(_train_seconds(args.steps, r, b))
    training = {b: {"seconds": t, "updates_per_second": {r: args.steps / min(v) for r, v in t.items()},
                    "speedup_2_ranks": min(t[1]) / min(t[2])} for b, t in train_s.items()}
    return {"backbone": "MixerFlowPolicy w64 d3 p5, H=50, obs 33, A=7", "updates": args.steps,
            "by_global_batch": training}


if __name__ == "__main__":
    main()
