"""Real-Time Chunking (Black, Galliker, Levine 2025) as a proposer: guided sampling of the base VLA at ``o-``.

The sampler itself is pure and lives in :mod:`rfd_torchrl.flow.guidance`
(:func:`~rfd_torchrl.flow.rtc_sample`); this module holds its settings and the thin
proposer that feeds it the handoff's ``Y``, weights and validity (docs/method.md, Baselines).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from rfd_torchrl.flow import RTC_SCHEDULES, rtc_prefix_weights, rtc_sample
from rfd_torchrl.modules.proposers.base import Proposer
from rfd_torchrl.utils.checks import check_int

__all__ = ["RTCConfig", "RTCProposer"]


@dataclass(frozen=True)
class RTCConfig:
    """RTC's settings (paper App. settings: EXP schedule, ``beta = 10``, full Jacobian).

    Attributes:
        s: the execution horizon; the guidance horizon is ``end = H - s``.
        schedule: prefix-weight schedule, one of :data:`~rfd_torchrl.flow.RTC_SCHEDULES`.
        max_guidance_weight: ``beta`` (the Kinetix reference uses 5).
        stop_gradient: identity Jacobian (LeRobot's variant), for comparison only.

    Example:
        >>> RTCConfig(s=10).schedule
        'exp'
    """

    s: int
    schedule: str = "exp"
    max_guidance_weight: float = 10.0
    stop_gradient: bool = False

    def __post_init__(self):
        s = self.s
        check_int("execution horizon s", s, 1)
        if self.schedule not in RTC_SCHEDULES:
            raise ValueError(f"unknown RTC prefix-weight schedule {self.schedule!r}; expected one of {list(RTC_SCHEDULES)}")
        if not self.max_guidance_weight > 0:
            raise ValueError(f"max guidance weight beta must be > 0, got {self.max_guidance_weight!r}")


class RTCProposer(Proposer):
    """RTC as a proposer: ``K`` guided samples of the base VLA at ``o-`` (see :func:`~rfd_torchrl.flow.rtc_sample`).

    Reads ``o-``, ``P``, ``d``, the previous plan ``Y`` (``P`` is written into
    ``Y[0:d]``) and its validity :data:`~rfd_torchrl.keys.PREV_VALID`: the prefix
    weights are multiplied by it, so the first chunk of an episode (no previous plan)
    is sampled unguided, as in the RTC reference, and positions past the previous
    chunk's end (padding, when the delay grows) are never guided. The ``K`` samples
    share one encoding; the vector-Jacobian products are batched over ``B x K``. Gradients are enabled inside sampling even when the
    caller runs under ``torch.no_grad``; under ``torch.inference_mode`` the proposer
    leaves inference mode for the call (its outputs are ordinary tensors). Delays must
    satisfy ``0 <= d <= min(d_max, s, H - s)``.

    Args:
        policy: the base VLA. config: an :class:`RTCConfig` (``s``, schedule, ``beta``).
        num_samples, num_steps, tensor_keys, generator: as :class:`Proposer`.

    Example:
        >>> from tensordict import TensorDict
        >>> from rfd_torchrl import keys
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> policy = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=8, width=16, depth=1)
        >>> td = TensorDict({keys.OBS_MINUS: torch.randn(2, 3), keys.PREFIX: torch.randn(2, 3, 2),
        ...                  keys.DELAY: torch.tensor([1, 3]), keys.PREV_CHUNK: torch.randn(2, 8, 2),
        ...                  keys.PREV_VALID: torch.ones(2, 8, dtype=torch.bool)}, [2])
        >>> with torch.no_grad():
        ...     out = RTCProposer(policy, RTCConfig(s=3), num_samples=4)(td)
        >>> out[keys.PROPOSALS].shape
        torch.Size([2, 4, 8, 2])
    """

    reads = ("prefix", "delay", "prev_chunk", "prev_valid")

    def __init__(self, policy, config: RTCConfig, **kwargs):
        if not isinstance(config, RTCConfig):
            raise TypeError(f"config must be an RTCConfig, got {type(config).__name__}")
        super().__init__(policy, **kwargs)
        if config.s > self.policy.horizon:
            raise ValueError(f"execution horizon s={config.s} exceeds the policy's chunk length H={self.policy.horizon}")
        self.config = config

    def _needs_grad(self) -> bool:
        return not self.config.stop_gradient

    def _max_delay(self, prefix_length: int) -> int:
        s, H = self.config.s, self.policy.horizon
        return min(prefix_length, s, H - s)

    def _propose(self, context, noise, cond):
        cfg, policy = self.config, self.policy
        weights = rtc_prefix_weights(cond.delay, policy.horizon, cfg.s, cfg.schedule) * cond.prev_valid

        def velocity(z: Tensor, tau: Tensor) -> Tensor:
            return policy.velocity(z, tau, context)

        return rtc_sample(
            velocity,
            noise,
            self.num_steps,
            target=cond.prev_chunk_norm,
            weights=weights,
            max_guidance_weight=cfg.max_guidance_weight,
            stop_gradient=cfg.stop_gradient,
        )
