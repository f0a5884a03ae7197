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

from .. import keys
from ..flow import behind_prefix, shift_right
from .ttrtc import TTRTCLoss

__all__ = ["TeacherSampleLoss"]


class TeacherSampleLoss(TTRTCLoss):
    """TT-RTC's loss on ``[P; B_V[0:H-d]]``: positions ``d:H`` regress ``eps - B_V`` shifted by ``d``.

    Reads ``o-``, ``prefix``, ``delay``, ``teacher_chunk`` (``B_V`` from a bank at
    ``o+``) and, when present, fixed ``flow_noise`` ``[*B, H, A]`` (aligned with the
    teacher chunk, as in RFD: it is shifted by ``d`` together with ``B_V``) and
    ``flow_time``. Returns ``loss_tss``.

    Example:
        >>> import torch
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> student = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=6, width=16, depth=1)
        >>> td = TensorDict({keys.OBS_MINUS: torch.randn(4, 3), keys.PREFIX: torch.randn(4, 2, 2),
        ...                  keys.DELAY: torch.tensor([0, 1, 2, 2]), keys.TEACHER_CHUNK: torch.randn(4, 6, 2)}, [4])
        >>> TeacherSampleLoss(student)(td)["loss_tss"].shape
        torch.Size([])
    """

    @dataclass
    class _AcceptedKeys(TTRTCLoss._AcceptedKeys):
        """Tensordict keys read by the loss.

        Attributes:
            observation: ``o-``. delay: ``d`` ``[*B]``. prefix: ``P`` ``[*B, D, A]``.
            teacher_chunk: ``B_V`` ``[*B, H, A]``.
            action_chunk: where the assembled chunk ``[P; B_V[0:H-d]]`` is written internally.
            action_is_pad: padding of the student's positions (default: the teacher's, absent).
            noise, flow_time: fixed draws (optional).
        """

        prefix: NestedKey = keys.PREFIX
        teacher_chunk: NestedKey = keys.TEACHER_CHUNK
        action_is_pad: NestedKey = keys.TEACHER_IS_PAD

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        return [k.observation, k.delay, k.prefix, k.teacher_chunk, k.action_is_pad, k.noise, k.flow_time]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        d = tensordict.get(k.delay)
        chunk, _ = behind_prefix(tensordict.get(k.teacher_chunk), tensordict.get(k.prefix), d)
        inner = tensordict.copy()
        inner.set(k.action_chunk, chunk)
        noise = tensordict.get(k.noise, None)
        if noise is not None:
            inner.set(k.noise, shift_right(noise, d))
        out = super().forward(inner)
        return TensorDict({"loss_tss": out["loss_ttrtc"], "delay_mean": out["delay_mean"]}, batch_size=[])
