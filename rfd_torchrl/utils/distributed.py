"""Data-parallel training under ``torchrun``: process group, DDP forward boundary, batch shards, one writer.

The library's trainers (:func:`~rfd_torchrl.training.trainer.make_trainer`, hence every
training stage: base policy, students, resolver) become DDP trainers when a
``torch.distributed`` process group of more than one rank is initialised
(:func:`init_distributed` does it from ``torchrun``'s environment). Their scheme:

* **One global stream, sharded.** Every rank draws the *same* global batch of
  ``batch_size`` rows (the batch source's generators and the global torch RNG are seeded
  identically on every rank), draws the flow noise and flow time of every row
  (:func:`presample_flow_randomness`, exactly the draws the loss would make), and trains on
  its contiguous slice :func:`shard` of ``batch_size / world_size`` rows. DDP averages the
  gradients; masked means (padding, committed prefixes) divide by the valid count of the
  whole global batch: the trainer computes its losses inside
  ``rfd_torchrl.objectives.common.masked_mean_reduction(all_reduce_mean)`` (:func:`all_reduce_mean`),
  so an update is the single-process update on the global batch up to the order of
  floating-point sums. Every rank holds the
  same weights, optimiser, schedule and generator states, so one checkpoint is every
  rank's, and a run is paired with its single-process counterpart row for row.
* **One writer.** Rank 0 logs, draws the progress bar, writes checkpoints and stage
  outputs (:func:`is_main`); every rank resumes from the newest checkpoint
  (shared filesystem).

Outside a process group (or with one rank) nothing changes: :func:`world` is
``World(rank=0, size=1)``.

Example:
    >>> world()
    World(rank=0, size=1, local_rank=0)
    >>> from tensordict import TensorDict
    >>> shard(TensorDict({"x": torch.arange(6)}, [6]), World(rank=1, size=2))["x"].tolist()
    [3, 4, 5]
"""
from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import torch
import torch.distributed as dist
from tensordict import TensorDictBase
from torch import nn

__all__ = ["World", "world", "is_main", "init_distributed", "barrier", "shard", "presample_flow_randomness",
           "LossForwarder", "wrap_ddp", "all_reduce_mean", "rank0_value", "gather_objects", "alone", "group_rank"]

#: Environment variables ``torchrun`` sets for every rank.
TORCHRUN_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")


@dataclass(frozen=True)
class World:
    """This process's place among the ranks: ``rank`` of ``size``, ``local_rank`` on its node.

    Example:
        >>> World(rank=0, size=2).main, World(rank=1, size=2).main
        (True, False)
    """

    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """Rank 0: the one that writes."""
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        """More than one rank."""
        return self.size > 1


#: Set by :func:`alone`: the world this process acts in while it runs a stage by itself.
_ALONE: World | None = None


def world() -> World:
    """The initialised process group's rank and size (``World()`` without one; one rank inside :func:`alone`).

    Example:
        >>> world().size
        1
    """
    if _ALONE is not None:
        return _ALONE
    if not (dist.is_available() and dist.is_initialized()):
        return World()
    return World(rank=dist.get_rank(), size=dist.get_world_size(),
                 local_rank=int(os.environ.get("LOCAL_RANK", dist.get_rank())))


def group_rank() -> tuple[int, int]:
    """``(rank, world size)`` of this process in the process group, also inside :func:`alone` (``(0, 1)`` without one).

    Example:
        >>> group_rank()
        (0, 1)
    """
    if not (dist.is_available() and dist.is_initialized()):
        return 0, 1
    return dist.get_rank(), dist.get_world_size()


@contextlib.contextmanager
def alone():
    """Within the block this rank acts as a process of its own: :func:`world` is one rank (rank 0, this ``local_rank``).

    For a stage one rank runs by itself while the others run other stages
    (:class:`~rfd_torchrl.pipeline.lanes.StageLanes`' spread stages): it writes its own
    outputs (:func:`is_main` is true), takes no collective decision
    (:func:`rank0_value`, :func:`barrier` and :func:`gather_objects` are local) and shards
    nothing; its devices stay this rank's. :func:`group_rank` still names the rank.

    Example:
        >>> with alone():
        ...     world(), is_main()
        (World(rank=0, size=1, local_rank=0), True)
    """
    global _ALONE
    previous = _ALONE
    _ALONE = World(rank=0, size=1, local_rank=world().local_rank)
    try:
        yield
    finally:
        _ALONE = previous


