"""Proposers: one interface for the synchronous actor and every asynchronous method.

A proposer is a :class:`~tensordict.nn.TensorDictModuleBase` that, at one handoff,
reads what is available when inference starts -- ``o-``, the committed prefix ``P``,
the delay ``d`` and (RTC) the previous plan ``Y`` -- and writes ``K`` proposed chunks
``[*B, K, H, A]`` in physical units to :data:`~rfd_torchrl.keys.PROPOSALS`
(method.md, "Execution timeline" and "Baselines"). It encodes the observation once
and integrates the ``K`` samples as one batch (shared context, paper Sec. 4.2), so
the closed-loop evaluation, the resolver and the metrics consume every method alike.
No asynchronous proposer lists :data:`~rfd_torchrl.keys.OBS_PLUS` in its ``in_keys``;
only :class:`SynchronousProposer` (the VLA queried at ``o+``, the reference) does.

Methods (all with ``N`` Euler steps, flow time from ``tau = 1`` to ``0``):

* :class:`SynchronousProposer`: ``B ~ pi_VLA(. | o+)`` (equivalent to ``d = 0``).
* :class:`NaiveAsyncProposer`: ``B ~ pi_VLA(. | o-)``, ignoring ``P``.
* :class:`TTRTCProposer`: a prefix-conditioned network; positions ``0:d`` are clamped
  to ``P`` with ``tau = 0`` before every step (and in the output, bit for bit).
* :class:`PAINTProposer`: generate, invert with the prefix written in, regenerate
  from the mixed noise (``3N`` evaluations).
* :class:`~rfd_torchrl.modules.rtc.RTCProposer` (in :mod:`rfd_torchrl.modules.rtc`):
  inference-time guidance through the network's Jacobian.

:class:`TakeProposal` writes one proposal as the executed chunk when no resolver runs
(``K = 1``).

The delay ``d`` may differ per batch element: the prefix is read through
:func:`~rfd_torchrl.flow.prefix_mask` (static shapes, ``torch.where``), never by
slicing, and padding positions ``>= d`` of ``P`` never reach the output.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass, fields, replace

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor

from .. import keys
from ..flow import align_prefix, as_delay, euler_integrate, euler_invert, prefix_mask, time_grid
from ..models.interface import FlowPolicy
from .sampler import sample_chunks

__all__ = [
    "ProposerKeys",
    "Conditioning",
    "Proposer",
    "SynchronousProposer",
    "NaiveAsyncProposer",
    "TTRTCProposer",
    "RFDProposer",
    "PAINTProposer",
    "paint_sample",
    "TakeProposal",
]


@dataclass(frozen=True)
class ProposerKeys:
    """Tensordict keys of a proposer (defaults: :mod:`rfd_torchrl.keys`).

    Attributes:
        observation: the observation passed to ``policy.encode`` (``o-``; ``o+`` for
            the synchronous actor).
        prefix: committed prefix ``P`` ``[*B, d_max, A]`` (physical, padding past ``d``).
        delay: delay ``d`` ``[*B]`` (long).
        prev_chunk: RTC's previous plan ``Y`` ``[*B, H, A]`` (physical).
        proposals: output ``[*B, K, H, A]`` (physical).

    Example:
        >>> ProposerKeys(observation="obs").prefix
        ('handoff', 'prefix')
    """

    observation: NestedKey = keys.OBS_MINUS
    prefix: NestedKey = keys.PREFIX
    delay: NestedKey = keys.DELAY
    prev_chunk: NestedKey = keys.PREV_CHUNK
    proposals: NestedKey = keys.PROPOSALS


@dataclass
class Conditioning:
    """What a proposer reads besides the observation, broadcast over the ``K`` samples.

    Attributes:
        delay: ``d`` ``[*B, K]`` (long; zeros for proposers that ignore the prefix).
        mask: committed positions ``i < d`` ``[*B, K, H]``.
        prefix: ``P`` aligned to chunk positions ``[*B, K, H, A]``, physical units
            (``None`` when the proposer does not read it).
        prefix_norm: the same in the policy's normalised space.
        prev_chunk_norm: RTC's ``Y`` ``[*B, K, H, A]``, normalised, with ``Y[0:d] = P``.

    Example:
        >>> d = torch.tensor([[2, 2]])
        >>> Conditioning(delay=d, mask=prefix_mask(d, 4)).mask[0, 0]
        tensor([ True,  True, False, False])
    """

    delay: Tensor
    mask: Tensor
    prefix: Tensor | None = None
    prefix_norm: Tensor | None = None
    prev_chunk_norm: Tensor | None = None


def _positive_int(name: str, value) -> int:
    if isinstance(value, bool) or int(value) != value or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


class Proposer(TensorDictModuleBase):
    """Base proposer: ``K`` chunks ``[*B, K, H, A]`` from one encoded observation.

    ``forward`` (1) encodes the observation once and shares the context across ``K``
    samples (:meth:`FlowPolicy.expand_context`); (2) reads the conditioning the
    subclass declares in ``reads`` (prefix and delay, previous plan), normalised with
    the policy's action statistics and broadcast over ``K``; (3) draws the starting
    noise ``[*B, K, H, A]``; (4) calls :meth:`_propose` (normalised space) and
    writes the unnormalised chunks to ``tensor_keys.proposals``. It runs without
    gradients (subclasses needing them inside sampling, RTC, override
    :meth:`_needs_grad`), also under a caller's ``torch.inference_mode``.

    Delays are validated once per call, before sampling (one host read of
    ``d.min(), d.max()``, skipped under ``torch.compile``): ``0 <= d <= d_max`` with
    ``d_max`` the prefix length (at most ``H``).

    Args:
        policy: the :class:`~rfd_torchrl.models.FlowPolicy` to sample.
        num_samples: ``K`` proposals per handoff.
        num_steps: Euler steps ``N``.
        tensor_keys: a :class:`ProposerKeys` (keys of the handoff tensordict).
        generator: optional ``torch.Generator`` for the noise (on the policy's device).

    Subclasses implement ``_propose(context, noise, cond) -> [*B, K, H, A]``.

    Example:
        >>> from tensordict import TensorDict
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> class NoiseProposer(Proposer):  # returns the starting noise itself
        ...     def _propose(self, context, noise, cond):
        ...         return noise
        >>> policy = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=6, width=16, depth=1)
        >>> td = TensorDict({keys.OBS_MINUS: torch.randn(4, 3)}, batch_size=[4])
        >>> NoiseProposer(policy, num_samples=3)(td)[keys.PROPOSALS].shape
        torch.Size([4, 3, 6, 2])
    """

    #: Inputs besides the observation: a subset of ``("prefix", "delay", "prev_chunk")``.
    reads: tuple[str, ...] = ()
    default_keys = ProposerKeys()

    def __init__(
        self,
        policy: FlowPolicy,
        *,
        num_samples: int = 1,
        num_steps: int = 10,
        tensor_keys: ProposerKeys | None = None,
        generator: torch.Generator | None = None,
    ):
        super().__init__()
        if not isinstance(policy, FlowPolicy):
            raise TypeError(f"policy must implement rfd_torchrl.models.FlowPolicy, got {type(policy).__name__}")
        time_grid(num_steps)
        if tensor_keys is not None and not isinstance(tensor_keys, ProposerKeys):
            raise TypeError(f"tensor_keys must be a ProposerKeys, got {type(tensor_keys).__name__}")
        self.policy = policy
        self.num_samples = _positive_int("num_samples (K)", num_samples)
        self.num_steps = int(num_steps)
        self.generator = generator
        self.tensor_keys = self.default_keys if tensor_keys is None else tensor_keys
        self._set_io_keys()

    def _set_io_keys(self) -> None:
        k = self.tensor_keys
        self.in_keys = [k.observation] + [getattr(k, name) for name in self.reads]
        self.out_keys = [k.proposals]

    def set_keys(self, **renames: NestedKey) -> "Proposer":
        """Renames tensordict keys (fields of :class:`ProposerKeys`); unknown names raise.

        Example:
            >>> from rfd_torchrl.models import MixerFlowPolicy
            >>> p = NaiveAsyncProposer(MixerFlowPolicy(obs_dim=1, action_dim=1, horizon=2, width=8, depth=1))
            >>> p.set_keys(observation="obs").in_keys
            ['obs']
        """
        known = {f.name for f in fields(ProposerKeys)}
        unknown = sorted(set(renames) - known)
        if unknown:
            raise ValueError(f"unknown proposer keys {unknown}; expected some of {sorted(known)}")
        self.tensor_keys = replace(self.tensor_keys, **renames)
        self._set_io_keys()
        return self

    # -- hooks ------------------------------------------------------------------------
    def _propose(self, context: TensorDictBase, noise: Tensor, cond: Conditioning) -> Tensor:
        raise NotImplementedError

    def _needs_grad(self) -> bool:
        return False

    def _max_delay(self, prefix_length: int) -> int:
        return min(prefix_length, self.policy.horizon)

    def _finalize(self, chunk: Tensor, cond: Conditioning) -> Tensor:
        return chunk

    # -- the shared pipeline ------------------------------------------------------------
    def _read_conditioning(self, tensordict: TensorDictBase, batch: torch.Size) -> Conditioning:
        policy, K, H = self.policy, self.num_samples, self.policy.horizon
        device = policy.action_loc.device
        kb = tuple(batch) + (K,)
        if "delay" not in self.reads:
            delay = torch.zeros(kb, dtype=torch.long, device=device)
            return Conditioning(delay=delay, mask=prefix_mask(delay, H))
        d = tensordict.get(self.tensor_keys.delay)
        if d.is_floating_point():
            raise TypeError(f"delay at {self.tensor_keys.delay!r} must be an integer tensor, got dtype {d.dtype}")
        d = as_delay(d, batch, device)
        prefix = tensordict.get(self.tensor_keys.prefix)
        if prefix.shape[:-2] != batch or prefix.shape[-1] != policy.action_dim:
            raise ValueError(
                f"prefix at {self.tensor_keys.prefix!r} has shape {tuple(prefix.shape)}, "
                f"expected {tuple(batch)} + (d_max, A={policy.action_dim})"
            )
        self._check_delay(d, self._max_delay(prefix.shape[-2]))
        prefix = align_prefix(prefix.to(device=device, dtype=policy.action_loc.dtype), H)
        prefix = prefix.unsqueeze(-3).expand(kb + (H, policy.action_dim))
        delay = d.unsqueeze(-1).expand(kb)
        mask = prefix_mask(delay, H)
        cond = Conditioning(delay=delay, mask=mask, prefix=prefix, prefix_norm=policy.normalize_action(prefix))
        if "prev_chunk" in self.reads:
            prev = tensordict.get(self.tensor_keys.prev_chunk)
            if tuple(prev.shape) != tuple(batch) + (H, policy.action_dim):
                raise ValueError(
                    f"previous chunk at {self.tensor_keys.prev_chunk!r} has shape {tuple(prev.shape)}, "
                    f"expected {tuple(batch) + (H, policy.action_dim)}"
                )
            prev = policy.normalize_action(prev.to(device=device, dtype=policy.action_loc.dtype))
            prev = prev.unsqueeze(-3).expand_as(prefix)
            # Y[0:d] = P by contract; write P in so that a stale Y cannot disagree with it.
            cond.prev_chunk_norm = torch.where(mask.unsqueeze(-1), cond.prefix_norm, prev)
        return cond

    def _check_delay(self, d: Tensor, upper: int) -> None:
        if torch.compiler.is_compiling() or d.numel() == 0:
            return
        lo, hi = int(d.min()), int(d.max())  # one host read per call, outside the Euler loop
        if lo < 0 or hi > upper:
            raise ValueError(
                f"{type(self).__name__}: delays must lie in [0, {upper}], got values in [{lo}, {hi}]"
            )

    def _grad_mode(self):
        if not self._needs_grad():
            return torch.no_grad()
        stack = contextlib.ExitStack()
        # Gradients are switched on inside sampling; inference-mode tensors cannot enter
        # an autograd graph, so leave inference mode (results are ordinary tensors).
        if torch.is_inference_mode_enabled():
            stack.enter_context(torch.inference_mode(False))
        stack.enter_context(torch.no_grad())
        return stack

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        policy = self.policy
        with self._grad_mode():
            context = policy.encode(tensordict.get(self.tensor_keys.observation))
            batch = context.batch_size
            cond = self._read_conditioning(tensordict, batch)
            context = policy.expand_context(context, self.num_samples)
            shape = tuple(context.batch_size) + (policy.horizon, policy.action_dim)
            loc = policy.action_loc
            noise = torch.randn(shape, generator=self.generator, device=loc.device, dtype=loc.dtype)
            chunk = self._propose(context, noise, cond)
            chunk = self._finalize(policy.unnormalize_action(chunk), cond)
        tensordict.set(self.tensor_keys.proposals, chunk)
        return tensordict


class SynchronousProposer(Proposer):
    """The synchronous reference: ``K`` chunks from ``pi_VLA(. | o+)`` (method.md, timeline).

    The robot waits for inference, so this is the only module that reads ``o+``
    (default key :data:`~rfd_torchrl.keys.OBS_PLUS`); it ignores ``P`` and ``d``
    (equivalent to ``d = 0``). Args as :class:`Proposer`.

    Example:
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
    """Naive asynchronous execution: ``B~ ~ pi_VLA(. | o-)``, ignoring ``P`` (method.md, Baselines).

    Reads only ``o-``; the lower bound among the asynchronous methods.

    Example:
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


class TTRTCProposer(Proposer):
    """TT-RTC inference: prefix-clamped sampling of a prefix-conditioned network (method.md, Baselines).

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


