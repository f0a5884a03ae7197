"""Sampling chunks from a flow policy: one function and a thin ``TensorDictModule``.

``sample_chunks`` is the one sampler every proposer builds on: it encodes once,
shares the context across ``K`` samples (:meth:`FlowPolicy.expand_context`), and
integrates ``N`` Euler steps from ``tau = 1`` to ``0`` (paper Sec. 2; docs/method.md),
optionally clamping a committed prefix at flow time 0 (TT-RTC's inference).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor

from rfd_torchrl import keys
from rfd_torchrl.flow import euler_integrate, time_grid
from rfd_torchrl.models.interface import FlowPolicy
from rfd_torchrl.modules.keyed import KeyedModule
from rfd_torchrl.utils.checks import check_int

__all__ = ["sample_chunks", "ChunkSampler", "ChunkSamplerKeys"]


def sample_chunks(
    policy: FlowPolicy,
    context: TensorDictBase,
    *,
    num_steps: int = 10,
    noise: Tensor | None = None,
    prefix: Tensor | None = None,
    mask: Tensor | None = None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Integrates the policy's flow from noise to a chunk in *normalised* action space.

    Args:
        policy: any :class:`FlowPolicy`.
        context: an encoded context with batch ``[*B]`` (already expanded for ``K``).
        num_steps: Euler steps ``N``.
        noise: starting noise ``[*B, H, A]``; drawn (with ``generator``) when omitted.
        prefix: normalised committed actions aligned to chunk positions, clamped at
            ``tau = 0`` under ``mask`` (``[*B, H]`` boolean) before every step.

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> policy = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=6, width=16, depth=1)
        >>> ctx = policy.expand_context(policy.encode(torch.randn(2, 3)), 4)
        >>> sample_chunks(policy, ctx, num_steps=5).shape
        torch.Size([2, 4, 6, 2])
    """
    time_grid(num_steps)
    shape = tuple(context.batch_size) + (policy.horizon, policy.action_dim)
    if noise is None:
        device = next((t.device for t in context.values(include_nested=True, leaves_only=True)), None)
        noise = torch.randn(shape, generator=generator, device=device)
    elif tuple(noise.shape) != shape:
        raise ValueError(f"noise has shape {tuple(noise.shape)}, expected {shape} (context batch + (H, A))")

    def velocity(z: Tensor, tau: Tensor) -> Tensor:
        return policy.velocity(z, tau, context)

    return euler_integrate(velocity, noise, num_steps, prefix=prefix, mask=mask)


@dataclass(frozen=True)
class ChunkSamplerKeys:
    """Tensordict keys of a :class:`ChunkSampler`: the observation read and the chunk written.

    Example:
        >>> ChunkSamplerKeys().chunk
        ('vla_action', 'chunk')
    """

    observation: NestedKey = keys.OBSERVATION
    chunk: NestedKey = keys.ACTION_CHUNK


class ChunkSampler(KeyedModule):
    """Writes chunks sampled from a flow policy at an observation (synchronous sampling).

    Reads ``observation_key``, encodes it once, draws ``num_samples`` chunks that share
    the encoded context and writes them in physical units to ``chunk_key``: shape
    ``[*B, H, A]`` when ``num_samples`` is ``None``, ``[*B, K, H, A]`` otherwise.
    Runs without gradients.

    Example:
        >>> from tensordict import TensorDict
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> policy = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=6, width=16, depth=1)
        >>> td = TensorDict({"observation": torch.randn(5, 3)}, batch_size=[5])
        >>> ChunkSampler(policy, num_samples=8)(td)["vla_action", "chunk"].shape
        torch.Size([5, 8, 6, 2])
    """

    def __init__(
        self,
        policy: FlowPolicy,
        *,
        num_steps: int = 10,
        num_samples: int | None = None,
        tensor_keys: ChunkSamplerKeys | None = None,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        if not isinstance(policy, FlowPolicy):
            raise TypeError(f"policy must implement rfd_torchrl.models.FlowPolicy, got {type(policy).__name__}")
        time_grid(num_steps)
        if num_samples is not None:
            check_int("num_samples (K)", num_samples, 1)
        self.policy = policy
        self.num_steps = int(num_steps)
        self.num_samples = None if num_samples is None else int(num_samples)
        self.generator = generator
        self._init_keys(tensor_keys)

    default_keys = ChunkSamplerKeys()

    def _set_io_keys(self) -> None:
        self.in_keys, self.out_keys = [self.tensor_keys.observation], [self.tensor_keys.chunk]

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        context = self.policy.encode(tensordict.get(self.in_keys[0]))
        if self.num_samples is not None:
            context = self.policy.expand_context(context, self.num_samples)
        chunk = sample_chunks(self.policy, context, num_steps=self.num_steps, generator=self.generator)
        tensordict.set(self.out_keys[0], self.policy.unnormalize_action(chunk))
        return tensordict
