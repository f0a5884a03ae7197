"""PAINT (inversion and repainting of the frozen VLA) as a proposer; the sampler is :func:`~rfd_torchrl.flow.paint_sample`."""
from __future__ import annotations

from rfd_torchrl.flow import paint_sample
from rfd_torchrl.modules.proposers.base import Proposer

__all__ = ["PAINTProposer"]


class PAINTProposer(Proposer):
    """PAINT (inversion and repainting of the frozen VLA) as a proposer; see :func:`paint_sample`.

    ``3N`` velocity evaluations per proposal whatever ``d`` (static shapes); rows
    with ``d = 0`` return the first pass.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from rfd_torchrl import keys
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> policy = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=6, width=16, depth=1)
        >>> td = TensorDict({keys.OBS_MINUS: torch.randn(2, 3), keys.PREFIX: torch.randn(2, 3, 2),
        ...                  keys.DELAY: torch.tensor([0, 3])}, batch_size=[2])
        >>> PAINTProposer(policy, num_samples=4)(td)[keys.PROPOSALS].shape
        torch.Size([2, 4, 6, 2])
    """

    reads = ("prefix", "delay")

    def _propose(self, context, noise, cond):
        policy = self.policy

        def velocity(z, tau):
            return policy.velocity(z, tau, context)

        return paint_sample(velocity, noise, cond.prefix_norm, cond.mask, num_steps=self.num_steps)
