"""What every loss of the library shares: one key-configuration style, its input checks, its draws and means.

A loss declares the tensordict entries it reads once, in a nested ``_AcceptedKeys``
dataclass (TorchRL's convention: renamable with ``set_keys``, unknown names raise), and
the scalar entries it writes in ``out_keys``. :class:`KeyedLoss` derives ``in_keys``
from the dataclass, so the two never disagree. One name per key across the losses: the
observation the trained network encodes is ``observation`` (``o-`` for the handoff
losses), the frozen teacher's is ``obs_plus``; the trained network is ``.policy``.

:class:`FlowLoss` adds the flow randomness (noise ``eps`` and time ``tau``, from an
optional ``torch.Generator``) and :func:`masked_mean` the reduction; under data
parallelism the trainer that owns the process group enters
:func:`masked_mean_reduction` (nothing else changes a mean).
"""
from __future__ import annotations

import contextlib
import contextvars
from dataclasses import fields
from typing import Callable, Iterator

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule

from rfd_torchrl.models.interface import FlowPolicy

__all__ = ["KeyedLoss", "FlowLoss", "MissingEntryError", "normalized_chunk", "find_handoff_entry", "require_entries",
           "draw_noise_and_time", "masked_mean", "masked_mean_reduction", "HANDOFF_BATCH_HINT"]

#: Where a loss's handoff batch comes from (quoted by the losses' missing-entry errors).
HANDOFF_BATCH_HINT = (
    "build handoff batches with rfd_torchrl.data.make_training_buffer(demos, horizon=H, batch_size=B, "
    "delays=DelayDistribution.uniform(d_max), bank=teacher_bank) (bank: for RFD / TSS), not the base batches "
    "of make_training_buffer(..., delays=None)"
)


class KeyedLoss(LossModule):
    """A ``LossModule`` whose ``in_keys`` are the fields of its ``_AcceptedKeys`` and whose outputs are ``out_keys``.

    Subclasses define ``_AcceptedKeys`` (a dataclass of ``NestedKey`` defaults,
    ``default_keys = _AcceptedKeys``) and ``out_keys`` (the entries ``forward``
    returns, in order). Optional inputs are listed too: ``in_keys`` says what the loss
    may read. ``renamed_keys`` maps former field names to the current ones:
    :meth:`set_keys` with a former name raises a ``ValueError`` naming the current one.

    Example:
        >>> from dataclasses import dataclass
        >>> class Toy(KeyedLoss):
        ...     @dataclass
        ...     class _AcceptedKeys:
        ...         x: NestedKey = "x"
        ...     default_keys = _AcceptedKeys
        ...     out_keys = ["loss_toy"]
        ...     renamed_keys = {"old_x": "x"}
        >>> toy = Toy()
        >>> toy.set_keys(x=("data", "x"))
        >>> toy.in_keys, toy.out_keys
        ([('data', 'x')], ['loss_toy'])
        >>> toy.set_keys(old_x="y")
        Traceback (most recent call last):
        ...
        ValueError: Toy.set_keys: the key field 'old_x' is now called 'x'; use set_keys(x='y')
    """

    out_keys: list[str] = []
    renamed_keys: dict[str, str] = {}

    @property
    def in_keys(self) -> list[NestedKey]:
        """Every entry the loss may read (the current values of its ``_AcceptedKeys``), in declaration order."""
        return [getattr(self.tensor_keys, f.name) for f in fields(self.tensor_keys)]

    def set_keys(self, **kwargs) -> None:
        """Renames entries (TorchRL's ``LossModule.set_keys``); a former field name raises, naming the current one."""
        for old, value in kwargs.items():
            if old in self.renamed_keys:
                new = self.renamed_keys[old]
                raise ValueError(f"{type(self).__name__}.set_keys: the key field {old!r} is now called {new!r}; "
                                 f"use set_keys({new}={value!r})")
        super().set_keys(**kwargs)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator: set_keys only renames entries


