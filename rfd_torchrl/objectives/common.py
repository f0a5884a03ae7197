"""What every loss of the library shares: one key-configuration style, and its input checks.

A loss declares the tensordict entries it reads once, in a nested ``_AcceptedKeys``
dataclass (TorchRL's convention: renamable with ``set_keys``, unknown names raise), and
the scalar entries it writes in ``out_keys``. :class:`KeyedLoss` derives ``in_keys``
from the dataclass, so the two never disagree.
"""
from __future__ import annotations

from dataclasses import fields

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule

from rfd_torchrl.models.interface import FlowPolicy

__all__ = ["KeyedLoss", "normalized_chunk", "find_handoff_entry"]


class KeyedLoss(LossModule):
    """A ``LossModule`` whose ``in_keys`` are the fields of its ``_AcceptedKeys`` and whose outputs are ``out_keys``.

    Subclasses define ``_AcceptedKeys`` (a dataclass of ``NestedKey`` defaults,
    ``default_keys = _AcceptedKeys``) and ``out_keys`` (the entries ``forward``
    returns, in order). Optional inputs are listed too: ``in_keys`` says what the loss
    may read.

    Example:
        >>> from dataclasses import dataclass
        >>> class Toy(KeyedLoss):
        ...     @dataclass
        ...     class _AcceptedKeys:
        ...         x: NestedKey = "x"
        ...     default_keys = _AcceptedKeys
        ...     out_keys = ["loss_toy"]
        >>> toy = Toy()
        >>> toy.set_keys(x=("data", "x"))
        >>> toy.in_keys, toy.out_keys
        ([('data', 'x')], ['loss_toy'])
    """

    out_keys: list[str] = []

    @property
    def in_keys(self) -> list[NestedKey]:
        """Every entry the loss may read (the current values of its ``_AcceptedKeys``), in declaration order."""
        return [getattr(self.tensor_keys, f.name) for f in fields(self.tensor_keys)]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator: set_keys only renames entries


def normalized_chunk(policy: FlowPolicy, chunk: Tensor, key: NestedKey) -> Tensor:
    """``chunk`` ``[..., H, A]`` (physical units, read at ``key``) in ``policy``'s normalised action space.

    Raises with the offending shape unless the last two dimensions are ``(H, A)``.

    Example:
        >>> import torch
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
        >>> import torch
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