def paint_sample(
    policy: FlowPolicy,
    context: TensorDictBase,
    noise: Tensor,
    prefix: Tensor,
    mask: Tensor,
    *,
    num_steps: int = 10,
) -> Tensor:
    """PAINT's inversion and repainting, one cycle, ``3N`` evaluations (method.md, Baselines).

    All in normalised space, every pass conditioned on ``context`` (``o-``), uniform time:

    1. ``B1 = sample(eps)`` (``N`` steps, ``tau: 1 -> 0``);
    2. ``X = where(i < d, P, B1)``; ``eps* = invert(X)`` (``z <- z + v(z, tau) / N``,
       ``tau: 0 -> 1``);
    3. ``B2 = sample(where(i < d, eps*, eps))``.

    Returns ``B2``, and ``B1`` for rows with ``d = 0`` (where the mixed noise is ``eps``).

    Args:
        policy, context: the base policy and an encoded (expanded) context ``[*B]``.
        noise: ``eps`` ``[*B, H, A]``. prefix: ``P`` aligned ``[*B, H, A]`` (normalised).
        mask: committed positions ``[*B, H]``. num_steps: ``N``.

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> from rfd_torchrl.flow import prefix_mask
        >>> policy = MixerFlowPolicy(obs_dim=1, action_dim=2, horizon=4, width=16, depth=1)
        >>> ctx, eps = policy.encode(torch.zeros(2, 1)), torch.randn(2, 4, 2)
        >>> out = paint_sample(policy, ctx, eps, torch.zeros(2, 4, 2), prefix_mask(torch.tensor([0, 2]), 4))
        >>> torch.equal(out[0], sample_chunks(policy, ctx, noise=eps)[0])
        True
    """
    def velocity(z: Tensor, tau: Tensor) -> Tensor:
        return policy.velocity(z, tau, context)

    m = mask.unsqueeze(-1)
    first = euler_integrate(velocity, noise, num_steps)
    inverted = euler_invert(velocity, torch.where(m, prefix, first), num_steps)
    second = euler_integrate(velocity, torch.where(m, inverted, noise), num_steps)
    has_prefix = mask.any(-1)[..., None, None]
    return torch.where(has_prefix, second, first)


