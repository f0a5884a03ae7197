"""Prefix-clamped sampling of a prefix-conditioned network: TT-RTC's inference and the paper's RFD proposer.

TT-RTC (training-time conditioning) and RFD (paper Sec. 4.1) share their inference:
positions ``0:d`` carry the committed prefix ``P`` at flow time ``0`` before every
Euler step, the rest the shared ``tau``. They differ in how the network was trained
(:class:`~rfd_torchrl.objectives.TTRTCLoss` on demonstrations, :class:`~rfd_torchrl.objectives.RFDLoss`
on the VLA's field at ``o+``), so they are one sampler and two names.
"""
from __future__ import annotations

import torch

from rfd_torchrl.modules.sampler import sample_chunks
from rfd_torchrl.modules.proposers.base import Proposer

__all__ = ["TTRTCProposer", "RFDProposer"]


class TTRTCProposer(Proposer):
    """TT-RTC inference: prefix-clamped sampling of a prefix-conditioned network (docs/method.md, Baselines).

    Before every Euler step positions ``i < d`` are set to ``P`` with flow time
    ``tau_i = 0``, the rest carry the shared ``tau``:
    ``z <- where(i < d, P, z);  z <- z - v(z, [0]*d + [tau]*(H-d) | o-) / N``.
    The output's first ``d`` positions equal the physical ``P`` exactly. ``policy``
    should be trained with :class:`~rfd_torchrl.objectives.ttrtc.TTRTCLoss` (or RFD).

    Example:
        >>> from tensordict import TensorDict
        >>> from rfd_torchrl import keys
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> policy = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=6, width=16, depth=1)
        >>> td = TensorDict({keys.OBS_MINUS: torch.randn(2, 3), keys.PREFIX: torch.randn(2, 3, 2),
        ...                  keys.DELAY: torch.tensor([1, 3])}, batch_size=[2])
        >>> out = TTRTCProposer(policy, num_samples=4)(td)[keys.PROPOSALS]
        >>> out.shape, bool((out[1, :, :3] == td[keys.PREFIX][1]).all())
        (torch.Size([2, 4, 6, 2]), True)
    """

    reads = ("prefix", "delay")

    def _propose(self, context, noise, cond):
        return sample_chunks(
            self.policy, context, num_steps=self.num_steps, noise=noise, prefix=cond.prefix_norm, mask=cond.mask
        )

    def _finalize(self, chunk, cond):
        # Unnormalising is not bit-exact; the committed actions are known, write them back.
        return torch.where(cond.mask.unsqueeze(-1), cond.prefix, chunk)


class RFDProposer(TTRTCProposer):
    """The paper's asynchronous proposer: prefix-clamped sampling of an RFD student (Sec. 4.1).

    Inference is TT-RTC's (positions ``0:d`` clamped to ``P`` at ``tau = 0`` before every
    step); what differs is the training: the network was fitted with
    :class:`~rfd_torchrl.objectives.RFDLoss` to the VLA's field at ``o+``, so its
    continuations follow ``E_{O+|o-,P}[pi_VLA(. | O+)]`` (Proposition 2). Combine it
    with :class:`~rfd_torchrl.modules.ProposeResolveActor` and ``K = 32`` for RFD+PR.

    Example:
        >>> from tensordict import TensorDict
        >>> from rfd_torchrl import keys
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> student = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=6, width=16, depth=1)
        >>> td = TensorDict({keys.OBS_MINUS: torch.randn(2, 3), keys.PREFIX: torch.randn(2, 3, 2),
        ...                  keys.DELAY: torch.tensor([1, 3])}, batch_size=[2])
        >>> RFDProposer(student, num_samples=32)(td)[keys.PROPOSALS].shape
        torch.Size([2, 32, 6, 2])
    """
