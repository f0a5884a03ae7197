"""The linear (rectified) flow path between data and noise.

Convention of the paper and of SmolVLA: flow time ``tau`` runs from ``1`` (pure noise)
to ``0`` (data),

    z_tau = tau * eps + (1 - tau) * B,        eps ~ N(0, I),

so the velocity ``dz/dtau`` along a path is the constant ``eps - B`` (the regression
target of flow matching), and a velocity ``v`` predicts the clean chunk
``B_hat = z - tau * v``.

Every function broadcasts ``tau`` against ``[..., H, A]`` chunks: pass a time per
chunk (``[...]``), per position (``[..., H]``) or anything broadcastable after adding
a trailing action axis.
"""
from __future__ import annotations

from torch import Tensor

__all__ = ["interpolate", "velocity_target", "predicted_endpoint", "expand_time"]


def expand_time(tau: Tensor | float, like: Tensor) -> Tensor | float:
    """Broadcasts a flow time to a chunk ``like`` of shape ``[..., H, A]``.

    A per-position time ``[..., H]`` gains a trailing action axis; a per-chunk time
    ``[...]`` gains two. Python floats pass through.

    Example:
        >>> import torch
        >>> expand_time(torch.rand(4, 50), torch.zeros(4, 50, 2)).shape
        torch.Size([4, 50, 1])
        >>> expand_time(torch.rand(4), torch.zeros(4, 50, 2)).shape
        torch.Size([4, 1, 1])
    """
    if not isinstance(tau, Tensor):
        return tau
    missing = like.dim() - tau.dim()
    if missing not in (1, 2):
        raise ValueError(
            f"flow time of shape {tuple(tau.shape)} does not fit a chunk of shape "
            f"{tuple(like.shape)}: expected a time per chunk {tuple(like.shape[:-2])} "
            f"or per position {tuple(like.shape[:-1])}"
        )
    return tau.reshape(tau.shape + (1,) * missing)


def interpolate(data: Tensor, noise: Tensor, tau: Tensor | float) -> Tensor:
    """The point ``z_tau = tau * eps + (1 - tau) * B`` of the flow path (paper Sec. 4.1).

    Args:
        data: clean chunk ``B``, ``[..., H, A]``.
        noise: ``eps``, same shape.
        tau: flow time per chunk ``[...]``, per position ``[..., H]``, or a float.

    Example:
        >>> import torch
        >>> B, eps = torch.ones(1, 3, 2), torch.zeros(1, 3, 2)
        >>> interpolate(B, eps, torch.tensor([0.25]))[0, 0]
        tensor([0.7500, 0.7500])
    """
    t = expand_time(tau, data)
    return t * noise + (1.0 - t) * data


def velocity_target(data: Tensor, noise: Tensor) -> Tensor:
    """The flow-matching regression target ``eps - B`` (the path's ``dz/dtau``).

    Example:
        >>> import torch
        >>> velocity_target(torch.ones(2), torch.zeros(2))
        tensor([-1., -1.])
    """
    return noise - data


def predicted_endpoint(z: Tensor, tau: Tensor | float, velocity: Tensor) -> Tensor:
    """The clean chunk a velocity predicts: ``B_hat = z - tau * v`` (RTC's ``x_1`` estimate).

    Exact on the path: with ``z = interpolate(B, eps, tau)`` and ``v = eps - B`` it
    returns ``B``.

    Example:
        >>> import torch
        >>> B, eps, tau = torch.randn(1, 4, 2), torch.randn(1, 4, 2), torch.tensor([0.3])
        >>> z = interpolate(B, eps, tau)
        >>> torch.allclose(predicted_endpoint(z, tau, eps - B), B, atol=1e-6)
        True
    """
    return z - expand_time(tau, z) * velocity