class MissingEntryError(KeyError):
    """A ``KeyError`` for entries a loss needs and the batch lacks; its message reads as written (no quoting).

    Example:
        >>> str(MissingEntryError("needs ('handoff', 'delay')"))
        "needs ('handoff', 'delay')"
    """

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def require_entries(tensordict: TensorDictBase, loss: KeyedLoss, fields_: tuple[str, ...], hint: str) -> None:
    """Raises a :class:`MissingEntryError` (a ``KeyError``) naming the ``tensordict`` entries of ``loss``'s key fields ``fields_`` that are absent.

    Key look-ups only (no host sync). ``hint`` says where a batch with those entries comes from.

    Example:
        >>> from tensordict import TensorDict
        >>> from dataclasses import dataclass
        >>> class Toy(KeyedLoss):
        ...     @dataclass
        ...     class _AcceptedKeys:
        ...         x: NestedKey = ("handoff", "x")
        ...     default_keys = _AcceptedKeys
        >>> require_entries(TensorDict({}, []), Toy(), ("x",), "make one")
        Traceback (most recent call last):
        ...
        rfd_torchrl.objectives.common.MissingEntryError: Toy needs the entries [('handoff', 'x')] (key fields ['x']), missing from the batch (its keys: []); make one
    """
    missing = [f for f in fields_ if getattr(loss.tensor_keys, f) not in tensordict.keys(include_nested=True)]
    if missing:
        present = sorted(tensordict.keys(include_nested=True, leaves_only=True), key=str)
        needed = [getattr(loss.tensor_keys, f) for f in missing]
        raise MissingEntryError(f"{type(loss).__name__} needs the entries {needed} (key fields {missing}), missing "
                                f"from the batch (its keys: {present}); {hint}")


def normalized_chunk(policy: FlowPolicy, chunk: Tensor, key: NestedKey) -> Tensor:
    """``chunk`` ``[..., H, A]`` (physical units, read at ``key``) in ``policy``'s normalised action space.

    Raises with the offending shape unless the last two dimensions are ``(H, A)``.

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> p = MixerFlowPolicy(obs_dim=1, action_dim=2, horizon=3, width=8, depth=1)
        >>> normalized_chunk(p, torch.zeros(4, 3, 2), "chunk").shape
        torch.Size([4, 3, 2])
        >>> normalized_chunk(p, torch.zeros(4, 5, 2), "chunk")
        Traceback (most recent call last):
        ...
        ValueError: chunk at 'chunk' has shape (4, 5, 2), expected [..., H=3, A=2]
    """
    if chunk.shape[-2:] != (policy.horizon, policy.action_dim):
        raise ValueError(
            f"chunk at {key!r} has shape {tuple(chunk.shape)}, "
            f"expected [..., H={policy.horizon}, A={policy.action_dim}]"
        )
    return policy.normalize_action(chunk)


def find_handoff_entry(tensordict: TensorDictBase, root: NestedKey, allowed: list[NestedKey]) -> NestedKey | None:
    """The first leaf of ``tensordict`` under ``root`` that is not in ``allowed``, or ``None``.

    The check behind a loss that must refuse batches of another kind (e.g. the base
    flow-matching loss given handoff tuples); key look-ups only, no host sync.

    Example:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({("handoff", "delay"): torch.zeros(2), "observation": torch.zeros(2)}, [2])
        >>> find_handoff_entry(td, "handoff", ["observation"])
        ('handoff', 'delay')
        >>> find_handoff_entry(td, "handoff", [("handoff", "delay")]) is None
        True
    """
    root = (root,) if isinstance(root, str) else tuple(root)
    allowed = {(k,) if isinstance(k, str) else tuple(k) for k in allowed}
    sub = tensordict.get(root, None)
    if sub is None:
        return None
    if not isinstance(sub, TensorDictBase):
        return None if root in allowed else (root[0] if len(root) == 1 else root)
    for key in sub.keys(include_nested=True, leaves_only=True):
        full = root + ((key,) if isinstance(key, str) else tuple(key))
        if full not in allowed:
            return full
    return None


