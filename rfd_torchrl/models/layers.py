"""Building blocks of the chunk backbones: time embedding, observation encoder, adaLN.

A backbone treats the chunk as ``H`` action tokens. Each token is conditioned on the
encoded observation (one vector per chunk) and on its own flow time (one per token,
so that committed prefix positions at ``tau = 0`` look different from noisy ones).
Modulation is *decomposed*: ``mod_i = W_c c + W_t e(tau_i)``, a per-chunk term plus a
cheap per-token term, so per-token conditioning costs ``O(E * D)`` with a small time
embedding ``E`` instead of ``O(D^2)``.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor, nn

__all__ = ["sinusoidal_embedding", "ObservationEncoder", "TimeEmbedding", "TokenModulation", "modulate"]


def sinusoidal_embedding(tau: Tensor, dim: int, *, max_period: float = 100.0) -> Tensor:
    """Sinusoidal embedding ``[..., dim]`` of flow times ``tau`` in ``[0, 1]``.

    Frequencies are geometric between 1 and ``max_period``; times are scaled by
    ``2 pi`` so the lowest frequency spans one period over ``[0, 1]``.

    Example:
        >>> sinusoidal_embedding(torch.tensor([0.0, 1.0]), 8).shape
        torch.Size([2, 8])
    """
    if dim % 2:
        raise ValueError(f"time embedding dim must be even, got {dim}")
    half = dim // 2
    freqs = torch.exp(torch.linspace(0.0, math.log(max_period), half, device=tau.device, dtype=tau.dtype))
    angles = 2 * math.pi * tau.unsqueeze(-1) * freqs
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


class ObservationEncoder(nn.Module):
    """MLP ``obs -> c`` with a standardising input layer (buffers ``loc``/``scale``).

    Example:
        >>> ObservationEncoder(5, 16, hidden=32)(torch.randn(3, 5)).shape
        torch.Size([3, 16])
    """

    def __init__(self, obs_dim: int, out_dim: int, *, hidden: int = 256, layers: int = 2):
        super().__init__()
        self.register_buffer("loc", torch.zeros(obs_dim))
        self.register_buffer("scale", torch.ones(obs_dim))
        mods: list[nn.Module] = []
        width = obs_dim
        for _ in range(layers):
            mods += [nn.Linear(width, hidden), nn.GELU()]
            width = hidden
        mods += [nn.Linear(width, out_dim)]
        self.net = nn.Sequential(*mods)

    @torch.no_grad()
    def set_stats(self, loc: Tensor, scale: Tensor, *, min_scale: float = 1e-6) -> None:
        """Sets the input standardisation ``(obs - loc) / scale``."""
        self.loc.copy_(torch.as_tensor(loc, dtype=self.loc.dtype).reshape(self.loc.shape))
        self.scale.copy_(torch.as_tensor(scale, dtype=self.scale.dtype).reshape(self.scale.shape).clamp_min(min_scale))

    def forward(self, obs: Tensor) -> Tensor:
        return self.net((obs - self.loc) / self.scale)


class TimeEmbedding(nn.Module):
    """Embeds per-token flow times ``[*B, H]`` as ``[*B, H, dim]``: sinusoid, MLP, SiLU.

    Computed once per velocity call and shared by every block.

    Example:
        >>> TimeEmbedding(8)(torch.rand(2, 5)).shape
        torch.Size([2, 5, 8])
    """

    def __init__(self, dim: int = 32):
        super().__init__()
        self.dim = dim
        self.mlp = nn.Sequential(nn.Linear(dim, dim), nn.SiLU(), nn.Linear(dim, dim))

    def forward(self, tau: Tensor) -> Tensor:
        return nn.functional.silu(self.mlp(sinusoidal_embedding(tau, self.dim)))


class TokenModulation(nn.Module):
    """adaLN parameters ``[*B, H, n * D]`` (or ``[*B, 1, n * D]``) from a chunk context and token times.

    ``mod_i = W_c silu(c) + W_t e_i`` with ``e_i`` the :class:`TimeEmbedding` of
    ``tau_i``; with ``time_dim=None`` the modulation is per chunk only (``W_c silu(c)``,
    broadcast over tokens). Initialised to zero (adaLN-Zero): every block starts as
    the identity.

    Example:
        >>> m = TokenModulation(context_dim=16, width=8, chunks=3, time_dim=8)
        >>> m(torch.randn(2, 16), torch.randn(2, 5, 8)).shape
        torch.Size([2, 5, 24])
        >>> TokenModulation(context_dim=16, width=8, chunks=3)(torch.randn(2, 16)).shape
        torch.Size([2, 1, 24])
    """

    def __init__(self, context_dim: int, width: int, chunks: int, *, time_dim: int | None = None):
        super().__init__()
        self.from_context = nn.Linear(context_dim, chunks * width)
        nn.init.zeros_(self.from_context.weight)
        nn.init.zeros_(self.from_context.bias)
        self.from_time = None
        if time_dim is not None:
            self.from_time = nn.Linear(time_dim, chunks * width, bias=False)
            nn.init.zeros_(self.from_time.weight)

    def forward(self, context: Tensor, time_emb: Tensor | None = None) -> Tensor:
        out = self.from_context(nn.functional.silu(context)).unsqueeze(-2)
        if self.from_time is not None:
            if time_emb is None:
                raise ValueError("this modulation is per token: pass the token time embedding")
            out = out + self.from_time(time_emb)
        return out


def modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    """adaLN: ``x * (1 + scale) + shift``.

    Example:
        >>> modulate(torch.ones(2), torch.zeros(2), torch.ones(2))
        tensor([2., 2.])
    """
    return x * (1.0 + scale) + shift
