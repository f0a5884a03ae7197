"""TT-RTC (Black, Ren, Equi, Levine 2025): training-time prefix conditioning (method.md, Baselines).

For a handoff example with observation ``o-``, delay ``d`` and demonstrated chunk
``B_D`` (whose first ``d`` actions are the committed prefix ``P``), noise ``eps`` and a
shared flow time ``tau``:

    z_i   = B_D,i                              for i < d   (clean prefix, tau_i = 0)
    z_i   = tau eps_i + (1 - tau) B_D,i        for i >= d  (tau_i = tau)
    L     = mean over valid i >= d of || v(z, tau_.. | o-)_i - (eps_i - B_D,i) ||^2 / A

Positions ``0:d`` and padded positions (``action_is_pad``) are excluded from the mean.
The same network class serves as the base VLA (uniform time) and as this
prefix-conditioned network; :class:`~rfd_torchrl.modules.proposers.TTRTCProposer`
samples it.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from .. import keys
from ..delays import DelayDistribution
from ..flow import TimeSampler, interpolate, per_position_time, prefix_mask, velocity_target
from ..models.interface import FlowPolicy
from .flow_matching import FlowMatchingLoss, masked_mean

__all__ = ["TTRTCLoss"]


class TTRTCLoss(FlowMatchingLoss):
    """TT-RTC's loss: flow matching on positions ``d:H`` given the clean prefix at ``tau = 0``.

    Reads ``o-``, the delay ``d`` ``[*B]`` (long, may differ per example), the
    demonstrated chunk ``B_D`` ``[*B, H, A]`` (physical; ``B_D[0:d] = P``) and, when
    present, ``action_is_pad``, ``flow_noise`` ``[*B, H, A]`` and ``flow_time`` ``[*B]``
    (fixed draws, as :class:`~rfd_torchrl.objectives.FlowMatchingLoss`).

    The delay distribution belongs to the data sampler: a handoff sampler draws ``d``
    per example because ``o-`` depends on it, and the loss uses the ``d`` it is given.
    Only when the input has no delay entry (TT-RTC's original setting, where the
    observation is at the chunk start and the prefix is the chunk's first ``d``
    actions) does the loss draw ``d`` from ``delay_distribution`` (uniform or
    ``p(d) ∝ exp(d_max - d)``, :class:`~rfd_torchrl.delays.DelayDistribution`).

    Returns a tensordict with no batch dimension: ``loss_ttrtc`` and the detached
    diagnostic ``delay_mean``.

    Keys (rename with :meth:`set_keys`): ``observation`` (default ``o-``), ``delay``,
    ``action_chunk``, ``action_is_pad``, ``noise``, ``flow_time``.

    Args:
        policy: the prefix-conditioned :class:`~rfd_torchrl.models.FlowPolicy`.
        time_sampler: law of ``tau`` (``"beta"``, SmolVLA's, or ``"uniform"``).
        delay_distribution: law of ``d`` used only when the input lacks the delay key.

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> from rfd_torchrl import keys
        >>> policy = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=6, width=16, depth=1)
        >>> td = TensorDict({keys.OBS_MINUS: torch.randn(8, 3), keys.DELAY: torch.randint(0, 4, (8,)),
        ...                  keys.ACTION_CHUNK: torch.randn(8, 6, 2)}, batch_size=[8])
        >>> TTRTCLoss(policy)(td)["loss_ttrtc"].shape
        torch.Size([])
        >>> loss = TTRTCLoss(policy, delay_distribution=DelayDistribution.exponential(3))
        >>> float(loss(td.exclude(keys.DELAY))["loss_ttrtc"].detach()) > 0
        True
    """

    @dataclass
    class _AcceptedKeys(FlowMatchingLoss._AcceptedKeys):
        """Tensordict keys read by the loss.

        Attributes:
            observation: ``o-`` passed to ``policy.encode``.
            delay: delay ``d`` ``[*B]`` (long).
            action_chunk: demonstrated chunk ``B_D`` ``[*B, H, A]`` (physical units).
            action_is_pad: padding mask ``[*B, H]`` (optional in the input).
            noise: fixed flow noise (optional in the input).
            flow_time: fixed flow time per chunk (optional in the input).
        """

        observation: NestedKey = keys.OBS_MINUS
        delay: NestedKey = keys.DELAY

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        policy: FlowPolicy,
        *,
        time_sampler: str | TimeSampler = "beta",
        delay_distribution: DelayDistribution | None = None,
    ):
        super().__init__(policy, time_sampler=time_sampler)
        if delay_distribution is not None:
            if not isinstance(delay_distribution, DelayDistribution):
                raise TypeError(
                    f"delay_distribution must be a DelayDistribution, got {type(delay_distribution).__name__}"
                )
            if delay_distribution.max >= policy.horizon:
                raise ValueError(
                    f"delay distribution reaches d_max={delay_distribution.max}, which leaves no position to "
                    f"regress in a chunk of horizon H={policy.horizon} (need d_max < H)"
                )
        self.delay_distribution = delay_distribution

    @property
    def in_keys(self) -> list[NestedKey]:
        return super().in_keys + [self.tensor_keys.delay]

    def _delay(self, tensordict: TensorDictBase, batch: torch.Size, device) -> torch.Tensor:
        d = tensordict.get(self.tensor_keys.delay, None)
        if d is None:
            if self.delay_distribution is None:
                raise KeyError(
                    f"TTRTCLoss: the input has no delay at {self.tensor_keys.delay!r} and no delay_distribution "
                    "was given to draw one"
                )
            return self.delay_distribution.sample(batch, device=device)
        if d.is_floating_point():
            raise TypeError(f"delay at {self.tensor_keys.delay!r} must be an integer tensor, got dtype {d.dtype}")
        return d.to(device=device, dtype=torch.long).expand(batch)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        policy = self.policy
        chunk = self.normalized_chunk(tensordict)
        batch = chunk.shape[:-2]
        delay = self._delay(tensordict, batch, chunk.device)
        committed = prefix_mask(delay, policy.horizon)
        noise, tau = self.draw_noise_and_time(tensordict, chunk)
        tau_per_position = per_position_time(tau, committed)
        z = torch.where(committed.unsqueeze(-1), chunk, interpolate(chunk, noise, tau_per_position))
        context = policy.encode(tensordict.get(self.tensor_keys.observation))
        v = policy.velocity(z, tau_per_position, context)
        error = (v - velocity_target(chunk, noise)).pow(2).mean(-1)
        valid = ~committed
        pad = tensordict.get(self.tensor_keys.action_is_pad, None)
        if pad is not None:
            valid = valid & ~pad
        loss = masked_mean(error, valid)
        return TensorDict(
            {"loss_ttrtc": loss, "delay_mean": delay.to(chunk.dtype).mean().detach()}, batch_size=[]
        )