def is_main() -> bool:
    """``True`` on rank 0 and outside a process group: the process that logs and writes.

    Example:
        >>> is_main()
        True
    """
    return world().main


def init_distributed(backend: str | None = None, *, timeout_s: float = 4 * 3600) -> World:
    """Joins ``torchrun``'s process group (from ``RANK`` / ``WORLD_SIZE`` / ``MASTER_*``), if launched by it.

    ``backend``: ``"gloo"`` (CPU) or ``"nccl"`` (GPUs); ``None`` picks NCCL when CUDA is
    available, else gloo. With NCCL each rank uses GPU ``LOCAL_RANK``. ``timeout_s`` bounds
    how long a rank waits for the others, e.g. while rank 0 alone runs a stage that is not
    data-parallel (hours, not torch's default 30 minutes). Without ``torchrun``'s variables,
    or with ``WORLD_SIZE=1``, no group is created and ``World()`` is returned; an already
    initialised group is kept.

    Example:
        >>> init_distributed() if "WORLD_SIZE" not in os.environ else World()
        World(rank=0, size=1, local_rank=0)
    """
    if dist.is_initialized():
        return world()
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return World()
    missing = [v for v in TORCHRUN_VARS if v not in os.environ]
    if missing:
        raise RuntimeError(f"WORLD_SIZE={os.environ['WORLD_SIZE']!r} but {missing} are not set: launch with "
                           "`torchrun --nproc_per_node N ...`")
    if backend is None:
        backend = "nccl" if torch.cuda.is_available() else "gloo"
    if backend not in ("gloo", "nccl"):
        raise ValueError(f"backend must be 'gloo' or 'nccl', got {backend!r}")
    if backend == "nccl":
        torch.cuda.set_device(int(os.environ["LOCAL_RANK"]))
    dist.init_process_group(backend=backend, timeout=timedelta(seconds=float(timeout_s)))
    return world()


def barrier() -> None:
    """Waits for every rank (nothing outside a process group).

    Example:
        >>> barrier()
    """
    if world().distributed:
        dist.barrier()


def rank0_value(value: Any) -> Any:
    """Rank 0's ``value`` on every rank (``value`` itself outside a process group): one decision for all.

    E.g. whether a stage is already finished: a rank that looks later could see the
    ``stage.json`` rank 0 has just written and skip a stage the others run.

    Example:
        >>> rank0_value(3)
        3
    """
    if not world().distributed:
        return value
    box = [value]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def gather_objects(value: Any) -> list:
    """Every rank's ``value``, in rank order, on every rank (``[value]`` outside a process group).

    Picklable values only (``torch.distributed.all_gather_object``); used to collect the
    waves of a sharded evaluation (:func:`rfd_torchrl.eval.closed_loop.evaluate`).

    Example:
        >>> gather_objects({"wave": 0})
        [{'wave': 0}]
    """
    if not world().distributed:
        return [value]
    out: list = [None] * dist.get_world_size()
    dist.all_gather_object(out, value)
    return out


def shard(batch: TensorDictBase, where: World | None = None) -> TensorDictBase:
    """Rank ``where.rank``'s contiguous slice of a global batch (its first dimension, split evenly).

    Raises ``ValueError`` naming the sizes when the batch does not split evenly: uneven
    shards would weigh rows differently in DDP's gradient average.

    Example:
        >>> from tensordict import TensorDict
        >>> shard(TensorDict({"x": torch.arange(4)}, [4]), World(rank=0, size=2))["x"].tolist()
        [0, 1]
    """
    where = world() if where is None else where
    if not where.distributed:
        return batch
    n = batch.batch_size[0]
    if n % where.size:
        raise ValueError(f"the global batch of {n} rows does not split evenly over {where.size} ranks; "
                         f"choose batch_size as a multiple of the world size")
    per = n // where.size
    return batch[where.rank * per:(where.rank + 1) * per]


