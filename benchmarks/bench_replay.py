"""Training batches per second: ``make_training_buffer`` (a TorchRL ReplayBuffer) versus the reference routes.

    python benchmarks/bench_replay.py [--repeats 200] [--threads 1] [--memmap]

Three training stages draw their batches two ways each (the library's
``make_training_buffer`` and the former direct samplers kept in
``tests/handoff_reference.py``), from a demonstration set shaped
like the main job's (256 episodes of 280-320 steps, 7-d observations, 2-d actions),
``H = 50``, batch 256:

* base policy: ``BaseBatchSampler.sample()`` versus ``make_training_buffer(delays=None)``;
* TT-RTC: ``HandoffSampler.sample()`` (``d ~ U{0..10}``) versus
  ``make_training_buffer(delays=...)``;
* RFD / TSS: ``HandoffSampler.sample()`` plus a bank lookup at ``o+`` (``bank.sample``)
  versus ``make_training_buffer(delays=..., bank=...)``, with a bank of ``M = 8``
  chunks per stored step (random values written in :class:`TeacherBank`'s layout: the
  sampling cost does not depend on what the chunks hold).

Also shown: the reference ``make_handoff_buffer`` (a ``TensorStorage`` route, TT-RTC
batches). Each pair is first checked to give the same batches. Timings interleave every
route round-robin, so drift on a shared machine affects them alike; the ratios
(replay buffer over direct, > 1 is faster) are the claim, absolute times indicative.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

import torch
from tensordict import MemoryMappedTensor, TensorDict

from rfd_torchrl import keys
from timing import interleaved
from rfd_torchrl.data.demos import Demonstrations
from rfd_torchrl.data.replay import make_training_buffer
from rfd_torchrl.data.teacher_bank import TeacherBank
from rfd_torchrl.delays import DelayDistribution

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from handoff_reference import BaseBatchSampler, HandoffSampler, make_handoff_buffer  # noqa: E402

H, D_MAX, OBS, A, M = 50, 10, 7, 2, 8


def _demos(storage_dir=None, *, episodes: int = 256) -> Demonstrations:
    g = torch.Generator().manual_seed(0)
    lengths = torch.randint(280, 321, (episodes,), generator=g).tolist()
    eps = [TensorDict({"observation": torch.randn(n, OBS, generator=g), "action": torch.randn(n, A, generator=g)}, [n])
           for n in lengths]
    return Demonstrations.from_episodes(eps, storage_dir=storage_dir)


def _random_bank(root: Path, num_obs: int) -> TeacherBank:
    """A complete bank ``[num_obs, M, H, A]`` of random chunks in TeacherBank's on-disk layout."""
    path = root / "bank"
    path.mkdir(parents=True)
    chunks = MemoryMappedTensor.empty(torch.Size([num_obs, M, H, A]), dtype=torch.float32,
                                      filename=path / "chunks.memmap")
    g = torch.Generator().manual_seed(1)
    for lo in range(0, num_obs, 8192):
        chunks[lo : lo + 8192] = torch.randn(chunks[lo : lo + 8192].shape, generator=g)
    done = MemoryMappedTensor.empty(torch.Size([1]), dtype=torch.bool, filename=path / "done.memmap")
    done.fill_(True)
    (path / "meta.json").write_text(json.dumps(dict(teacher="random", num_samples=M, num_steps=0, seed=0,
                                                    batch_size=num_obs, num_batches=1, shape=[num_obs, M, H, A])))
    return TeacherBank(path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--memmap", action="store_true", help="demonstrations memory-mapped on disk, not in RAM")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    delays = DelayDistribution.uniform(D_MAX)
    n = args.batch
    with tempfile.TemporaryDirectory() as tmp:
        demos = _demos(f"{tmp}/demos" if args.memmap else None)
        bank = _random_bank(Path(tmp), demos.num_steps)
        print(f"training batches: {demos.num_episodes} episodes, {demos.num_steps} steps "
              f"({'memmap' if args.memmap else 'RAM'}), H={H}, d_max={D_MAX}, batch {n}, bank M={M}, "
              f"{args.threads} thread(s), {args.repeats} repeats")

        base_direct = BaseBatchSampler(demos, horizon=H, batch_size=n, seed=0)
        base_rb = make_training_buffer(demos, horizon=H, batch_size=n, seed=0)
        tt_direct = HandoffSampler(demos, horizon=H, delays=delays, batch_size=n, seed=0)
        tt_rb = make_training_buffer(demos, horizon=H, delays=delays, batch_size=n, seed=0)
        tt_old = make_handoff_buffer(demos, horizon=H, delays=delays, batch_size=n, seed=0)
        rfd_sampler = HandoffSampler(demos, horizon=H, delays=delays, batch_size=n, seed=0)
        rfd_gen = torch.Generator().manual_seed(1)
        starts = demos.starts

        def rfd_direct():  # reference handoffs plus the bank's own draw
            td = rfd_sampler.sample()
            flat = starts[td["episode"]] + td["step"]
            td.set(keys.TEACHER_CHUNK, bank.sample(flat, generator=rfd_gen))
            return td

        rfd_rb = make_training_buffer(demos, horizon=H, delays=delays, batch_size=n, seed=0, bank=bank)
        tt_ref = HandoffSampler(demos, horizon=H, delays=delays, batch_size=n, seed=0)  # tt_old's reference
        for _ in range(3):
            for a, b in ((base_direct.sample(), base_rb.sample()), (tt_direct.sample(), tt_rb.sample()),
                         (tt_ref.sample(), tt_old.sample()), (rfd_direct(), rfd_rb.sample())):
                assert set(a.keys(True, True)) == set(b.keys(True, True)) and (a == b).all(), "routes must agree"

        routes = {
            ("base", "BaseBatchSampler"): base_direct.sample,
            ("base", "make_training_buffer"): base_rb.sample,
            ("ttrtc", "HandoffSampler"): tt_direct.sample,
            ("ttrtc", "make_training_buffer"): tt_rb.sample,
            ("ttrtc", "make_handoff_buffer (TensorStorage)"): tt_old.sample,
            ("rfd", "HandoffSampler + bank.sample"): rfd_direct,
            ("rfd", "make_training_buffer(bank=)"): rfd_rb.sample,
        }
        times = interleaved({f"{s}/{r}": fn for (s, r), fn in routes.items()}, args.repeats, warmup=5)
        print(f"{'stage':<6} {'route':<38} {'batches/s':>10} {'ratio to direct':>16}")
        for stage in ("base", "ttrtc", "rfd"):
            names = [r for (s, r) in routes if s == stage]
            ref = statistics.median(times[f"{stage}/{names[0]}"])
            for r in names:
                med = statistics.median(times[f"{stage}/{r}"])
                print(f"{stage:<6} {r:<38} {1 / med:10.1f} {ref / med:16.2f}")


if __name__ == "__main__":
    main()
