"""Conditional flow matching for the base chunk policy (the "VLA").

For a demonstrated chunk ``B`` at observation ``o``, noise ``eps`` and a flow time
``tau``, the loss regresses the policy's velocity at ``z = tau eps + (1 - tau) B``
onto ``eps - B`` (docs/method.md, conventions; SmolVLA's objective):

    L = E[ || v(z, tau | o) - (eps - B) ||^2 ]   (mean over valid positions and actions)

Positions flagged in ``action_is_pad`` (a chunk running past its episode's end) are
excluded from the mean. The chunk must start at the observation's time: the loss
refuses handoff tuples, whose demonstrated chunk starts at ``t - d``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from rfd_torchrl import keys
from rfd_torchrl.flow import TimeSampler, interpolate, make_time_sampler, velocity_target
from rfd_torchrl.models.interface import FlowPolicy
from rfd_torchrl.objectives.common import (FlowLoss, draw_noise_and_time, find_handoff_entry, masked_mean,
                                           normalized_chunk, require_entries)

#: Where the base loss's batches come from (quoted by its missing-entry error).
BASE_BATCH_HINT = ("build base batches (o_t, a_{t:t+H}) with rfd_torchrl.data.make_training_buffer(demos, horizon=H, "
                   "batch_size=B) (no delays), or rename the loss's keys with set_keys")

__all__ = ["FlowMatchingLoss", "masked_mean", "draw_noise_and_time"]


class FlowMatchingLoss(FlowLoss):
    """Flow-matching loss of a :class:`~rfd_torchrl.models.FlowPolicy` on demonstrated chunks.

    Reads the observation ``o_t``, the chunk ``B = a_{t:t+H}`` ``[*B, H, A]`` that starts
    at the observation's own time, in physical units (normalised with the policy's
    action statistics) and, when present, ``action_is_pad`` ``[*B, H]``. Fixed
    ``flow_noise`` ``[*B, H, A]`` and ``flow_time`` ``[*B]`` entries are used when the
    input holds them (reproducible evaluation, tests); otherwise they are drawn from
    ``generator`` (``None``, the default: the global torch RNG), the times from
    ``time_sampler`` (SmolVLA's ``Beta(1.5, 1) * 0.999 + 0.001`` by default, or ``"uniform"``).
    Base-policy batches come from :func:`~rfd_torchrl.data.make_training_buffer` without
    delays; a batch without the observation or the chunk raises a ``KeyError`` naming them.

    A handoff batch (any entry under :data:`~rfd_torchrl.keys.HANDOFF` that is not one
    of this loss's own keys, e.g. :data:`~rfd_torchrl.keys.DELAY`) is refused with a
    ``ValueError``: its demonstrated chunk starts at ``t - d``, so pairing it with any
    observation but ``o-`` trains on misaligned pairs; prefix-conditioned students use
    :class:`~rfd_torchrl.objectives.TTRTCLoss`, :class:`~rfd_torchrl.objectives.TeacherSampleLoss`
    or :class:`~rfd_torchrl.objectives.RFDLoss`.

    Returns a tensordict with no batch dimension holding ``loss_flow``.

    Keys (rename with :meth:`set_keys`): ``observation``, ``action_chunk``,
    ``action_is_pad``, ``noise``, ``flow_time``.

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> policy = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=4, width=16, depth=1)
        >>> loss_fn = FlowMatchingLoss(policy)
        >>> td = TensorDict({"observation": torch.randn(8, 3),
        ...                  ("vla_action", "chunk"): torch.randn(8, 4, 2)}, batch_size=[8])
        >>> loss_fn(td)["loss_flow"].shape, loss_fn.out_keys
        (torch.Size([]), ['loss_flow'])
        >>> loss_fn.set_keys(observation="state")
        >>> loss_fn.tensor_keys.observation
        'state'
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by the loss.

        Attributes:
            observation: observation passed to ``policy.encode``.
            action_chunk: demonstrated chunk ``[*B, H, A]`` (physical units).
            action_is_pad: padding mask ``[*B, H]`` (optional in the input).
            noise: fixed flow noise (optional in the input).
            flow_time: fixed flow time per chunk (optional in the input).
        """

        observation: NestedKey = keys.OBSERVATION
        action_chunk: NestedKey = keys.ACTION_CHUNK
        action_is_pad: NestedKey = keys.ACTION_IS_PAD
        noise: NestedKey = keys.FLOW_NOISE
        flow_time: NestedKey = keys.FLOW_TIME

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_flow"]

    def __init__(self, policy: FlowPolicy, *, time_sampler: str | TimeSampler = "beta",
                 generator: torch.Generator | None = None):
        super().__init__()
        if not isinstance(policy, FlowPolicy):
            raise TypeError(f"policy must implement rfd_torchrl.models.FlowPolicy, got {type(policy).__name__}")
        self.policy = policy
        self.time_sampler = make_time_sampler(time_sampler)
        self.generator = self._check_generator(generator)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        found = find_handoff_entry(tensordict, keys.HANDOFF, self.in_keys)
        if found is not None:
            raise ValueError(
                f"FlowMatchingLoss got a handoff batch (entry {found!r}): a handoff tuple's demonstrated chunk "
                f"{keys.DEMO_CHUNK!r} starts at t - d (o-'s time), so base flow matching on it would train on "
                "misaligned pairs. Use TTRTCLoss (or TeacherSampleLoss / RFDLoss) for handoff batches, and "
                "rfd_torchrl.data.make_training_buffer(demos, horizon=H, batch_size=B) (no delays) for base-policy "
                "batches (o_t, a_{t:t+H})."
            )
        require_entries(tensordict, self, ("observation", "action_chunk"), BASE_BATCH_HINT)
        policy = self.policy
        chunk = normalized_chunk(policy, tensordict.get(self.tensor_keys.action_chunk), self.tensor_keys.action_chunk)
        noise, tau = self.draw_noise_and_time(tensordict, chunk)
        z = interpolate(chunk, noise, tau)
        tau_per_position = tau.unsqueeze(-1).expand(chunk.shape[:-1])
        context = policy.encode(tensordict.get(self.tensor_keys.observation))
        v = policy.velocity(z, tau_per_position, context)
        error = (v - velocity_target(chunk, noise)).pow(2).mean(-1)
        pad = tensordict.get(self.tensor_keys.action_is_pad, None)
        loss = masked_mean(error, None if pad is None else ~pad)
        return TensorDict({"loss_flow": loss}, batch_size=[])
