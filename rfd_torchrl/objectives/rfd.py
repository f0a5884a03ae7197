"""Recursive Flow-Field Distillation (paper Sec. 4.1, Proposition 2).

For a handoff example ``(o-, P, o+)`` with delay ``d``, a teacher chunk
``B_V ~ pi_VLA(. | o+)``, noise ``eps`` and a flow time ``tau``:

    z      = tau eps + (1 - tau) B_V                       (all H positions)
    z_bar  = [P; z[0:H-d]],  times [0]*d + [tau]*(H-d)     (the student's input)
    T      = v_VLA(z, tau | o+)[0:H-d]                     (frozen teacher, no gradient)
    L_RFD  = MSE(v_student(z_bar | o-)[d:H], T)

Population optimum: ``pi_RFD*(. | o-, P) = E_{O+ | o-, P}[pi_VLA(. | O+)]``.
The student and the teacher may be any :class:`~rfd_torchrl.models.FlowPolicy`
(for example a SmolVLA adapter); they must share horizon, action size and action
normalisation, since the student regresses the teacher's velocities.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor

from rfd_torchrl import keys
from rfd_torchrl.flow import TimeSampler, behind_prefix, interpolate, make_time_sampler, per_position_time, shift_right
from rfd_torchrl.models.interface import FlowPolicy
from rfd_torchrl.modules.sampler import sample_chunks
from rfd_torchrl.objectives.common import HANDOFF_BATCH_HINT, FlowLoss, masked_mean, normalized_chunk, require_entries

__all__ = ["RFDLoss", "freeze", "check_compatible"]


def freeze(policy: FlowPolicy) -> FlowPolicy:
    """Freezes a teacher in place: no gradients, eval mode. Returns it.

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> t = freeze(MixerFlowPolicy(obs_dim=1, action_dim=1, horizon=2, width=8, depth=1))
        >>> any(p.requires_grad for p in t.parameters()), t.training
        (False, False)
    """
    policy.requires_grad_(False)
    return policy.eval()


def check_compatible(student: FlowPolicy, teacher: FlowPolicy) -> None:
    """Raises unless student and teacher share ``H``, ``A`` and action normalisation.

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> a = MixerFlowPolicy(obs_dim=1, action_dim=1, horizon=2, width=8, depth=1)
        >>> check_compatible(a, a)
    """
    for name, obj in (("student", student), ("teacher", teacher)):
        if not isinstance(obj, FlowPolicy):
            raise TypeError(f"{name} must implement rfd_torchrl.models.FlowPolicy, got {type(obj).__name__}")
    if (student.horizon, student.action_dim) != (teacher.horizon, teacher.action_dim):
        raise ValueError(
            f"student (H={student.horizon}, A={student.action_dim}) and teacher "
            f"(H={teacher.horizon}, A={teacher.action_dim}) must share horizon and action size"
        )
    if not (
        torch.equal(student.action_loc.cpu(), teacher.action_loc.cpu())
        and torch.equal(student.action_scale.cpu(), teacher.action_scale.cpu())
    ):
        raise ValueError(
            "student and teacher must share action normalisation (velocities live in the normalised space): "
            f"student loc={student.action_loc.tolist()} scale={student.action_scale.tolist()}, "
            f"teacher loc={teacher.action_loc.tolist()} scale={teacher.action_scale.tolist()}"
        )


class RFDLoss(FlowLoss):
    """The RFD objective: a prefix-conditioned student regresses the frozen VLA's field at ``o+``.

    Input tensordict (keys renamable with :meth:`set_keys`):

    * ``observation`` (``o-``, read by the student; the key field TT-RTC and TSS call
      ``observation`` too, formerly ``obs_minus``: ``set_keys(obs_minus=...)`` raises a
      ``ValueError`` naming ``observation``), ``obs_plus`` (``o+``, read by the teacher);
    * ``prefix`` ``[*B, D, A]`` and ``delay`` ``[*B]`` — delays are drawn per example
      by the data sampler (``o-`` depends on ``d``), from any
      :class:`~rfd_torchrl.delays.DelayDistribution` on ``{0..d_max}``;
    * ``teacher_chunk`` ``[*B, H, A]``: ``B_V`` drawn from a teacher bank at ``o+``. If
      absent, it is sampled online from the teacher (``teacher_num_steps`` Euler steps);
    * optional ``action_is_pad`` ``[*B, H]`` on the student's positions, ``noise`` and
      ``flow_time`` (fixed draws, as in :class:`FlowMatchingLoss`).

    The teacher is frozen at construction (no gradients, eval mode, kept in eval mode by
    :meth:`train`) and runs under ``no_grad``. The trained network is ``.policy`` (as in
    every loss of the library; state-dict entries ``policy.*``, and a state dict saved
    with the former ``student.*`` names still loads), the teacher ``.teacher``. Noise, flow
    times and online teacher chunks are drawn from ``generator`` (``None``, the default:
    the global torch RNG). Returns ``loss_rfd`` (mean over all supervised positions
    ``d:H`` of the batch, as the other losses of the library). A batch without ``o-``,
    ``o+``, ``P`` or ``d`` (e.g. a base batch) raises a ``KeyError`` naming the missing
    entries and the handoff buffer to use.

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> teacher = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=6, width=16, depth=1)
        >>> student = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=6, width=16, depth=1)
        >>> loss_fn = RFDLoss(student, teacher)
        >>> td = TensorDict({keys.OBS_MINUS: torch.randn(4, 3), keys.OBS_PLUS: torch.randn(4, 3),
        ...                  keys.PREFIX: torch.randn(4, 2, 2), keys.DELAY: torch.tensor([0, 1, 2, 2]),
        ...                  keys.TEACHER_CHUNK: torch.randn(4, 6, 2)}, batch_size=[4])
        >>> out = loss_fn(td)
        >>> out["loss_rfd"].requires_grad, sorted(out.keys())
        (True, ['loss_rfd', 'teacher_target_norm'])
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys read by the loss.

        Attributes:
            observation: ``o-``, read by the student.
            obs_plus: ``o+``, read by the teacher.
            prefix: committed prefix ``P`` ``[*B, D, A]`` (physical units).
            delay: delay per example ``[*B]``.
            teacher_chunk: ``B_V`` ``[*B, H, A]`` (physical units; optional).
            action_is_pad: padding of the student's positions ``[*B, H]`` (optional;
                default :data:`~rfd_torchrl.keys.TEACHER_IS_PAD`). A handoff batch's
                :data:`~rfd_torchrl.keys.DEMO_IS_PAD` describes the demonstrated chunk,
                which RFD does not use, and is not applied.
            noise: fixed flow noise (optional). flow_time: fixed flow time (optional).
        """

        observation: NestedKey = keys.OBS_MINUS
        obs_plus: NestedKey = keys.OBS_PLUS
        prefix: NestedKey = keys.PREFIX
        delay: NestedKey = keys.DELAY
        teacher_chunk: NestedKey = keys.TEACHER_CHUNK
        action_is_pad: NestedKey = keys.TEACHER_IS_PAD
        noise: NestedKey = keys.FLOW_NOISE
        flow_time: NestedKey = keys.FLOW_TIME

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = ["loss_rfd", "teacher_target_norm"]
    renamed_keys = {"obs_minus": "observation"}

    def __init__(
        self,
        student: FlowPolicy,
        teacher: FlowPolicy,
        *,
        time_sampler: str | TimeSampler = "beta",
        teacher_num_steps: int = 10,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        check_compatible(student, teacher)
        if student is teacher:
            raise ValueError("student and teacher must be distinct modules (copy the VLA to initialise a student)")
        self.policy = student
        self.teacher = freeze(teacher)
        self.time_sampler = make_time_sampler(time_sampler)
        self.teacher_num_steps = int(teacher_num_steps)
        self.generator = self._check_generator(generator)
        self._register_load_state_dict_pre_hook(_renamed_student_entries)

    def train(self, mode: bool = True):
        super().train(mode)
        self.teacher.eval()
        return self

    def teacher_target(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor, Tensor]:
        """Returns ``(z, tau, T)``: the noised teacher chunk, its time, and ``v_VLA(z, tau | o+)``.

        All ``H`` positions, normalised units, without gradient.
        """
        teacher = self.teacher
        with torch.no_grad():
            context = teacher.encode(tensordict.get(self.tensor_keys.obs_plus))
            chunk = tensordict.get(self.tensor_keys.teacher_chunk, None)
            if chunk is None:
                chunk_n = sample_chunks(teacher, context, num_steps=self.teacher_num_steps, generator=self.generator)
            else:
                chunk_n = normalized_chunk(teacher, chunk, self.tensor_keys.teacher_chunk)
            noise, tau = self.draw_noise_and_time(tensordict, chunk_n)
            z = interpolate(chunk_n, noise, tau)
            T = teacher.velocity(z, tau.unsqueeze(-1).expand(z.shape[:-1]), context)
        return z, tau, T

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        k = self.tensor_keys
        require_entries(tensordict, self, ("observation", "obs_plus", "prefix", "delay"), HANDOFF_BATCH_HINT)
        student = self.policy
        z, tau, T = self.teacher_target(tensordict)
        d = tensordict.get(k.delay)
        prefix = student.normalize_action(tensordict.get(k.prefix))
        z_bar, mask = behind_prefix(z, prefix, d)
        v = student.velocity(z_bar, per_position_time(tau, mask), student.encode(tensordict.get(k.observation)))
        target = shift_right(T, d)
        error = (v - target).pow(2).mean(-1)
        valid = ~mask
        pad = tensordict.get(k.action_is_pad, None)
        if pad is not None:
            valid = valid & ~pad
        loss = masked_mean(error, valid)
        return TensorDict(
            {"loss_rfd": loss, "teacher_target_norm": masked_mean(target.pow(2).mean(-1), valid).detach()},
            batch_size=[],
        )


def _renamed_student_entries(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):
    """Loads a state dict saved when :class:`RFDLoss` named its trained network ``student``: ``student.*`` -> ``policy.*``."""
    old = prefix + "student."
    for key in [k for k in state_dict if k.startswith(old)]:
        state_dict[prefix + "policy." + key[len(old):]] = state_dict.pop(key)
