"""The resolver: a diagonal Gaussian fit of ``pi_VLA(U | o+)`` over the executed segment.

Paper Sec. 4.2 and Appendix C: an MLP on frozen VLA features of ``o+`` (hidden 754,
512, 256; LayerNorm + GELU after each; no dropout) with two linear heads predicts the
per-coordinate mean ``mu`` and log-std ``log sigma`` of the ``s x A`` segment that
would execute (VLA chunk positions ``0:s``), in the VLA's normalised action space.
Candidates ``U^k`` are scored by their Gaussian log density; the ranking equals the
variance-normalised distance ``sum_j ((U_j - mu_j) / sigma_j)^2`` (smallest first).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor, nn

from rfd_torchrl import keys
from rfd_torchrl.models.interface import FlowPolicy
from rfd_torchrl.models.layers import ObservationEncoder
from rfd_torchrl.modules.keyed import KeyedModule
from rfd_torchrl.utils.checks import check_int

__all__ = ["GaussianHead", "Resolver", "ResolverKeys", "gaussian_log_density", "standardized_distance"]


def gaussian_log_density(segments: Tensor, loc: Tensor, log_scale: Tensor) -> Tensor:
    """Diagonal-Gaussian log density of segments ``[*B, K, s, A]`` under ``N(loc, exp(log_scale)^2)``.

    ``loc`` / ``log_scale`` are ``[*B, s, A]`` (shared across the ``K`` candidates).
    Returns ``[*B, K]``.

    Example:
        >>> u = torch.zeros(1, 1, 2, 1)
        >>> round(float(gaussian_log_density(u, torch.zeros(1, 2, 1), torch.zeros(1, 2, 1))), 4)
        -1.8379
    """
    loc, log_scale = loc.unsqueeze(-3), log_scale.unsqueeze(-3)
    z = (segments - loc) * torch.exp(-log_scale)
    return (-0.5 * z.pow(2) - log_scale - 0.5 * math.log(2 * math.pi)).sum((-2, -1))


def standardized_distance(segments: Tensor, loc: Tensor, scale: Tensor) -> Tensor:
    """``sum_j ((U_j - mu_j) / sigma_j)^2`` per candidate ``[*B, K]`` (Appendix C, Eq. ranking).

    Example:
        >>> standardized_distance(torch.ones(1, 1, 1, 2), torch.zeros(1, 1, 2), torch.tensor([[[1.0, 2.0]]]))
        tensor([[1.2500]])
    """
    return ((segments - loc.unsqueeze(-3)) / scale.unsqueeze(-3)).pow(2).sum((-2, -1))


class GaussianHead(nn.Module):
    """MLP ``features -> (mu, log sigma)`` of an ``s x A`` segment.

    Hidden widths default to the paper's ``(754, 512, 256)``, each followed by LayerNorm
    and GELU; two linear heads. The log-std is clamped to ``[min_log_scale,
    max_log_scale]`` to keep scores finite.

    Example:
        >>> head = GaussianHead(feature_dim=16, s=10, action_dim=2, hidden=(32, 32))
        >>> loc, log_scale = head(torch.randn(3, 16))
        >>> loc.shape, log_scale.shape
        (torch.Size([3, 10, 2]), torch.Size([3, 10, 2]))
    """

    def __init__(
        self,
        feature_dim: int,
        s: int,
        action_dim: int,
        *,
        hidden: Sequence[int] = (754, 512, 256),
        min_log_scale: float = -7.0,
        max_log_scale: float = 3.0,
    ):
        super().__init__()
        for name, value in dict(feature_dim=feature_dim, s=s, action_dim=action_dim).items():
            check_int(name, value, 1)
        if min_log_scale >= max_log_scale:
            raise ValueError(f"need min_log_scale < max_log_scale, got {min_log_scale} >= {max_log_scale}")
        self.s, self.action_dim = int(s), int(action_dim)
        layers: list[nn.Module] = []
        width = int(feature_dim)
        for h in hidden:
            layers += [nn.Linear(width, h), nn.LayerNorm(h), nn.GELU()]
            width = h
        self.trunk = nn.Sequential(*layers)
        self.loc_head = nn.Linear(width, self.s * self.action_dim)
        self.log_scale_head = nn.Linear(width, self.s * self.action_dim)
        self.min_log_scale, self.max_log_scale = float(min_log_scale), float(max_log_scale)

    def forward(self, features: Tensor) -> tuple[Tensor, Tensor]:
        h = self.trunk(features)
        shape = (*features.shape[:-1], self.s, self.action_dim)
        loc = self.loc_head(h).reshape(shape)
        log_scale = self.log_scale_head(h).reshape(shape).clamp(self.min_log_scale, self.max_log_scale)
        return loc, log_scale


@dataclass(frozen=True)
class ResolverKeys:
    """Tensordict keys of a :class:`Resolver` (defaults: :mod:`rfd_torchrl.keys`).

    Attributes:
        observation: ``o+``, the observation at handoff.
        loc, log_scale: outputs, the segment's mean and log-std ``[*B, s, A]``.

    Example:
        >>> ResolverKeys().observation
        ('handoff', 'obs_plus')
    """

    observation: NestedKey = keys.OBS_PLUS
    loc: NestedKey = keys.RESOLVER_LOC
    log_scale: NestedKey = keys.RESOLVER_LOG_SCALE


class Resolver(KeyedModule):
    """Predicts the VLA's segment Gaussian at ``o+`` and writes ``("resolver", "loc"/"log_scale")``.

    Features come from the frozen VLA (``vla.features(vla.encode(o+))``, the paper's
    choice) or, with ``encoder`` given, from a lightweight trainable observation
    encoder instead (so resolution does not run the VLA's encoder: the paper's stated
    limitation). The Gaussian lives in the VLA's normalised action space; the
    normalisation buffers are copied from the VLA so that physical candidates can be
    scored (:meth:`normalize`).

    Args:
        vla: the frozen base policy (features and action normalisation).
        segment: ``s``, the executed segment length.
        hidden: MLP widths (paper: 754, 512, 256).
        encoder: optional module ``o+ -> features`` replacing the VLA's features.
        feature_dim: the encoder's output width (required with ``encoder``).
        tensor_keys: a :class:`ResolverKeys` (or rename later with ``set_keys``).

    Example:
        >>> from tensordict import TensorDict
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> vla = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=8, width=16, depth=1)
        >>> resolver = Resolver(vla, s=4, hidden=(32,))
        >>> td = resolver(TensorDict({("handoff", "obs_plus"): torch.randn(5, 3)}, batch_size=[5]))
        >>> td["resolver", "loc"].shape
        torch.Size([5, 4, 2])
    """

    def __init__(
        self,
        vla: FlowPolicy,
        *,
        s: int,
        hidden: Sequence[int] = (754, 512, 256),
        encoder: nn.Module | None = None,
        feature_dim: int | None = None,
        tensor_keys: ResolverKeys | None = None,
    ):
        super().__init__()
        if not isinstance(vla, FlowPolicy):
            raise TypeError(f"vla must implement rfd_torchrl.models.FlowPolicy, got {type(vla).__name__}")
        if check_int("execution horizon s", s, 1) > vla.horizon:
            raise ValueError(f"execution horizon s must be an integer in [1, H={vla.horizon}], got {s!r}")
        # Kept out of the module tree: the VLA is frozen and owned elsewhere.
        object.__setattr__(self, "_vla", vla)
        self.encoder = encoder
        if encoder is None:
            feature_dim = vla.feature_dim
        elif feature_dim is None:
            raise ValueError("feature_dim is required with a custom encoder")
        self.head = GaussianHead(feature_dim, s, vla.action_dim, hidden=hidden)
        self.register_buffer("action_loc", vla.action_loc.detach().clone())
        self.register_buffer("action_scale", vla.action_scale.detach().clone())
        self.s = int(s)
        self._init_keys(tensor_keys)

    default_keys = ResolverKeys()

    def _set_io_keys(self) -> None:
        k = self.tensor_keys
        self.in_keys = [k.observation]
        self.out_keys = [k.loc, k.log_scale]

    @classmethod
    def with_observation_encoder(cls, vla: FlowPolicy, obs_dim: int, *, s: int, width: int = 256, **kwargs):
        """A resolver on a small trainable MLP encoder of ``o+`` instead of VLA features.

        Example:
            >>> from rfd_torchrl.models import MixerFlowPolicy
            >>> vla = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=8, width=16, depth=1)
            >>> Resolver.with_observation_encoder(vla, 3, s=4, width=32, hidden=(32,)).head.s
            4
        """
        return cls(vla, s=s, encoder=ObservationEncoder(obs_dim, width, hidden=width), feature_dim=width, **kwargs)

    @property
    def vla(self) -> FlowPolicy:
        return self._vla

    def normalize(self, actions: Tensor) -> Tensor:
        """Physical actions ``[..., A]`` to the VLA's normalised space."""
        return (actions - self.action_loc) / self.action_scale

    def features(self, observation) -> Tensor:
        """Features of ``o+``: the frozen VLA's (no gradient) or the lightweight encoder's."""
        if self.encoder is not None:
            return self.encoder(observation)
        with torch.no_grad():
            return self._vla.features(self._vla.encode(observation))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loc, log_scale = self.head(self.features(tensordict.get(self.in_keys[0])))
        tensordict.set(self.out_keys[0], loc)
        tensordict.set(self.out_keys[1], log_scale)
        return tensordict
