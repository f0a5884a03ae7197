"""The two references that ignore the prefix: the synchronous VLA and naive asynchronous execution.

Both sample the base VLA with :func:`~rfd_torchrl.modules.sampler.sample_chunks`; they
differ only in the observation they read (docs/method.md, "Execution timeline" and
"Baselines"): ``o+`` for the synchronous reference (the robot waits, equivalent to
``d = 0``), ``o-`` for naive asynchronous execution (the lower bound).
"""
from __future__ import annotations

from rfd_torchrl import keys
from rfd_torchrl.modules.sampler import sample_chunks
from rfd_torchrl.modules.proposers.base import Proposer, ProposerKeys

__all__ = ["SynchronousProposer", "NaiveAsyncProposer"]


class SynchronousProposer(Proposer):
    """The synchronous reference: ``K`` chunks from ``pi_VLA(. | o+)`` (docs/method.md, timeline).

    The robot waits for inference, so this is the only module that reads ``o+``
    (default key :data:`~rfd_torchrl.keys.OBS_PLUS`); it ignores ``P`` and ``d``
    (equivalent to ``d = 0``). Args as :class:`Proposer`.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from rfd_torchrl import keys
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> policy = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=6, width=16, depth=1)
        >>> td = TensorDict({keys.OBS_PLUS: torch.randn(4, 3)}, batch_size=[4])
        >>> SynchronousProposer(policy, num_samples=5)(td)[keys.PROPOSALS].shape
        torch.Size([4, 5, 6, 2])
    """

    default_keys = ProposerKeys(observation=keys.OBS_PLUS)

    def _propose(self, context, noise, cond):
        return sample_chunks(self.policy, context, num_steps=self.num_steps, noise=noise)


class NaiveAsyncProposer(Proposer):
    """Naive asynchronous execution: ``B~ ~ pi_VLA(. | o-)``, ignoring ``P`` (docs/method.md, Baselines).

    Reads only ``o-``; the lower bound among the asynchronous methods.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from rfd_torchrl import keys
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> policy = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=6, width=16, depth=1)
        >>> td = TensorDict({keys.OBS_MINUS: torch.randn(4, 3)}, batch_size=[4])
        >>> NaiveAsyncProposer(policy, num_samples=2)(td)[keys.PROPOSALS].shape
        torch.Size([4, 2, 6, 2])
    """

    def _propose(self, context, noise, cond):
        return sample_chunks(self.policy, context, num_steps=self.num_steps, noise=noise)