def draw_noise_and_time(tensordict: TensorDictBase, like: Tensor, noise_key, time_key, time_sampler,
                        generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """``(eps, tau)`` for a loss: fixed entries of the input when present, fresh draws otherwise.

    ``eps`` ``[*B, H, A]`` (the shape of ``like``) is standard normal, ``tau`` ``[*B]`` one
    flow time per chunk from ``time_sampler``; both from ``generator`` (``None``: the
    global torch RNG), noise first.

    Example:
        >>> from tensordict import TensorDict
        >>> from rfd_torchrl.flow import UniformTime
        >>> td = TensorDict({"t": torch.full((2,), 0.5)}, [2])
        >>> eps, tau = draw_noise_and_time(td, torch.zeros(2, 4, 1), "eps", "t", UniformTime())
        >>> eps.shape, tau.tolist()
        (torch.Size([2, 4, 1]), [0.5, 0.5])
    """
    noise = tensordict.get(noise_key, None)
    if noise is None:
        if generator is None:
            noise = torch.randn_like(like)
        else:
            noise = torch.randn(like.shape, dtype=like.dtype, device=like.device, generator=generator)
    tau = tensordict.get(time_key, None)
    if tau is None:
        if generator is None:
            tau = time_sampler(like.shape[:-2], device=like.device)
        else:
            tau = time_sampler(like.shape[:-2], device=like.device, generator=generator)
    return noise, tau.to(like.dtype)


_COUNT_REDUCTION: contextvars.ContextVar[Callable[[Tensor], Tensor] | None] = contextvars.ContextVar(
    "masked_mean_count_reduction", default=None)


@contextlib.contextmanager
def masked_mean_reduction(reduce_count: Callable[[Tensor], Tensor]) -> Iterator[None]:
    """Within the block, :func:`masked_mean` divides by ``reduce_count(valid count)`` instead of the count.

    The data-parallel trainer (:class:`~rfd_torchrl.training.trainer.StepTrainer`) computes
    its losses inside ``masked_mean_reduction(all_reduce_mean)``
    (:func:`~rfd_torchrl.utils.distributed.all_reduce_mean`): rank ``r``'s loss is then
    ``sum_r(valid values) / mean_ranks(valid count)``, whose average over the ranks (DDP's
    gradient average) is the masked mean over the global batch. Every rank must then
    compute the same losses in the same order (each masked mean is one ``all_reduce``).
    The setting is a context variable: it holds for this thread / task and the block only.

    Example:
        >>> with masked_mean_reduction(lambda count: 2 * count):
        ...     float(masked_mean(torch.tensor([[1.0, 3.0]]), torch.tensor([[True, True]])))
        1.0
        >>> float(masked_mean(torch.tensor([[1.0, 3.0]]), torch.tensor([[True, True]])))
        2.0
    """
    if not callable(reduce_count):
        raise TypeError(f"reduce_count must be callable (count -> reduced count), got {reduce_count!r}")
    token = _COUNT_REDUCTION.set(reduce_count)
    try:
        yield
    finally:
        _COUNT_REDUCTION.reset(token)


def masked_mean(values: Tensor, valid: Tensor | None) -> Tensor:
    """Mean of ``values`` ``[*B, H]`` over positions where ``valid`` is ``True``.

    Without a mask it is the plain mean. Fully masked batches give 0 (no NaN). Inside
    :func:`masked_mean_reduction` (a data-parallel trainer) the valid count is reduced
    first (the global batch's mean count per rank).

    Example:
        >>> masked_mean(torch.tensor([[1.0, 3.0]]), torch.tensor([[True, False]]))
        tensor(1.)
    """
    if valid is None:
        return values.mean()
    valid = valid.to(values.dtype)
    count = valid.sum()
    reduce_count = _COUNT_REDUCTION.get()
    if reduce_count is not None:
        count = reduce_count(count.detach())
    return (values * valid).sum() / count.clamp_min(1.0)


class FlowLoss(KeyedLoss):
    """A :class:`KeyedLoss` that trains a flow policy ``.policy`` with noise and flow times from ``generator``.

    Subclasses set ``self.policy`` (the trained :class:`~rfd_torchrl.models.FlowPolicy`),
    ``self.time_sampler`` and ``self.generator`` (``None``: the global torch RNG) and
    declare ``noise`` and ``flow_time`` key fields. :meth:`draw_noise_and_time` gives a
    step's ``(eps, tau)``; :meth:`presample_randomness` writes those draws into a batch
    (the data-parallel trainer draws them for the global batch before sharding it).

    Example:
        >>> from tensordict import TensorDict
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> from rfd_torchrl.objectives import FlowMatchingLoss
        >>> loss = FlowMatchingLoss(MixerFlowPolicy(obs_dim=1, action_dim=2, horizon=4, width=8, depth=1))
        >>> td = loss.presample_randomness(TensorDict({"observation": torch.zeros(3, 1)}, [3]))
        >>> td[loss.tensor_keys.noise].shape, td[loss.tensor_keys.flow_time].shape
        (torch.Size([3, 4, 2]), torch.Size([3]))
    """

    policy: FlowPolicy
    generator: torch.Generator | None = None

    @staticmethod
    def _check_generator(generator) -> torch.Generator | None:
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator or None (the global RNG), got "
                            f"{type(generator).__name__}: {generator!r}")
        return generator

    def draw_noise_and_time(self, tensordict: TensorDictBase, like: Tensor) -> tuple[Tensor, Tensor]:
        """Returns ``(eps, tau)``: the input's fixed entries when present, else draws from ``generator``."""
        k = self.tensor_keys
        return draw_noise_and_time(tensordict, like, k.noise, k.flow_time, self.time_sampler, self.generator)

    def presample_randomness(self, batch: TensorDictBase) -> TensorDictBase:
        """``batch`` with the noise ``[B, H, A]`` and flow time ``[B]`` this loss would draw, for every row."""
        like = torch.empty(*batch.batch_size, self.policy.horizon, self.policy.action_dim, device=batch.device)
        noise, tau = self.draw_noise_and_time(batch, like)
        return batch.set(self.tensor_keys.noise, noise).set(self.tensor_keys.flow_time, tau)
