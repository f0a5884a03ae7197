"""Euler integration of a flow field, with an optional clamped prefix.

Sampling integrates ``dz/dtau = v(z, tau)`` from noise at ``tau = 1`` to data at
``tau = 0`` in ``N`` uniform steps, ``z <- z - v(z, tau_k) / N`` with
``tau_k = 1 - k / N`` (docs/method.md, "Notation and conventions"). Prefix conditioning
(TT-RTC's inference, paper Sec. 2) writes the committed actions into positions
``0:d`` with flow time ``0`` before every step and once more at the end, so those
positions equal the prefix bit for bit.

``velocity_fn(z, tau)`` receives ``z`` ``[..., H, A]`` and a per-position time
``tau`` ``[..., H]``; the policy's context is closed over by the caller.
"""
from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor

from rfd_torchrl.utils.checks import check_int

__all__ = ["VelocityFn", "time_grid", "align_prefix", "euler_integrate", "euler_invert"]

VelocityFn = Callable[[Tensor, Tensor], Tensor]


def time_grid(num_steps: int) -> list[float]:
    """The ``N`` flow times ``1, 1 - 1/N, ..., 1/N`` at which Euler evaluates ``v``.

    Example:
        >>> time_grid(4)
        [1.0, 0.75, 0.5, 0.25]
    """
    check_int("num_steps", num_steps, 1)
    return [1.0 - k / num_steps for k in range(int(num_steps))]


def align_prefix(prefix: Tensor, horizon: int) -> Tensor:
    """Pads a prefix ``[..., d_max, A]`` (``d_max <= H``) to chunk length ``[..., H, A]``.

    Positions past ``d_max`` repeat the last prefix action; a prefix mask decides which
    positions are read, so these values only keep the tensor finite.

    Example:
        >>> align_prefix(torch.arange(4.).view(2, 2), 3)
        tensor([[0., 1.],
                [2., 3.],
                [2., 3.]])
    """
    length = prefix.shape[-2]
    if length == horizon:
        return prefix
    if length > horizon:
        raise ValueError(f"prefix of length {length} is longer than the chunk horizon {horizon}")
    if length == 0:
        return prefix.new_zeros(prefix.shape[:-2] + (horizon, prefix.shape[-1]))
    tail = prefix[..., -1:, :].expand(prefix.shape[:-2] + (horizon - length, prefix.shape[-1]))
    return torch.cat([prefix, tail], dim=-2)


def _clamp(z: Tensor, prefix: Tensor | None, mask: Tensor | None) -> Tensor:
    if mask is None:
        return z
    return torch.where(mask.unsqueeze(-1), prefix, z)


def _check_prefix(noise: Tensor, prefix: Tensor | None, mask: Tensor | None):
    if (prefix is None) != (mask is None):
        raise ValueError("prefix and mask must be given together (or neither)")
    if prefix is None:
        return None, None
    prefix = align_prefix(prefix, noise.shape[-2]).to(noise.dtype)
    if mask.shape[-1] != noise.shape[-2]:
        raise ValueError(f"mask of shape {tuple(mask.shape)} does not cover the horizon H={noise.shape[-2]}")
    prefix = prefix.expand_as(noise)
    mask = mask.expand(noise.shape[:-1])
    return prefix, mask


def euler_integrate(
    velocity_fn: VelocityFn,
    noise: Tensor,
    num_steps: int,
    *,
    prefix: Tensor | None = None,
    mask: Tensor | None = None,
) -> Tensor:
    """Integrates the flow from ``tau = 1`` (``noise``) to ``tau = 0`` with Euler steps.

    With ``prefix`` and ``mask`` (``True`` on committed positions), positions under the
    mask are set to the prefix and given flow time 0 before every step, and the result
    carries the prefix exactly there.

    Args:
        velocity_fn: ``v(z, tau)`` with ``z`` ``[..., H, A]`` and ``tau`` ``[..., H]``.
        noise: the starting point ``eps`` at ``tau = 1``, ``[..., H, A]``.
        num_steps: ``N``.
        prefix: committed actions aligned with the chunk, ``[..., H, A]`` or
            ``[..., d_max, A]`` with ``d_max <= H`` (broadcastable to ``noise``).
        mask: ``[..., H]`` boolean, broadcastable to ``noise.shape[:-1]``.

    Example:
        >>> B = torch.randn(3, 5, 2)
        >>> v = lambda z, tau: (z - B) / tau.unsqueeze(-1)  # exact field of a point mass
        >>> torch.allclose(euler_integrate(v, torch.randn(3, 5, 2), 7), B, atol=1e-5)
        True
    """
    prefix, mask = _check_prefix(noise, prefix, mask)
    z = noise
    shape = noise.shape[:-1]
    for tau_k in time_grid(num_steps):
        tau = torch.full(shape, tau_k, dtype=noise.dtype, device=noise.device)
        if mask is not None:
            tau = tau.masked_fill(mask, 0.0)
        z = _clamp(z, prefix, mask)
        z = z - velocity_fn(z, tau) / num_steps
    return _clamp(z, prefix, mask)


def euler_invert(velocity_fn: VelocityFn, data: Tensor, num_steps: int) -> Tensor:
    """Integrates the flow backwards from ``tau = 0`` (``data``) to ``tau = 1`` (noise).

    ``z <- z + v(z, tau_k) / N`` with ``tau_k = k / N``, ``k = 0 .. N-1``: the explicit
    Euler inversion PAINT uses to recover the noise of a chunk (docs/method.md, PAINT).

    Example:
        >>> c = torch.randn(2, 4, 3)
        >>> torch.allclose(euler_invert(lambda z, tau: c, torch.zeros(2, 4, 3), 5), c, atol=1e-6)
        True
    """
    time_grid(num_steps)  # validates num_steps
    z = data
    shape = data.shape[:-1]
    for k in range(int(num_steps)):
        tau = torch.full(shape, k / num_steps, dtype=data.dtype, device=data.device)
        z = z + velocity_fn(z, tau) / num_steps
    return z
