"""PAINT's inversion and repainting (Ho et al. 2026) as a pure function (docs/method.md, Baselines).

PAINT makes a frozen VLA continue a committed prefix without retraining: generate a
chunk, write the prefix into it, invert the ODE to the noise that would have produced
that chunk, and regenerate from a noise whose committed positions are the inverted
ones. All three passes use the same velocity field (the VLA at ``o-``) with a uniform
flow time, ``3N`` evaluations in all.
"""
from __future__ import annotations

import torch
from torch import Tensor

from rfd_torchrl.flow.solver import VelocityFn, euler_integrate, euler_invert

__all__ = ["paint_sample"]


def paint_sample(velocity_fn: VelocityFn, noise: Tensor, prefix: Tensor, mask: Tensor, num_steps: int = 10) -> Tensor:
    """One PAINT cycle, ``3N`` velocity evaluations:

    1. ``B1 = sample(eps)`` (``N`` Euler steps, ``tau: 1 -> 0``);
    2. ``X = where(i < d, P, B1)``; ``eps* = invert(X)`` (``z <- z + v(z, tau) / N``,
       ``tau: 0 -> 1``);
    3. ``B2 = sample(where(i < d, eps*, eps))``.

    Returns ``B2``, and ``B1`` for rows with ``d = 0`` (where the mixed noise is ``eps``).
    Static shapes: every row runs the three passes.

    Args:
        velocity_fn: ``v(z, tau)`` with the context (``o-``) closed over.
        noise: ``eps`` ``[*B, H, A]``. prefix: ``P`` aligned to chunk positions
            ``[*B, H, A]``. mask: committed positions ``i < d`` ``[*B, H]``.
        num_steps: ``N``.

    Example:
        >>> # A constant field v = c: sampling gives eps - c, inversion gives X + c.
        >>> c, eps = torch.tensor(0.5), torch.zeros(2, 4, 1)
        >>> P = torch.full((2, 4, 1), 3.0)
        >>> mask = torch.tensor([[False] * 4, [True, True, False, False]])
        >>> out = paint_sample(lambda z, tau: c.expand_as(z), eps, P, mask, num_steps=5)
        >>> out[0, :, 0].tolist(), out[1, :, 0].tolist()  # eps* = P + c on i < d, so B2[i < d] = P
        ([-0.5, -0.5, -0.5, -0.5], [3.0, 3.0, -0.5, -0.5])
    """
    m = mask.unsqueeze(-1)
    first = euler_integrate(velocity_fn, noise, num_steps)
    inverted = euler_invert(velocity_fn, torch.where(m, prefix, first), num_steps)
    second = euler_integrate(velocity_fn, torch.where(m, inverted, noise), num_steps)
    has_prefix = mask.any(-1)[..., None, None]
    return torch.where(has_prefix, second, first)
