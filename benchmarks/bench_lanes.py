"""Why the main job runs independent stages in one-thread worker processes (``workers=2``).

Measures, side by side in one run on this machine:

1. the training step of the main job's backbone (``MixerFlowPolicy`` w64 d3 p5, H = 50,
   batch 256, flow matching) in one process with 1 and with 2 torch threads, and the
   throughput of two one-thread processes stepping at the same time;
2. with ``--job smoke``, the main job's smoke size from scratch with ``workers=1``
   (``threads=2``) and with ``workers=2``, in fresh output folders, and the ratio of
   their wall times.

    python benchmarks/bench_lanes.py               # (1), about a minute
    python benchmarks/bench_lanes.py --job smoke   # (1) and (2), a few minutes more
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

STEP = r"""
import sys, time, torch
torch.set_num_threads(int(sys.argv[1]))
from rfd_torchrl.models import MixerFlowPolicy
from rfd_torchrl.objectives import FlowMatchingLoss
from rfd_torchrl.training import OptimConfig, make_optimizer
torch.manual_seed(0)
policy = MixerFlowPolicy(obs_dim=7, action_dim=2, horizon=50, width=64, depth=3, patch=5, time_dim=16)
loss = FlowMatchingLoss(policy)
opt, sched = make_optimizer(loss.parameters(), OptimConfig(), 1000)
batch = {"observation": torch.randn(256, 7), ("vla_action", "chunk"): torch.randn(256, 50, 2)}
from tensordict import TensorDict
batch = TensorDict(batch, [256])
def step():
    out = loss(batch)["loss_flow"]; opt.zero_grad(); out.backward(); opt.step(); sched.step()
for _ in range(5): step()
t = time.perf_counter()
for _ in range(int(sys.argv[2])): step()
print((time.perf_counter() - t) / int(sys.argv[2]))
"""


def _step_seconds(threads: int, steps: int, copies: int = 1) -> list[float]:
    """Seconds per training step of ``copies`` processes started together, each with ``threads`` threads."""
    procs = [subprocess.Popen([sys.executable, "-c", STEP, str(threads), str(steps)], cwd=ROOT, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL) for _ in range(copies)]
    return [float(p.communicate()[0].strip().splitlines()[-1]) for p in procs]


def _job_seconds(workers: int, threads: int) -> float:
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        subprocess.run([sys.executable, "recipes/rfd_pr.py", "size=smoke", f"workers={workers}", f"threads={threads}",
                        f"out_root={out}", "progress=false", f"hydra.run.dir={out}/hydra"], cwd=ROOT, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=40, help="timed training steps per process")
    parser.add_argument("--job", choices=["none", "smoke"], default="none", help="also time the smoke job")
    args = parser.parse_args()

    one = _step_seconds(1, args.steps)[0]
    two = _step_seconds(2, args.steps)[0]
    pair = _step_seconds(1, args.steps, copies=2)
    print("training step, main job's backbone (batch 256):")
    print(f"  1 process, 1 thread : {1e3 * one:7.1f} ms/step   throughput 1.00x")
    print(f"  1 process, 2 threads: {1e3 * two:7.1f} ms/step   throughput {one / two:.2f}x")
    print(f"  2 processes, 1 thread each, together: {1e3 * pair[0]:.1f} / {1e3 * pair[1]:.1f} ms/step   "
          f"throughput {sum(one / p for p in pair):.2f}x")
    if args.job == "smoke":
        seq = _job_seconds(workers=1, threads=2)
        par = _job_seconds(workers=2, threads=2)
        print(f"smoke job from scratch: workers=1 {seq:.0f} s, workers=2 {par:.0f} s, speed-up {seq / par:.2f}x")


if __name__ == "__main__":
    main()
