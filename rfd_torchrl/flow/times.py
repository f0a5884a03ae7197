"""Flow times: training-time sampling and per-position times for prefix conditioning.

Prefix-conditioned networks (TT-RTC, TSS, RFD students) take one flow time per chunk
position: the ``d`` committed positions carry the clean prefix at ``tau = 0``, the
rest carry the shared ``tau`` (method.md, "Per-position flow time"). The base policy
is the same network called with a uniform time.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = [
    "TimeSampler",
    "BetaTime",
    "UniformTime",
    "make_time_sampler",
    "prefix_mask",
    "per_position_time",
    "as_delay",
]


class TimeSampler:
    """Draws training flow times ``tau`` in ``(0, 1]``; subclasses define the law.

    Call it with a shape, a device and an optional ``torch.Generator``.
    """

    def __call__(
        self,
        shape: torch.Size | tuple[int, ...],
        *,
        device: torch.device | str | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        raise NotImplementedError


@dataclass(frozen=True)
class BetaTime(TimeSampler):
    """SmolVLA's training times ``tau = Beta(alpha, beta) * scale + offset``.

    The defaults ``Beta(1.5, 1) * 0.999 + 0.001`` put more mass near the noise end
    (``tau -> 1``) and keep ``tau`` away from 0. Sampled by inverse-CDF-free
    Gamma ratios so that a ``torch.Generator`` controls the draw.

    Example:
        >>> t = BetaTime()((1000,), generator=torch.Generator().manual_seed(0))
        >>> bool(((t >= 0.001) & (t <= 1.0)).all()), round(float(t.mean()), 1)
        (True, 0.6)
    """

    alpha: float = 1.5
    beta: float = 1.0
    scale: float = 0.999
    offset: float = 0.001

    def __post_init__(self):
        if self.alpha <= 0 or self.beta <= 0:
            raise ValueError(f"Beta parameters must be > 0, got alpha={self.alpha}, beta={self.beta}")
        if not (0 < self.scale and 0 <= self.offset and self.scale + self.offset <= 1.0 + 1e-9):
            raise ValueError(
                f"need scale > 0, offset >= 0 and scale + offset <= 1, got scale={self.scale}, offset={self.offset}"
            )

    def __call__(self, shape, *, device=None, generator=None) -> Tensor:
        # X ~ Gamma(a), Y ~ Gamma(b) => X / (X + Y) ~ Beta(a, b). torch's Gamma sampler
        # takes no generator: with a generator and beta == 1 (SmolVLA's law) we invert
        # the CDF u^alpha instead; otherwise the Gamma draws run on the global RNG
        # re-seeded from the generator (one host sync), so seeded calls repeat.
        if generator is None:
            x = torch._standard_gamma(torch.full(tuple(shape), self.alpha, device=device))
            y = torch._standard_gamma(torch.full(tuple(shape), self.beta, device=device))
            b = x / (x + y)
        elif self.beta == 1.0:
            # Beta(a, 1) has CDF u^a: inverse transform with the caller's generator.
            u = torch.rand(tuple(shape), device=device, generator=generator)
            b = u.pow(1.0 / self.alpha)
        else:
            seed = int(torch.randint(0, 2**62, (1,), generator=generator, device=device).item())
            on_cpu = device is None or torch.device(device).type == "cpu"
            with torch.random.fork_rng(devices=[] if on_cpu else None):
                torch.manual_seed(seed)
                x = torch._standard_gamma(torch.full(tuple(shape), self.alpha, device=device))
                y = torch._standard_gamma(torch.full(tuple(shape), self.beta, device=device))
            b = x / (x + y)
        return b * self.scale + self.offset


@dataclass(frozen=True)
class UniformTime(TimeSampler):
    """Uniform training times on ``[low, high]`` (acceptable for small models).

    Example:
        >>> t = UniformTime()((4,), generator=torch.Generator().manual_seed(0))
        >>> bool(((t >= 0) & (t <= 1)).all())
        True
    """

    low: float = 0.001
    high: float = 1.0

    def __post_init__(self):
        if not (0.0 <= self.low < self.high <= 1.0):
            raise ValueError(f"need 0 <= low < high <= 1, got low={self.low}, high={self.high}")

    def __call__(self, shape, *, device=None, generator=None) -> Tensor:
        u = torch.rand(tuple(shape), device=device, generator=generator)
        return self.low + (self.high - self.low) * u


def make_time_sampler(spec: str | TimeSampler) -> TimeSampler:
    """Returns a :class:`TimeSampler` from ``"beta"``, ``"uniform"`` or an instance.

    Example:
        >>> make_time_sampler("beta")
        BetaTime(alpha=1.5, beta=1.0, scale=0.999, offset=0.001)
    """
    if isinstance(spec, TimeSampler):
        return spec
    table = {"beta": BetaTime, "uniform": UniformTime}
    if spec not in table:
        raise ValueError(f"unknown flow-time sampler {spec!r}; expected one of {sorted(table)} or a TimeSampler")
    return table[spec]()


def as_delay(d: int | Tensor, batch_shape: torch.Size | tuple[int, ...], device=None) -> Tensor:
    """Returns the delay ``d`` as a long tensor of shape ``batch_shape``.

    ``d`` may be a Python int (the same delay everywhere) or a tensor broadcastable to
    ``batch_shape`` (a delay per example).

    Example:
        >>> as_delay(3, (2,))
        tensor([3, 3])
    """
    if isinstance(d, Tensor):
        if d.is_floating_point():
            raise TypeError(f"delay must be an integer tensor, got dtype {d.dtype}")
        return d.to(device=device, dtype=torch.long).expand(tuple(batch_shape))
    if int(d) != d or d < 0:
        raise ValueError(f"delay d must be a non-negative integer, got {d!r}")
    return torch.full(tuple(batch_shape), int(d), dtype=torch.long, device=device)


def prefix_mask(d: int | Tensor, horizon: int, batch_shape=(), device=None) -> Tensor:
    """Boolean mask ``[*batch, H]`` that is ``True`` on the committed positions ``i < d``.

    Example:
        >>> prefix_mask(torch.tensor([0, 2]), 4)
        tensor([[False, False, False, False],
                [ True,  True, False, False]])
    """
    if isinstance(d, Tensor):
        batch_shape = torch.broadcast_shapes(tuple(batch_shape), d.shape)
        device = d.device if device is None else device
    dd = as_delay(d, batch_shape, device)
    positions = torch.arange(horizon, device=dd.device)
    return positions < dd.unsqueeze(-1)


def per_position_time(tau: Tensor, mask: Tensor) -> Tensor:
    """Per-position flow times: ``0`` on the committed prefix, ``tau`` elsewhere.

    Args:
        tau: shared time per chunk ``[*batch]`` (or a float tensor broadcastable to it).
        mask: committed positions ``[*batch, H]`` (see :func:`prefix_mask`).

    Example:
        >>> per_position_time(torch.tensor([0.7]), prefix_mask(2, 4, (1,)))
        tensor([[0.0000, 0.0000, 0.7000, 0.7000]])
    """
    tau = torch.as_tensor(tau, device=mask.device)
    full = tau.unsqueeze(-1).expand(mask.shape) if tau.dim() else tau.expand(mask.shape)
    return torch.where(mask, torch.zeros((), dtype=full.dtype, device=mask.device), full)
