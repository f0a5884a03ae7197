"""Distributions of the inference delay ``d`` on ``{0, ..., d_max}``.

Used wherever a delay is drawn per example or per handoff: the training buffer's handoff
sampler (:class:`~rfd_torchrl.data.handoff.HandoffIndexSampler`; TT-RTC, TSS and RFD
students train across delays ``0..d_max``) and the delay transform's random-delay
strategy. TT-RTC's two training-time laws:

* uniform: ``p(d) = 1 / (d_max + 1)``;
* exponential: ``p(d) ∝ exp(d_max - d)`` (more mass on short delays).
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from rfd_torchrl.utils.checks import check_int

__all__ = ["DelayDistribution"]


class DelayDistribution:
    """A categorical law over delays ``{0, ..., d_max}``.

    Build it with :meth:`uniform`, :meth:`exponential`, :meth:`fixed` or from explicit
    probabilities. :meth:`sample` draws long tensors with an optional generator.

    Example:
        >>> dist = DelayDistribution.uniform(3)
        >>> dist.max, dist.probs.tolist()
        (3, [0.25, 0.25, 0.25, 0.25])
        >>> dist.sample((5,), generator=torch.Generator().manual_seed(0)).dtype
        torch.int64
    """

    def __init__(self, probs: Tensor | list[float]):
        probs = torch.as_tensor(probs, dtype=torch.float64)
        if probs.dim() != 1 or probs.numel() < 1:
            raise ValueError(f"delay probabilities must be a non-empty vector, got shape {tuple(probs.shape)}")
        if not torch.isfinite(probs).all() or (probs < 0).any() or probs.sum() <= 0:
            raise ValueError(f"delay probabilities must be finite, >= 0 and not all zero, got {probs.tolist()}")
        self.probs = (probs / probs.sum()).to(torch.float32)
        support = torch.nonzero(self.probs > 0).flatten()
        self.min = int(support.min())
        self.max = int(support.max())

    @classmethod
    def uniform(cls, d_max: int, d_min: int = 0) -> "DelayDistribution":
        """Uniform on ``{d_min, ..., d_max}``."""
        d_max, d_min = cls._check(d_max, d_min)
        return cls([0.0] * d_min + [1.0] * (d_max - d_min + 1))

    @classmethod
    def exponential(cls, d_max: int) -> "DelayDistribution":
        """``p(d) ∝ exp(d_max - d)`` on ``{0, ..., d_max}`` (TT-RTC's alternative law).

        Example:
            >>> p = DelayDistribution.exponential(2).probs
            >>> bool(p[0] > p[1] > p[2])
            True
        """
        d_max, _ = cls._check(d_max, 0)
        return cls([math.exp(d_max - d) for d in range(d_max + 1)])

    @classmethod
    def fixed(cls, d: int) -> "DelayDistribution":
        """The constant delay ``d``."""
        d, _ = cls._check(d, d)
        return cls([0.0] * d + [1.0])

    @classmethod
    def make(cls, kind: str, d_max: int) -> "DelayDistribution":
        """``"uniform"``, ``"exponential"`` or ``"fixed"`` (always ``d_max``) by name.

        Example:
            >>> DelayDistribution.make("fixed", 2).probs.tolist()
            [0.0, 0.0, 1.0]
        """
        table = {"uniform": cls.uniform, "exponential": cls.exponential, "fixed": cls.fixed}
        if kind not in table:
            raise ValueError(f"unknown delay distribution {kind!r}; expected one of {sorted(table)}")
        return table[kind](d_max)

    @staticmethod
    def _check(d_max: int, d_min: int) -> tuple[int, int]:
        """``(d_max, d_min)`` as ints if ``0 <= d_min <= d_max``, else a ``ValueError`` naming them."""
        d_max, d_min = check_int("d_max", d_max, 0), check_int("d_min", d_min, 0)
        if d_min > d_max:
            raise ValueError(f"need 0 <= d_min <= d_max, got d_min={d_min!r} > d_max={d_max!r}; swap them or raise d_max")
        return d_max, d_min

    def sample(self, shape=(), *, generator: torch.Generator | None = None, device=None) -> Tensor:
        """Draws delays of the given shape (long tensor)."""
        n = int(torch.Size(shape).numel())
        draws = torch.multinomial(self.probs, max(n, 1), replacement=True, generator=generator)[:n]
        return draws.reshape(tuple(shape)).to(device)

    def __repr__(self) -> str:
        return f"DelayDistribution(probs={[round(p, 4) for p in self.probs.tolist()]})"
