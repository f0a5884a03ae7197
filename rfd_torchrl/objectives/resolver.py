"""Training the resolver (paper Sec. 4.2, Appendix D.3).

Targets are the empirical per-coordinate mean ``mu_hat`` and standard deviation
``sigma_hat`` of ``M = 32`` VLA continuations at ``o+`` over the executed segment
(VLA chunk positions ``0:s``, normalised units). The loss is Smooth-L1 on the mean
and on the log-std; checkpoints are selected by the validation negative
log-likelihood per coordinate of held-out VLA samples.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor

from rfd_torchrl import keys
from rfd_torchrl.modules.resolver import Resolver, gaussian_log_density
from rfd_torchrl.objectives.common import KeyedLoss

__all__ = ["ResolverLoss", "segment_moments", "resolver_nll"]


def segment_moments(samples: Tensor, s: int, *, min_scale: float = 1e-3) -> tuple[Tensor, Tensor]:
    """Per-coordinate mean and std of chunk samples ``[*B, M, H, A]`` over positions ``0:s``.

    Returns ``([*B, s, A], [*B, s, A])``; the std (unbiased, ``M >= 2``) is floored at
    ``min_scale`` so that its log stays finite.

    Example:
        >>> x = torch.tensor([[[[0.0]], [[2.0]]]])  # B=1, M=2, H=1, A=1
        >>> [t.flatten().tolist() for t in segment_moments(x, 1)]
        [[1.0], [1.4142135381698608]]
    """
    if samples.shape[-3] < 2:
        raise ValueError(f"need M >= 2 samples per observation for a std, got M={samples.shape[-3]}")
    seg = samples[..., :s, :]
    return seg.mean(-3), seg.std(-3).clamp_min(min_scale)


def resolver_nll(loc: Tensor, log_scale: Tensor, samples: Tensor) -> Tensor:
    """Mean negative log-likelihood per coordinate of held-out segments ``[*B, M, s, A]``.

    The checkpoint-selection criterion of the paper (lower is better).

    Example:
        >>> nll = resolver_nll(torch.zeros(1, 2, 1), torch.zeros(1, 2, 1), torch.zeros(1, 3, 2, 1))
        >>> round(float(nll), 4)  # 0.5 * log(2 pi)
        0.9189
    """
    n_coord = samples.shape[-1] * samples.shape[-2]
    return -(gaussian_log_density(samples, loc, log_scale) / n_coord).mean()


class ResolverLoss(KeyedLoss):
    """Smooth-L1 regression of the resolver's ``(mu, log sigma)`` onto empirical VLA moments.

    ``loss_loc = SmoothL1(mu, mu_hat)``, ``loss_log_scale = SmoothL1(log sigma, log sigma_hat)``.
    Reads ``obs_plus`` (or, when the batch holds them, the precomputed frozen-VLA features
    ``features``, :data:`~rfd_torchrl.keys.RESOLVER_FEATURES`) and the targets
    ``("resolver_target", "loc"/"scale")`` (its ``in_keys``; renamable with
    :meth:`set_keys`) and returns ``out_keys``.

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> vla = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=8, width=16, depth=1)
        >>> loss_fn = ResolverLoss(Resolver(vla, s=4, hidden=(32,)))
        >>> td = TensorDict({keys.OBS_PLUS: torch.randn(5, 3), keys.RESOLVER_TARGET_LOC: torch.zeros(5, 4, 2),
        ...                  keys.RESOLVER_TARGET_SCALE: torch.ones(5, 4, 2)}, batch_size=[5])
        >>> sorted(loss_fn(td).keys()), loss_fn.in_keys[0]
        (['loss_loc', 'loss_log_scale'], ('handoff', 'obs_plus'))
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by the loss.

        Attributes:
            obs_plus: handoff observation.
            target_loc: empirical mean ``[*B, s, A]``.
            target_scale: empirical std ``[*B, s, A]``.
            features: precomputed features of ``o+`` ``[*B, F]`` (read instead of ``obs_plus``
                when present).
        """

        obs_plus: NestedKey = keys.OBS_PLUS
        target_loc: NestedKey = keys.RESOLVER_TARGET_LOC
        target_scale: NestedKey = keys.RESOLVER_TARGET_SCALE
        features: NestedKey = keys.RESOLVER_FEATURES

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_loc", "loss_log_scale"]

    def __init__(self, resolver: Resolver, *, beta: float = 1.0):
        super().__init__()
        if not isinstance(resolver, Resolver):
            raise TypeError(f"resolver must be a rfd_torchrl.modules.Resolver, got {type(resolver).__name__}")
        if beta <= 0:
            raise ValueError(f"Smooth-L1 beta must be > 0, got {beta}")
        self.resolver = resolver
        self.beta = float(beta)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        features = tensordict.get(k.features, None)
        if features is None:
            features = self.resolver.features(tensordict.get(k.obs_plus))
        loc, log_scale = self.resolver.head(features)
        target_loc = tensordict.get(k.target_loc)
        target_log_scale = tensordict.get(k.target_scale).clamp_min(1e-6).log()
        smooth = torch.nn.functional.smooth_l1_loss
        return TensorDict(
            {
                "loss_loc": smooth(loc, target_loc, beta=self.beta),
                "loss_log_scale": smooth(log_scale, target_log_scale, beta=self.beta),
            },
            batch_size=[],
        )

