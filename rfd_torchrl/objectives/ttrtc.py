"""TT-RTC (Black, Ren, Equi, Levine 2025): training-time prefix conditioning (docs/method.md, Baselines).

For a handoff example with observation ``o-``, delay ``d`` and demonstrated chunk
``B_D = a_{t-d : t-d+H}`` (:data:`~rfd_torchrl.keys.DEMO_CHUNK`; its first ``d`` actions
are the committed prefix ``P``), noise ``eps`` and a shared flow time ``tau``:

    z_i   = B_D,i                              for i < d   (clean prefix, tau_i = 0)
    z_i   = tau eps_i + (1 - tau) B_D,i        for i >= d  (tau_i = tau)
    L     = mean over valid i >= d of || v(z, tau_.. | o-)_i - (eps_i - B_D,i) ||^2 / A

Positions ``0:d`` and padded positions (:data:`~rfd_torchrl.keys.DEMO_IS_PAD`) are excluded from the mean.
The same network class serves as the base VLA (uniform time) and as this
prefix-conditioned network; :class:`~rfd_torchrl.modules.proposers.TTRTCProposer`
samples it.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor

from rfd_torchrl import keys
from rfd_torchrl.delays import DelayDistribution
from rfd_torchrl.flow import TimeSampler, interpolate, per_position_time, prefix_mask, velocity_target
from rfd_torchrl.models.interface import FlowPolicy
from rfd_torchrl.objectives.common import HANDOFF_BATCH_HINT, masked_mean, normalized_chunk, require_entries
from rfd_torchrl.objectives.flow_matching import FlowMatchingLoss

__all__ = ["TTRTCLoss"]


class TTRTCLoss(FlowMatchingLoss):
    """TT-RTC's loss: flow matching on positions ``d:H`` given the clean prefix at ``tau = 0``.

    Reads a handoff batch (:func:`~rfd_torchrl.data.make_training_buffer`): ``o-``, the delay
    ``d`` ``[*B]`` (long, may differ per example), the demonstrated chunk ``B_D``
    ``[*B, H, A]`` at :data:`~rfd_torchrl.keys.DEMO_CHUNK` (physical; it starts at
    ``o-``'s time and ``B_D[0:d] = P``) and, when present, its padding
    :data:`~rfd_torchrl.keys.DEMO_IS_PAD`, ``flow_noise`` ``[*B, H, A]`` and
    ``flow_time`` ``[*B]`` (fixed draws, as :class:`~rfd_torchrl.objectives.FlowMatchingLoss`).

    The delay distribution belongs to the data sampler: a handoff sampler draws ``d``
    per example because ``o-`` depends on it, and the loss uses the ``d`` it is given.
    Only when the input has no delay entry (TT-RTC's original setting, where the
    observation is at the chunk start and the prefix is the chunk's first ``d``
    actions) does the loss draw ``d`` from ``delay_distribution`` (uniform or
    ``p(d) ∝ exp(d_max - d)``, :class:`~rfd_torchrl.delays.DelayDistribution`).

    Returns a tensordict with no batch dimension: ``loss_ttrtc`` and the detached
    diagnostic ``delay_mean``. A batch without ``o-`` or ``B_D`` (e.g. a base batch)
    raises a ``KeyError`` naming the missing entries and the handoff buffer to use.

    Keys (rename with :meth:`set_keys`): ``observation`` (default ``o-``), ``action_chunk``
    (default :data:`~rfd_torchrl.keys.DEMO_CHUNK`), ``action_is_pad`` (default
    :data:`~rfd_torchrl.keys.DEMO_IS_PAD`), ``noise``, ``flow_time``, ``delay``.

    Args:
        policy: the prefix-conditioned :class:`~rfd_torchrl.models.FlowPolicy`.
        time_sampler: law of ``tau`` (``"beta"``, SmolVLA's, or ``"uniform"``).
        delay_distribution: law of ``d`` used only when the input lacks the delay key.
        generator: ``torch.Generator`` of the noise, flow-time and (drawn) delay samples
            (``None``, the default: the global torch RNG).

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> from rfd_torchrl import keys
        >>> policy = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=6, width=16, depth=1)
        >>> td = TensorDict({keys.OBS_MINUS: torch.randn(8, 3), keys.DELAY: torch.randint(0, 4, (8,)),
        ...                  keys.DEMO_CHUNK: torch.randn(8, 6, 2)}, batch_size=[8])
        >>> loss = TTRTCLoss(policy)
        >>> loss(td)["loss_ttrtc"].shape, loss.out_keys
        (torch.Size([]), ['loss_ttrtc', 'delay_mean'])
        >>> loss = TTRTCLoss(policy, delay_distribution=DelayDistribution.exponential(3))
        >>> float(loss(td.exclude(keys.DELAY))["loss_ttrtc"].detach()) > 0
        True
    """

    @dataclass
    class _AcceptedKeys(FlowMatchingLoss._AcceptedKeys):
        """Tensordict keys read by the loss.

        Attributes:
            observation: ``o-`` passed to ``policy.encode``.
            action_chunk: demonstrated chunk ``B_D`` ``[*B, H, A]`` (physical units).
            action_is_pad: padding mask of ``B_D`` ``[*B, H]`` (optional in the input).
            noise: fixed flow noise (optional in the input).
            flow_time: fixed flow time per chunk (optional in the input).
            delay: delay ``d`` ``[*B]`` (long).
        """

        observation: NestedKey = keys.OBS_MINUS
        action_chunk: NestedKey = keys.DEMO_CHUNK
        action_is_pad: NestedKey = keys.DEMO_IS_PAD
        delay: NestedKey = keys.DELAY

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_ttrtc", "delay_mean"]

    def __init__(
        self,
        policy: FlowPolicy,
        *,
        time_sampler: str | TimeSampler = "beta",
        delay_distribution: DelayDistribution | None = None,
        generator: torch.Generator | None = None,
    ):
        super().__init__(policy, time_sampler=time_sampler, generator=generator)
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

    def _delay(self, tensordict: TensorDictBase, batch: torch.Size, device) -> torch.Tensor:
        d = tensordict.get(self.tensor_keys.delay, None)
        if d is None:
            if self.delay_distribution is None:
                raise KeyError(
                    f"{type(self).__name__}: the input has no delay at {self.tensor_keys.delay!r} and no "
                    "delay_distribution was given to draw one"
                )
            return self.delay_distribution.sample(batch, device=device, generator=self.generator)
        if d.is_floating_point():
            raise TypeError(f"delay at {self.tensor_keys.delay!r} must be an integer tensor, got dtype {d.dtype}")
        return d.to(device=device, dtype=torch.long).expand(batch)

    def prefix_conditioned_loss(self, tensordict: TensorDictBase, chunk: Tensor, delay: Tensor,
                                noise: Tensor | None) -> TensorDictBase:
        """TT-RTC's objective on a given normalised chunk ``[*B, H, A]`` with the clean prefix ``chunk[0:d]``.

        ``noise`` (``None``: the input's fixed noise, else a fresh draw) and the flow time
        (the input's or a draw) noise positions ``d:H``; the loss is the mean over valid
        positions ``i >= d`` (not in ``action_is_pad``) of ``|| v_i - (eps_i - chunk_i) ||^2 / A``.
        """
        policy = self.policy
        committed = prefix_mask(delay, policy.horizon)
        drawn, tau = self.draw_noise_and_time(tensordict, chunk)
        noise = drawn if noise is None else noise
        tau_per_position = per_position_time(tau, committed)
        z = torch.where(committed.unsqueeze(-1), chunk, interpolate(chunk, noise, tau_per_position))
        context = policy.encode(tensordict.get(self.tensor_keys.observation))
        v = policy.velocity(z, tau_per_position, context)
        error = (v - velocity_target(chunk, noise)).pow(2).mean(-1)
        valid = ~committed
        pad = tensordict.get(self.tensor_keys.action_is_pad, None)
        if pad is not None:
            valid = valid & ~pad
        return TensorDict(
            {self.out_keys[0]: masked_mean(error, valid), "delay_mean": delay.to(chunk.dtype).mean().detach()},
            batch_size=[],
        )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        require_entries(tensordict, self, ("observation", "action_chunk"), HANDOFF_BATCH_HINT)
        chunk = normalized_chunk(self.policy, tensordict.get(k.action_chunk), k.action_chunk)
        delay = self._delay(tensordict, chunk.shape[:-2], chunk.device)
        return self.prefix_conditioned_loss(tensordict, chunk, delay, None)
