"""Teacher banks: ``M`` chunks from the frozen VLA for every logged observation (paper App. D.2).

RFD draws one of ``M = 8`` bank chunks per training example as the teacher chunk
``B_V`` at ``o+``; the resolver's targets are the moments of ``M = 32`` chunks. Banks
are computed in batches with a progress bar into a memory-mapped tensor
``[num_obs, M, H, A]`` (physical units) next to a per-batch completion flag, so an
interrupted build resumes without recomputing finished batches. Each batch draws its
noise from a generator seeded by ``(seed, batch index)``, so a resumed bank equals an
uninterrupted one bit for bit. A bank lives in a folder named after the teacher's
weights (a hash of its ``state_dict``), ``M``, ``N`` and the seed: rerunning with the
same teacher reuses it.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
from tensordict import MemoryMappedTensor
from torch import Tensor
from tqdm.auto import tqdm

from rfd_torchrl.models.interface import FlowPolicy
from rfd_torchrl.modules.sampler import sample_chunks
from rfd_torchrl.utils.checks import check_int
from rfd_torchrl.utils.distributed import barrier, world
from rfd_torchrl.utils.io import atomic_write_json

__all__ = ["TeacherBank", "teacher_fingerprint"]


def teacher_fingerprint(policy: torch.nn.Module) -> str:
    """A short hash of a module's ``state_dict`` (names, shapes, values): the teacher's key.

    Example:
        >>> a = torch.nn.Linear(2, 2)
        >>> teacher_fingerprint(a) == teacher_fingerprint(a), len(teacher_fingerprint(a))
        (True, 16)
    """
    h = hashlib.sha256()
    for name, value in sorted(policy.state_dict().items()):
        h.update(name.encode())
        t = value.detach().cpu().contiguous()
        h.update(str((tuple(t.shape), str(t.dtype))).encode())
        h.update(t.view(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()[:16]


class TeacherBank:
    """``M`` teacher chunks per observation, memory-mapped on disk; build with :meth:`build`.

    Attributes:
        chunks: ``[num_obs, M, H, A]`` memory-mapped tensor (physical units).
        meta: the build settings (teacher fingerprint, ``M``, ``N``, seed, batch size).

    Example:
        >>> import tempfile
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> vla = MixerFlowPolicy(obs_dim=2, action_dim=2, horizon=4, width=8, depth=1)
        >>> bank = TeacherBank.build(vla, torch.randn(10, 2), num_samples=3, root=tempfile.mkdtemp(),
        ...                          batch_size=4, progress=False)
        >>> bank.chunks.shape, bank.sample(torch.tensor([0, 9])).shape
        (torch.Size([10, 3, 4, 2]), torch.Size([2, 4, 2]))
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        meta_file = self.path / "meta.json"
        if not meta_file.exists():
            raise FileNotFoundError(f"no teacher bank at {self.path} (missing meta.json)")
        self.meta = json.loads(meta_file.read_text())
        shape = torch.Size(self.meta["shape"])
        self.chunks = MemoryMappedTensor.from_filename(self.path / "chunks.memmap", dtype=torch.float32, shape=shape)
        self.done = MemoryMappedTensor.from_filename(
            self.path / "done.memmap", dtype=torch.bool, shape=torch.Size([self.meta["num_batches"]])
        )

    @property
    def complete(self) -> bool:
        """Whether every batch has been computed."""
        return bool(self.done.all())

    @staticmethod
    def folder_name(teacher: FlowPolicy, num_obs: int, num_samples: int, num_steps: int, seed: int) -> str:
        """The bank's folder name: teacher fingerprint and build settings."""
        return f"teacher-{teacher_fingerprint(teacher)}-n{num_obs}-M{num_samples}-N{num_steps}-seed{seed}"

    @classmethod
    def build(
        cls,
        teacher: FlowPolicy,
        observations,
        *,
        num_samples: int,
        root: str | Path,
        num_steps: int = 10,
        batch_size: int = 256,
        seed: int = 0,
        progress: bool = True,
        max_batches: int | None = None,
    ) -> "TeacherBank":
        """Computes (or resumes, or reuses) the bank of ``teacher`` at ``observations``.

        Args:
            teacher: the frozen VLA (any :class:`FlowPolicy`).
            observations: ``[num_obs, ...]`` tensor or tensordict, sliceable by rows.
            num_samples: ``M`` chunks per observation.
            root: parent folder; the bank goes to ``root / folder_name(...)``.
            batch_size: observations per batch (one encode each, ``M`` samples sharing it).
            max_batches: stop after computing this many new batches (to bound a stage's
                time; the rest is computed by a later call).

        Data-parallel (several ``torch.distributed`` ranks, one node or a shared
        filesystem with coherent memory maps): rank 0 creates the bank, rank ``r`` computes
        the missing batches ``b = r (mod world_size)`` into the same memory-mapped files (batch
        ``b``'s noise comes from its own seed, so the bank is the single-process one), and
        all return once every batch is written.
        """
        check_int("num_samples (M)", num_samples, 1)  # validated only: the values name the bank's folder
        check_int("batch_size", batch_size, 1)
        if max_batches is not None:
            check_int("max_batches", max_batches, 0)
        num_obs = len(observations)
        if num_obs < 1:
            raise ValueError(f"need at least one observation to build a teacher bank, got {num_obs} (observations of "
                             f"type {type(observations).__name__})")
        path = Path(root) / cls.folder_name(teacher, num_obs, num_samples, num_steps, seed)
        num_batches = -(-num_obs // batch_size)
        shape = [num_obs, int(num_samples), teacher.horizon, teacher.action_dim]
        where = world()
        if where.main and not (path / "meta.json").exists():
            path.mkdir(parents=True, exist_ok=True)
            MemoryMappedTensor.empty(torch.Size(shape), dtype=torch.float32, filename=path / "chunks.memmap")
            done = MemoryMappedTensor.empty(torch.Size([num_batches]), dtype=torch.bool, filename=path / "done.memmap")
            done.fill_(False)
            meta = dict(
                teacher=teacher_fingerprint(teacher), num_samples=int(num_samples), num_steps=int(num_steps),
                seed=int(seed), batch_size=int(batch_size), num_batches=num_batches, shape=shape,
            )
            atomic_write_json(path / "meta.json", meta)  # written last: the bank exists from here on
        barrier()  # data-parallel: rank 0 has created the files
        bank = cls(path)
        if bank.meta["batch_size"] != batch_size:
            raise ValueError(f"bank at {path} was built with batch_size={bank.meta['batch_size']}, got {batch_size}")
        # data-parallel: rank r owns the batches b = r (mod world size), whichever are already done
        todo = [b for b in range(num_batches) if b % where.size == where.rank and not bool(bank.done[b])]
        if max_batches is not None:
            todo = todo[: -(-int(max_batches) // where.size)]
        was_training = teacher.training
        teacher.eval()
        with torch.no_grad():
            for b in tqdm(todo, desc=f"teacher bank M={num_samples}", disable=not progress, mininterval=1.0):
                lo, hi = b * batch_size, min((b + 1) * batch_size, num_obs)
                gen = torch.Generator().manual_seed(int(seed) * 1_000_003 + b)
                context = teacher.expand_context(teacher.encode(observations[lo:hi]), num_samples)
                noise = torch.randn((hi - lo, num_samples, teacher.horizon, teacher.action_dim), generator=gen)
                noise = noise.to(next(iter(context.values(include_nested=True, leaves_only=True))).device)
                chunk = teacher.unnormalize_action(sample_chunks(teacher, context, num_steps=num_steps, noise=noise))
                bank.chunks[lo:hi] = chunk.cpu()
                bank.done[b] = True  # after the data: a crash in between recomputes this batch
        teacher.train(was_training)
        barrier()  # every rank's batches are in the shared memory-mapped files
        return bank

    def sample(self, index: Tensor, *, generator: torch.Generator | None = None, num_samples: int | None = None
               ) -> Tensor:
        """One of the ``M`` chunks per requested observation, uniformly: ``[len(index), H, A]``.

        ``num_samples = m <= M`` draws among the first ``m`` chunks only (a smaller bank).
        """
        if not self.complete:
            raise RuntimeError(f"teacher bank at {self.path} is incomplete; finish it with TeacherBank.build(...)")
        m = self.chunks.shape[1] if num_samples is None else check_int("num_samples", num_samples, 1)
        if m > self.chunks.shape[1]:
            raise ValueError(f"num_samples must be in [1, M={self.chunks.shape[1]}], got {num_samples!r}; a bank "
                             f"cannot serve more chunks per observation than it holds")
        pick = torch.randint(0, m, (len(index),), generator=generator)
        return self.chunks[index.cpu(), pick].clone()
