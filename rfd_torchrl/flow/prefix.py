"""Delay-aligned chunk surgery: shifting a chunk behind a committed prefix.

RFD and teacher-sample supervision (paper Sec. 4.1) build the student's input by
placing the first ``H - d`` positions of a teacher chunk behind the prefix,
``[P; x[0:H-d]]``; the student's positions ``d:H`` then line up with the teacher's
``0:H-d``. With a delay per example these are gathers with static shapes.
"""
from __future__ import annotations

import torch
from torch import Tensor

from rfd_torchrl.flow.solver import align_prefix
from rfd_torchrl.flow.times import prefix_mask

__all__ = ["shift_right", "behind_prefix", "segment_at"]


def shift_right(x: Tensor, d: Tensor) -> Tensor:
    """Shifts chunks ``[*B, H, A]`` right by ``d`` positions (per example): ``y[i] = x[i - d]``.

    Positions ``i < d`` hold ``x[0]`` (callers overwrite them with the prefix).

    Example:
        >>> x = torch.arange(4.).view(1, 4, 1)
        >>> shift_right(x, torch.tensor([1]))[0, :, 0]
        tensor([0., 0., 1., 2.])
    """
    H = x.shape[-2]
    d = d.to(torch.long)
    index = (torch.arange(H, device=x.device) - d.unsqueeze(-1)).clamp_min(0)  # [*B, H]
    index = index.unsqueeze(-1).expand(*index.shape, x.shape[-1])
    return torch.gather(x, -2, index.expand(*x.shape[:-2], *index.shape[-2:]))


def behind_prefix(x: Tensor, prefix: Tensor, d: Tensor) -> tuple[Tensor, Tensor]:
    """Returns ``([P; x[0:H-d]], mask)``: the chunk shifted behind the prefix, and the prefix mask.

    Args:
        x: chunks ``[*B, H, A]``.
        prefix: committed actions ``[*B, d_max, A]`` (``d_max <= H``, read on positions ``< d``).
        d: delay per example ``[*B]`` (long).

    Example:
        >>> x = torch.arange(5.).view(1, 5, 1)
        >>> y, m = behind_prefix(x, torch.full((1, 2, 1), -1.0), torch.tensor([2]))
        >>> y[0, :, 0], m[0]
        (tensor([-1., -1.,  0.,  1.,  2.]), tensor([ True,  True, False, False, False]))
    """
    H = x.shape[-2]
    mask = prefix_mask(d, H, batch_shape=x.shape[:-2])
    aligned = align_prefix(prefix, H).to(x.dtype).expand_as(x)
    return torch.where(mask.unsqueeze(-1), aligned, shift_right(x, d)), mask


def segment_at(x: Tensor, start: Tensor, length: int) -> Tensor:
    """Positions ``start : start + length`` of chunks ``[*B, *S, H, A]`` with ``start`` ``[*B]``.

    Extra dimensions ``S`` between the batch and the chunk (for example ``K``
    proposals) share their example's start. The executed continuation of a proposal is
    ``segment_at(chunks, d, s)``, i.e. ``B~[d:d+s]`` (docs/method.md, timeline).

    Example:
        >>> x = torch.arange(6.).view(1, 1, 6, 1)
        >>> segment_at(x, torch.tensor([2]), 3)[0, 0, :, 0]
        tensor([2., 3., 4.])
    """
    H = x.shape[-2]
    start = start.to(torch.long)
    if length < 1 or length > H:
        raise ValueError(f"segment length must lie in [1, H={H}], got {length!r}")
    index = start.unsqueeze(-1) + torch.arange(length, device=x.device)  # [*B, L]
    index = index.clamp_max(H - 1)
    extra = x.dim() - 2 - start.dim()
    index = index.reshape(*start.shape, *([1] * extra), length, 1)
    index = index.expand(*x.shape[:-2], length, x.shape[-1])
    return torch.gather(x, -2, index)
