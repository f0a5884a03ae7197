"""Teacher-sample supervision (TSS, paper Sec. 4.1 and Appendix B).

TT-RTC's objective with the demonstrated continuation replaced by a teacher chunk
``B_V ~ pi_VLA(. | o+)``: the training example is ``(o-, P, [P; B_V[0:H-d]])``.
It has the same population minimiser as RFD,

    L_TSS(w) = L_RFD(w) + E[ MSE(eps - B_V, v_VLA(z, tau | o+)) ]   (on positions 0:H-d),

but supervises with sampled velocities ``eps - B_V`` instead of the teacher's
conditional mean velocity. With the same fixed noise, time and teacher chunk as
:class:`~rfd_torchrl.objectives.RFDLoss` it sees exactly the same student input.
"""
from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from rfd_torchrl import keys
from rfd_torchrl.flow import behind_prefix, shift_right
from rfd_torchrl.objectives.common import HANDOFF_BATCH_HINT, normalized_chunk, require_entries
from rfd_torchrl.objectives.ttrtc import TTRTCLoss

__all__ = ["TeacherSampleLoss"]


class TeacherSampleLoss(TTRTCLoss):
    """TT-RTC's loss on ``[P; B_V[0:H-d]]``: positions ``d:H`` regress ``eps - B_V`` shifted by ``d``.

    Reads ``o-``, ``prefix``, ``delay``, ``teacher_chunk`` (``B_V`` from a bank at
    ``o+``) and, when present, fixed ``flow_noise`` ``[*B, H, A]`` (aligned with the
    teacher chunk, as in RFD: it is shifted by ``d`` together with ``B_V``),
    ``flow_time`` and the student-position padding :data:`~rfd_torchrl.keys.TEACHER_IS_PAD`.
    A handoff batch's demonstrated chunk (:data:`~rfd_torchrl.keys.DEMO_CHUNK`) is not
    read. Returns ``loss_tss`` and ``delay_mean``. A batch without ``o-``, ``P`` or ``B_V``
    (e.g. a base batch, or a handoff batch built without a bank) raises a ``KeyError``
    naming the missing entries. Constructor arguments: :class:`~rfd_torchrl.objectives.TTRTCLoss`'s
    (``generator``: the noise and flow-time draws; default the global torch RNG).

    Example:
        >>> import torch
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> student = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=6, width=16, depth=1)
        >>> td = TensorDict({keys.OBS_MINUS: torch.randn(4, 3), keys.PREFIX: torch.randn(4, 2, 2),
        ...                  keys.DELAY: torch.tensor([0, 1, 2, 2]), keys.TEACHER_CHUNK: torch.randn(4, 6, 2)}, [4])
        >>> loss = TeacherSampleLoss(student)
        >>> loss(td)["loss_tss"].shape, loss.out_keys
        (torch.Size([]), ['loss_tss', 'delay_mean'])
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by the loss.

        Attributes:
            observation: ``o-``. delay: ``d`` ``[*B]``. prefix: ``P`` ``[*B, D, A]``.
            teacher_chunk: ``B_V`` ``[*B, H, A]``.
            action_is_pad: padding of the student's positions (default
                :data:`~rfd_torchrl.keys.TEACHER_IS_PAD`, normally absent).
            noise, flow_time: fixed draws (optional).
        """

        observation: NestedKey = keys.OBS_MINUS
        delay: NestedKey = keys.DELAY
        prefix: NestedKey = keys.PREFIX
        teacher_chunk: NestedKey = keys.TEACHER_CHUNK
        action_is_pad: NestedKey = keys.TEACHER_IS_PAD
        noise: NestedKey = keys.FLOW_NOISE
        flow_time: NestedKey = keys.FLOW_TIME

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_tss", "delay_mean"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        require_entries(tensordict, self, ("observation", "prefix", "teacher_chunk"), HANDOFF_BATCH_HINT)
        teacher = normalized_chunk(self.policy, tensordict.get(k.teacher_chunk), k.teacher_chunk)
        d = self._delay(tensordict, teacher.shape[:-2], teacher.device)
        chunk, _ = behind_prefix(teacher, self.policy.normalize_action(tensordict.get(k.prefix)), d)
        noise = tensordict.get(k.noise, None)
        return self.prefix_conditioned_loss(tensordict, chunk, d, None if noise is None else shift_right(noise, d))
