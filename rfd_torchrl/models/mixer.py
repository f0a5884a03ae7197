"""An MLP-Mixer over action tokens: the low-dimensional backbone of the embedded env.

The chunk is ``H`` action tokens of width ``D``. Each block mixes across tokens (an
MLP over the horizon axis) and across channels (an MLP over ``D``), each preceded by
an adaLN whose shift/scale/gate come from the encoded observation and the token's own
flow time (:class:`~rfd_torchrl.models.layers.TokenModulation`). This is the shape of
the RTC reference's backbone (4 layers, 256 channels there) with per-token time, so
one class serves as base policy and as prefix-conditioned student.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn

from rfd_torchrl.models.interface import FlowPolicy
from rfd_torchrl.models.layers import ObservationEncoder, TimeEmbedding, TokenModulation, modulate, sinusoidal_embedding
from rfd_torchrl.utils.checks import check_int

__all__ = ["MixerBlock", "MixerFlowPolicy"]


class MixerBlock(nn.Module):
    """One adaLN-modulated mixer block: token mixing then channel mixing, both residual.

    Example:
        >>> blk = MixerBlock(horizon=6, width=16, token_hidden=12, channel_hidden=32, context_dim=16, time_dim=8)
        >>> blk(torch.randn(2, 6, 16), torch.randn(2, 16), torch.randn(2, 6, 8)).shape
        torch.Size([2, 6, 16])
        >>> blk = MixerBlock(horizon=6, width=16, token_hidden=12, channel_hidden=32, context_dim=16, time_dim=None)
        >>> blk(torch.randn(2, 6, 16), torch.randn(2, 16), None).shape
        torch.Size([2, 6, 16])
    """

    def __init__(
        self, *, horizon: int, width: int, token_hidden: int, channel_hidden: int, context_dim: int, time_dim: int | None
    ):
        super().__init__()
        self.norm_tokens = nn.LayerNorm(width, elementwise_affine=False)
        self.token_mlp = nn.Sequential(nn.Linear(horizon, token_hidden), nn.GELU(), nn.Linear(token_hidden, horizon))
        self.norm_channels = nn.LayerNorm(width, elementwise_affine=False)
        self.channel_mlp = nn.Sequential(nn.Linear(width, channel_hidden), nn.GELU(), nn.Linear(channel_hidden, width))
        self.modulation = TokenModulation(context_dim, width, 6, time_dim=time_dim)

    def forward(self, x: Tensor, context: Tensor, time_emb: Tensor | None) -> Tensor:
        shift1, scale1, gate1, shift2, scale2, gate2 = self.modulation(context, time_emb).chunk(6, dim=-1)
        h = modulate(self.norm_tokens(x), shift1, scale1)
        h = self.token_mlp(h.transpose(-1, -2)).transpose(-1, -2)
        x = x + gate1 * h
        h = modulate(self.norm_channels(x), shift2, scale2)
        return x + gate2 * self.channel_mlp(h)


class MixerFlowPolicy(FlowPolicy):
    """Flow chunk policy for low-dimensional observations (MLP-Mixer over action tokens).

    ``encode`` maps an observation ``[*B, obs_dim]`` to a context holding
    ``"embedding"`` ``[*B, D]`` (also the resolver's :meth:`features`); ``velocity``
    runs the mixer on ``[*B, H, A]`` tokens with per-token flow times ``[*B, H]``.
    Leading batch dimensions are arbitrary, so ``K`` samples sharing one context
    (:meth:`expand_context`) run as one batch.

    Args:
        obs_dim, action_dim, horizon: observation size, ``A`` and ``H``.
        width: channels ``D``. depth: number of mixer blocks.
        token_hidden: hidden size of the token-mixing MLP (default ``H``).
        channel_hidden: hidden size of the channel MLP (default ``2 D``).
        time_dim: size of the per-position time embedding.
        obs_hidden: hidden size of the observation encoder.
        obs_features: an optional module computed on the observation before the
            encoder's standardisation and MLP (a fixed, parameter-free feature map such
            as :class:`~rfd_torchrl.tasks.embedded.env.RelativeFeatures`, the same for the VLA
            and every student copied from it); it must have an ``out_dim`` attribute.
        patch: consecutive positions grouped into one token (``H % patch == 0``).
            ``1`` is one token per action; larger patches divide the cost of every
            block by ``patch`` while keeping one flow time *per position*: a token's
            time input concatenates the embeddings of its ``patch`` positions, so a
            prefix boundary inside a patch is still seen exactly.
        time_conditioning: how per-position times enter the network.
            ``"input"`` (default): the token time embeddings are projected once into
            the token stream, and every block's adaLN is per chunk, from the context
            plus an embedding of the chunk's shared (largest) flow time.
            ``"token_adaln"``: every block's adaLN is per token, from the context and
            the token's time embedding. Same inputs, about 2.5x the compute at
            ``width=64, patch=5`` (``benchmarks/bench_backbone.py``).

    Example:
        >>> policy = MixerFlowPolicy(obs_dim=4, action_dim=2, horizon=10, width=32, depth=2)
        >>> ctx = policy.encode(torch.randn(3, 4))
        >>> policy.velocity(torch.randn(3, 10, 2), torch.rand(3, 10), ctx).shape
        torch.Size([3, 10, 2])
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        horizon: int,
        *,
        width: int = 128,
        depth: int = 4,
        token_hidden: int | None = None,
        channel_hidden: int | None = None,
        time_dim: int = 32,
        obs_hidden: int = 256,
        patch: int = 1,
        time_conditioning: str = "input",
        obs_features: nn.Module | None = None,
    ):
        super().__init__(horizon=horizon, action_dim=action_dim)
        for name, value in dict(obs_dim=obs_dim, width=width, depth=depth, time_dim=time_dim).items():
            check_int(name, value, 1)
        if check_int("patch", patch, 1) and self.horizon % patch:
            raise ValueError(f"patch must be a positive divisor of horizon H={self.horizon}, got {patch!r}")
        if time_conditioning not in ("input", "token_adaln"):
            raise ValueError(f"time_conditioning must be 'input' or 'token_adaln', got {time_conditioning!r}")
        self.time_conditioning = time_conditioning
        self.obs_dim = int(obs_dim)
        self.width = int(width)
        self.patch = int(patch)
        self.num_tokens = self.horizon // self.patch
        token_hidden = token_hidden or self.num_tokens
        channel_hidden = channel_hidden or 2 * self.width
        token_time_dim = time_dim * self.patch
        if obs_features is not None and not isinstance(getattr(obs_features, "out_dim", None), int):
            raise TypeError(f"obs_features must be an nn.Module with an integer out_dim, got {obs_features!r}")
        self.obs_features = obs_features
        encoder_in = self.obs_dim if obs_features is None else obs_features.out_dim
        self.obs_encoder = ObservationEncoder(encoder_in, self.width, hidden=obs_hidden)
        self.time_embedding = TimeEmbedding(time_dim)
        self.action_in = nn.Linear(self.action_dim * self.patch, self.width)
        self.position = nn.Parameter(torch.randn(self.num_tokens, self.width) * 0.02)
        per_token = time_conditioning == "token_adaln"
        block_time_dim = token_time_dim if per_token else None
        if not per_token:
            self.time_in = nn.Linear(token_time_dim, self.width)
            self.global_time = nn.Sequential(nn.Linear(time_dim, self.width), nn.SiLU(), nn.Linear(self.width, self.width))
        self.blocks = nn.ModuleList(
            MixerBlock(
                horizon=self.num_tokens,
                width=self.width,
                token_hidden=token_hidden,
                channel_hidden=channel_hidden,
                context_dim=self.width,
                time_dim=block_time_dim,
            )
            for _ in range(int(depth))
        )
        self.final_norm = nn.LayerNorm(self.width, elementwise_affine=False)
        self.final_modulation = TokenModulation(self.width, self.width, 2, time_dim=block_time_dim)
        self.action_out = nn.Linear(self.width, self.action_dim * self.patch)

    @property
    def feature_dim(self) -> int:
        return self.width

    def set_observation_stats(self, loc: Tensor, scale: Tensor) -> None:
        """Sets the standardisation of :meth:`observation_features` used by :meth:`encode`."""
        self.obs_encoder.set_stats(loc, scale)

    def observation_features(self, observation: Tensor) -> Tensor:
        """What the encoder's MLP reads (before standardisation): ``obs_features(observation)`` or the observation."""
        return observation if self.obs_features is None else self.obs_features(observation)

    @torch.no_grad()
    def fit_observation_stats(self, observations: Tensor) -> None:
        """Standardises :meth:`observation_features` with their mean and std over ``observations`` ``[n, obs_dim]``."""
        f = self.observation_features(observations.float())
        self.set_observation_stats(f.mean(0), f.std(0))

    def encode(self, observation: Tensor) -> TensorDictBase:
        if not isinstance(observation, Tensor):
            raise TypeError(
                f"MixerFlowPolicy.encode expects an observation tensor [*B, {self.obs_dim}], got {type(observation).__name__}"
            )
        if observation.shape[-1] != self.obs_dim:
            raise ValueError(f"observation has {observation.shape[-1]} features, expected obs_dim={self.obs_dim}")
        embedding = self.obs_encoder(self.observation_features(observation))
        return TensorDict({"embedding": embedding}, batch_size=embedding.shape[:-1])

    def velocity(self, z: Tensor, tau: Tensor, context: TensorDictBase) -> Tensor:
        if z.shape[-2:] != (self.horizon, self.action_dim):
            raise ValueError(f"z has chunk shape {tuple(z.shape[-2:])}, expected (H, A)=({self.horizon}, {self.action_dim})")
        if tau.shape != z.shape[:-1]:
            raise ValueError(f"tau must be per position with shape {tuple(z.shape[:-1])}, got {tuple(tau.shape)}")
        c = context["embedding"]
        batch = z.shape[:-2]
        # [*B, H, E] -> [*B, H/p, p*E]: each token sees the times of its p positions.
        time_emb = self.time_embedding(tau).reshape(*batch, self.num_tokens, -1)
        x = self.action_in(z.reshape(*batch, self.num_tokens, -1)) + self.position
        if self.time_conditioning == "input":
            x = x + self.time_in(time_emb)
            # The chunk's shared time: the largest per-position time (the prefix is at 0).
            shared = sinusoidal_embedding(tau.amax(-1), self.time_embedding.dim)
            c = c + self.global_time(shared)
            time_emb = None
        for block in self.blocks:
            x = block(x, c, time_emb)
        shift, scale = self.final_modulation(c, time_emb).chunk(2, dim=-1)
        out = self.action_out(modulate(self.final_norm(x), shift, scale))
        return out.reshape(*batch, self.horizon, self.action_dim)

    def features(self, context: TensorDictBase) -> Tensor:
        return context["embedding"]