def presample_flow_randomness(loss_module: nn.Module, batch: TensorDictBase) -> TensorDictBase:
    """Writes the flow noise ``eps`` and flow time ``tau`` a flow loss would draw into ``batch``, for every row.

    The library's flow losses (:class:`~rfd_torchrl.objectives.common.FlowLoss`:
    flow matching, TT-RTC, TSS, RFD) read fixed ``tensor_keys.noise`` /
    ``tensor_keys.flow_time`` entries when present and otherwise draw them (from their
    ``generator``, by default the global torch RNG); their ``presample_randomness`` makes
    exactly those draws (a ``[B, H, A]`` standard normal, then the loss's time sampler) on
    the whole global batch, so that a shard's rows get the values the single-process loss
    gives them. A loss without that method (the resolver's) is left as it is.

    Example:
        >>> from tensordict import TensorDict
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> from rfd_torchrl.objectives import FlowMatchingLoss
        >>> loss = FlowMatchingLoss(MixerFlowPolicy(obs_dim=1, action_dim=2, horizon=4, width=8, depth=1))
        >>> td = presample_flow_randomness(loss, TensorDict({"observation": torch.zeros(3, 1)}, [3]))
        >>> td[loss.tensor_keys.noise].shape, td[loss.tensor_keys.flow_time].shape
        (torch.Size([3, 4, 2]), torch.Size([3]))
    """
    presample = getattr(loss_module, "presample_randomness", None)
    return batch if presample is None else presample(batch)


class LossForwarder(nn.Module):
    """DDP's forward boundary around a TorchRL loss module: ``forward(batch) -> loss_module(batch)``.

    DDP reduces the gradients of the parameters its wrapped module's ``forward`` used;
    wrapping this forwarder rather than the loss module keeps the loss module's own
    state-dict keys (checkpoints are the single-process ones).

    Example:
        >>> from tensordict import TensorDict
        >>> lin = nn.Linear(1, 1)
        >>> class Loss(nn.Module):
        ...     def forward(self, td): return TensorDict({"loss_x": lin(td["x"]).sum()}, [])
        >>> LossForwarder(Loss())(TensorDict({"x": torch.ones(2, 1)}, [2]))["loss_x"].requires_grad
        True
    """

    def __init__(self, loss_module: nn.Module):
        super().__init__()
        self.loss_module = loss_module

    def forward(self, batch: TensorDictBase) -> Any:
        return self.loss_module(batch)


def wrap_ddp(loss_module: nn.Module) -> nn.Module:
    """``DistributedDataParallel(LossForwarder(loss_module))`` on this rank's device (GPU ``LOCAL_RANK`` with CUDA).

    Parameters that need no gradient (a frozen teacher, the resolver's frozen VLA
    features) are not reduced. Only inside an initialised process group.
    """
    from torch.nn.parallel import DistributedDataParallel

    if not world().distributed:
        raise RuntimeError("wrap_ddp needs an initialised process group of more than one rank (init_distributed)")
    kwargs = {}
    device = next((p.device for p in loss_module.parameters()), torch.device("cpu"))
    if device.type == "cuda":
        kwargs.update(device_ids=[device.index], output_device=device.index)
    return DistributedDataParallel(LossForwarder(loss_module), broadcast_buffers=False, gradient_as_bucket_view=True, **kwargs)


def all_reduce_mean(values: torch.Tensor) -> torch.Tensor:
    """The mean of ``values`` over the ranks (``values`` itself outside a process group).

    Example:
        >>> all_reduce_mean(torch.tensor([1.0, 2.0])).tolist()
        [1.0, 2.0]
    """
    if not world().distributed:
        return values
    out = values.clone()
    dist.all_reduce(out)
    return out / dist.get_world_size()