class PAINTProposer(Proposer):
    """PAINT (inversion and repainting of the frozen VLA) as a proposer; see :func:`paint_sample`.

    ``3N`` velocity evaluations per proposal whatever ``d`` (static shapes); rows
    with ``d = 0`` return the first pass.

    Example:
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
        return paint_sample(self.policy, context, noise, cond.prefix_norm, cond.mask, num_steps=self.num_steps)


class TakeProposal(TensorDictModuleBase):
    """Writes proposal ``index`` ``[*B, H, A]`` of ``[*B, K, H, A]`` as the chunk to execute.

    ``K = 1`` execution without a resolver: ``chunk = proposals[..., index, :, :]``.
    Chain it after a proposer (e.g. in a ``TensorDictSequential``).

    Example:
        >>> from tensordict import TensorDict
        >>> from rfd_torchrl import keys
        >>> td = TensorDict({keys.PROPOSALS: torch.randn(3, 2, 5, 4)}, batch_size=[3])
        >>> TakeProposal()(td)[keys.ACTION_CHUNK].shape
        torch.Size([3, 5, 4])
    """

    def __init__(
        self,
        index: int = 0,
        *,
        proposals_key: NestedKey = keys.PROPOSALS,
        chunk_key: NestedKey = keys.ACTION_CHUNK,
    ):
        super().__init__()
        if isinstance(index, bool) or int(index) != index or index < 0:
            raise ValueError(f"index must be a non-negative integer, got {index!r}")
        self.index = int(index)
        self.in_keys = [proposals_key]
        self.out_keys = [chunk_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        proposals = tensordict.get(self.in_keys[0])
        if proposals.dim() < 3 or proposals.shape[-3] <= self.index:
            raise ValueError(
                f"proposals at {self.in_keys[0]!r} have shape {tuple(proposals.shape)}; "
                f"cannot take proposal {self.index} along the K axis (-3)"
            )
        tensordict.set(self.out_keys[0], proposals[..., self.index, :, :])
        return tensordict
