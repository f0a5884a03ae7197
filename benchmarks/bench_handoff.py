"""Handoff batches per second: the library's replay buffer versus the reference routes, measured in one run.

    python benchmarks/bench_handoff.py [--repeats 200] [--threads 2]

Four routes draw handoff batches (``H = 50``, ``d ~ U{0..10}``, batch 256) from a
demonstration set shaped like the main job's (256 episodes of 150-300 steps,
observation 7, action 2), in RAM and memory-mapped on disk, and from one with camera
observations (64 episodes, ``3 x 64 x 64`` uint8 images, in RAM):

1. ``make_training_buffer``: the library's route (a TorchRL ``ReplayBuffer`` whose
   ``DemoWindowStorage`` gathers only the rows a batch reads); the ratios are to it.
2. ``HandoffSampler`` (reference, ``tests/handoff_reference.py``): direct gathers of two
   observation rows and ``H + 1`` action rows per example (same batches, checked).
3. ``make_handoff_buffer`` (reference): a ``ReplayBuffer`` on a plain ``TensorStorage``,
   with the ``HandoffWindowTransform`` assembling the tuple (same batches, checked).
4. ``ActionChunkTransform`` on gathered windows: what reusing TorchRL's chunking would
   cost (gather ``H`` steps per example with their done flags, chunk every step of
   the window, keep the first chunk), for the chunk alone.

Timings interleave the routes so that drift on a shared machine affects them alike;
the ratios are the claim, absolute times indicative.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.envs.transforms import ActionChunkTransform

from rfd_torchrl import keys
from timing import interleaved
from rfd_torchrl.data.demos import Demonstrations
from rfd_torchrl.data.replay import make_training_buffer
from rfd_torchrl.delays import DelayDistribution

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from handoff_reference import HandoffSampler, make_handoff_buffer  # noqa: E402

H, D_MAX, OBS, A = 50, 10, 7, 2
IMAGE = (3, 64, 64)  # a camera observation (uint8), as in the simulator tiers


def _demos(storage_dir=None, *, episodes: int = 256, image: bool = False) -> Demonstrations:
    g = torch.Generator().manual_seed(0)
    lengths = torch.randint(150, 301, (episodes,), generator=g).tolist()

    def obs(n):
        if image:
            return torch.randint(0, 256, (n, *IMAGE), generator=g, dtype=torch.uint8)
        return torch.randn(n, OBS, generator=g)

    eps = [TensorDict({"observation": obs(n), "action": torch.randn(n, A, generator=g)}, [n]) for n in lengths]
    return Demonstrations.from_episodes(eps, storage_dir=storage_dir)


def _chunk_transform_route(sampler: HandoffSampler, transform: ActionChunkTransform):
    demos = sampler.demos
    done = torch.zeros(demos.num_steps, 1, dtype=torch.bool)
    done[demos.ends - 1] = True

    def run():
        e, t, d = sampler.index_sampler.draw(sampler.batch_size)
        window = sampler.index_sampler.window(e, t, d)[:, 1 : H + 1]  # the H clamped chunk indices
        td = TensorDict({"action": demos.actions[window], ("next", "done"): done[window]}, window.shape)
        return transform(td)["vla_action", "chunk"][:, 0]

    return run


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--batch", type=int, default=256)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    delays = DelayDistribution.uniform(D_MAX)
    print(f"handoff batches, H={H}, d_max={D_MAX}, batch {args.batch}, {args.threads} threads, {args.repeats} repeats")
    print(f"{'storage':<8} {'route':<48} {'batches/s':>10} {'ratio to library':>17}")
    with tempfile.TemporaryDirectory() as tmp:
        sets = (("RAM", lambda: _demos()), ("memmap", lambda: _demos(f"{tmp}/demos")),
                ("image", lambda: _demos(episodes=64, image=True)))
        for name, make in sets:
            demos = make()
            library = make_training_buffer(demos, horizon=H, delays=delays, batch_size=args.batch, seed=0)
            direct = HandoffSampler(demos, horizon=H, delays=delays, batch_size=args.batch, seed=0)
            buffer = make_handoff_buffer(demos, horizon=H, delays=delays, batch_size=args.batch, seed=0)
            for _ in range(3):
                a, b, c = library.sample(), direct.sample(), buffer.sample()
                assert (a == b).all() and (a == c).all(), "the routes must give the same batches"
                assert keys.DEMO_CHUNK in a.keys(include_nested=True)
            chunked = HandoffSampler(demos, horizon=H, delays=delays, batch_size=args.batch, seed=0)
            times = interleaved({
                "make_training_buffer (library)": library.sample,
                "HandoffSampler (reference, direct gathers)": direct.sample,
                "make_handoff_buffer (reference, TensorStorage)": buffer.sample,
                "ActionChunkTransform on windows (chunk only)": _chunk_transform_route(
                    chunked, ActionChunkTransform(chunk_size=H)),
            }, args.repeats, warmup=5)
            ref = statistics.median(times["make_training_buffer (library)"])
            for route, ts in times.items():
                med = statistics.median(ts)
                print(f"{name:<8} {route:<48} {1 / med:10.1f} {ref / med:17.2f}")


if __name__ == "__main__":
    main()
