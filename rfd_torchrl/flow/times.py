"""Flow times: training-time sampling and per-position times for prefix conditioning.

Prefix-conditioned networks (TT-RTC, TSS, RFD students) take one flow time per chunk
position: the ``d`` committed positions carry the clean prefix at ``tau = 0``, the
rest carry the shared ``tau`` (docs/method.md, "Per-position flow time"). The base policy
is the same network called with a uniform time.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from rfd_torchrl.utils.checks import check_int

__all__ = [
    "TimeSampler",
    "BetaTime",
    "UniformTime",
    "gamma_quantile",
    "make_time_sampler",
    "prefix_mask",
    "per_position_time",
    "as_delay",
]


class TimeSampler:
    """Draws training flow times ``tau`` in ``(0, 1]``; subclasses define the law.

    Call it with a shape, a device and an optional ``torch.Generator``.

    Example (a law of one's own: ``tau`` uniform on ``(0, 1]``):
        >>> class Uniform(TimeSampler):
        ...     def __call__(self, shape, *, device=None, generator=None):
        ...         return 1.0 - torch.rand(tuple(shape), device=device, generator=generator)
        >>> tau = Uniform()((4, 1), generator=torch.Generator().manual_seed(0))
        >>> tuple(tau.shape), bool(((tau > 0) & (tau <= 1)).all())
        ((4, 1), True)
    """

    def __call__(
        self,
        shape: torch.Size | tuple[int, ...],
        *,
        device: torch.device | str | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        raise NotImplementedError


def _uniform(shape, device, generator, dtype=torch.float32) -> Tensor:
    return torch.rand(tuple(shape), device=device, generator=generator, dtype=dtype)


def gamma_quantile(shape_param: float, u: Tensor, *, iters: int = 48) -> Tensor:
    """The ``u``-quantile of ``Gamma(shape_param, 1)``: bisection on ``P(a, x) = u`` (``torch.special.gammainc``).

    Exact up to the bracket's resolution (``(a + 12 sqrt(a) + 40) / 2^iters``, about
    ``2e-13`` for ``a <= 2``); fixed iterations, so no host sync. ``Gamma(a)`` draws are
    ``gamma_quantile(a, U)`` with ``U`` uniform, from any ``torch.Generator``.

    Example:
        >>> u = torch.tensor([0.5], dtype=torch.float64)
        >>> round(float(gamma_quantile(1.0, u)), 6)   # Exp(1): median log 2
        0.693147
    """
    a = torch.full_like(u, float(shape_param))
    lo = torch.zeros_like(u)
    hi = torch.full_like(u, shape_param + 12.0 * shape_param**0.5 + 40.0)  # P(X > hi) < 1e-17 for a <= 1e3
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        below = torch.special.gammainc(a, mid) < u
        lo = torch.where(below, mid, lo)
        hi = torch.where(below, hi, mid)
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class BetaTime(TimeSampler):
    """SmolVLA's training times ``tau = Beta(alpha, beta) * scale + offset``.

    The defaults ``Beta(1.5, 1) * 0.999 + 0.001`` put more mass near the noise end
    (``tau -> 1``) and keep ``tau`` away from 0. Every draw is an inverse transform of
    ``torch.rand`` (public API, with or without a ``torch.Generator``, no host sync):
    ``Beta(a, 1)`` has CDF ``u^a``, so ``b = U^(1/a)``; ``Beta(1, b)`` gives
    ``b = 1 - U^(1/b)``; other shapes use ``X / (X + Y)`` with ``X ~ Gamma(alpha)``,
    ``Y ~ Gamma(beta)`` drawn by :func:`gamma_quantile` (exact to ~1e-13, about 10 ms
    per 256 draws on one CPU core).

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
        if not (self.alpha > 0 and self.beta > 0):
            raise ValueError(f"Beta parameters must be > 0, got alpha={self.alpha}, beta={self.beta}")
        if not (0 < self.scale and 0 <= self.offset and self.scale + self.offset <= 1.0 + 1e-9):
            raise ValueError(
                f"need scale > 0, offset >= 0 and scale + offset <= 1, got scale={self.scale}, offset={self.offset}"
            )

    def __call__(self, shape, *, device=None, generator=None) -> Tensor:
        if self.beta == 1.0:
            b = _uniform(shape, device, generator).pow(1.0 / self.alpha)
        elif self.alpha == 1.0:
            b = 1.0 - _uniform(shape, device, generator).pow(1.0 / self.beta)
        else:
            u = _uniform((2, *tuple(shape)), device, generator, torch.float64)
            x, y = gamma_quantile(self.alpha, u[0]), gamma_quantile(self.beta, u[1])
            b = (x / (x + y)).float()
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
        return self.low + (self.high - self.low) * _uniform(shape, device, generator)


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
    check_int("delay d", d, 0)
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
