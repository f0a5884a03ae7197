"""The policy interface shared by the VLA, every student and every baseline.

A flow chunk policy is split the way SmolVLA is: an expensive ``encode`` of the
observation, run once per observation and shareable across ``K`` samples (SmolVLA's
prefix pass and key/value cache), and a cheap ``velocity`` evaluated at every Euler
step (SmolVLA's action expert). ``features`` exposes what a resolver reads
(paper Sec. 4.2).

The policy works in its own *normalised* action space: chunks ``z``, prefixes and
samples passed to :meth:`FlowPolicy.velocity` are normalised with
:meth:`FlowPolicy.normalize_action`; samplers and losses convert physical actions at
their boundaries.
"""
from __future__ import annotations

import abc

import torch
from tensordict import TensorDictBase
from torch import Tensor, nn

from rfd_torchrl.utils.checks import check_int

__all__ = ["FlowPolicy", "expand_context"]


def expand_context(context: TensorDictBase, num_samples: int) -> TensorDictBase:
    """Shares one encoded context across ``K`` samples without copying it.

    Returns a view with batch size ``[*B, K]`` whose entries are stride-0 expansions
    of the ``[*B]`` context, so ``K`` samples cost one ``encode``.

    Example:
        >>> from tensordict import TensorDict
        >>> ctx = TensorDict({"embedding": torch.randn(2, 8)}, batch_size=[2])
        >>> expand_context(ctx, 5)["embedding"].shape
        torch.Size([2, 5, 8])
    """
    check_int("num_samples (K)", num_samples, 1)
    return context.unsqueeze(-1).expand(*context.batch_size, int(num_samples))


class FlowPolicy(nn.Module, abc.ABC):
    """Abstract flow chunk policy: ``encode`` once, ``velocity`` per step, ``features``.

    Subclasses implement

    * ``encode(observation) -> context``: a :class:`~tensordict.TensorDictBase` whose
      batch size is the observation's batch shape ``[*B]``;
    * ``velocity(z, tau, context) -> v``: ``z`` ``[*B, H, A]`` (normalised actions),
      ``tau`` a flow time per position ``[*B, H]`` (``0`` on committed prefix
      positions, the shared time elsewhere), ``v`` the velocity ``dz/dtau``;
    * ``features(context) -> [*B, F]``: frozen features for the resolver.

    The same network serves as base policy (uniform time) and as prefix-conditioned
    student (per-position time). ``horizon`` (``H``) and ``action_dim`` (``A``) are
    attributes. Action normalisation is an affine map ``(a - loc) / scale`` with
    buffers set by :meth:`set_action_stats`.

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> policy = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=8, width=32, depth=1)
        >>> ctx = policy.encode(torch.randn(4, 3))
        >>> v = policy.velocity(torch.randn(4, 8, 2), torch.rand(4, 8), ctx)
        >>> v.shape, policy.features(ctx).shape
        (torch.Size([4, 8, 2]), torch.Size([4, 32]))
    """

    horizon: int
    action_dim: int

    def __init__(self, *, horizon: int, action_dim: int):
        super().__init__()
        check_int("horizon H", horizon, 1)
        check_int("action_dim", action_dim, 1)
        self.horizon = int(horizon)
        self.action_dim = int(action_dim)
        self.register_buffer("action_loc", torch.zeros(self.action_dim))
        self.register_buffer("action_scale", torch.ones(self.action_dim))

    # -- the interface -------------------------------------------------------------
    @abc.abstractmethod
    def encode(self, observation) -> TensorDictBase:
        """Encodes an observation batch ``[*B, ...]`` into a context with batch ``[*B]``."""

    @abc.abstractmethod
    def velocity(self, z: Tensor, tau: Tensor, context: TensorDictBase) -> Tensor:
        """The velocity ``v(z, tau | context)`` ``[*B, H, A]`` for per-position times ``tau``."""

    @abc.abstractmethod
    def features(self, context: TensorDictBase) -> Tensor:
        """Features ``[*B, F]`` of the encoded observation, read by the resolver."""

    @property
    def feature_dim(self) -> int:
        """Size ``F`` of :meth:`features`; subclasses with a fixed size override it."""
        raise NotImplementedError(f"{type(self).__name__} does not declare feature_dim")

    def expand_context(self, context: TensorDictBase, num_samples: int) -> TensorDictBase:
        """Shares a context ``[*B]`` across ``K`` samples as ``[*B, K]`` (no copy by default).

        Policies whose context cannot be expanded as a tensordict view (for example a
        key/value cache that must be materialised) override this.
        """
        return expand_context(context, num_samples)

    # -- action normalisation --------------------------------------------------------
    @torch.no_grad()
    def set_action_stats(self, loc: Tensor, scale: Tensor, *, min_scale: float = 1e-6) -> None:
        """Sets the affine action normalisation ``(a - loc) / scale`` (per coordinate).

        Example:
            >>> from rfd_torchrl.models import MixerFlowPolicy
            >>> p = MixerFlowPolicy(obs_dim=1, action_dim=2, horizon=4, width=16, depth=1)
            >>> p.set_action_stats(torch.tensor([1.0, 0.0]), torch.tensor([2.0, 1.0]))
            >>> p.normalize_action(torch.tensor([3.0, 1.0]))
            tensor([1., 1.])
        """
        loc = torch.as_tensor(loc, dtype=self.action_loc.dtype).reshape(-1)
        scale = torch.as_tensor(scale, dtype=self.action_scale.dtype).reshape(-1)
        if loc.numel() != self.action_dim or scale.numel() != self.action_dim:
            raise ValueError(
                f"action stats must have {self.action_dim} entries, got loc {tuple(loc.shape)}, scale {tuple(scale.shape)}"
            )
        if not (torch.isfinite(loc).all() and torch.isfinite(scale).all()):
            raise ValueError(f"action stats must be finite, got loc={loc.tolist()}, scale={scale.tolist()}")
        self.action_loc.copy_(loc)
        self.action_scale.copy_(scale.clamp_min(min_scale))

    def normalize_action(self, action: Tensor) -> Tensor:
        """Physical actions ``[..., A]`` to the policy's normalised space."""
        return (action - self.action_loc) / self.action_scale

    def unnormalize_action(self, action: Tensor) -> Tensor:
        """Normalised actions ``[..., A]`` back to physical units."""
        return action * self.action_scale + self.action_loc
