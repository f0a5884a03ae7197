"""The proposer interface: what every method reads at a handoff, and the shared sampling pipeline.

A proposer is a :class:`~tensordict.nn.TensorDictModuleBase` that, at one handoff,
reads what is available when inference starts -- ``o-``, the committed prefix ``P``,
the delay ``d`` and (RTC) the previous plan ``Y`` with its validity -- and writes ``K``
proposed chunks ``[*B, K, H, A]`` in physical units to
:data:`~rfd_torchrl.keys.PROPOSALS` (docs/method.md, "Execution timeline" and "Baselines").
It encodes the observation once and integrates the ``K`` samples as one batch (shared
context, paper Sec. 4.2), so the closed-loop evaluation, the resolver and the metrics
consume every method alike. No asynchronous proposer lists
:data:`~rfd_torchrl.keys.OBS_PLUS` in its ``in_keys``; only the synchronous reference
does.

The delay ``d`` may differ per batch element: the prefix is read through
:func:`~rfd_torchrl.flow.prefix_mask` (static shapes, ``torch.where``), never by
slicing, and padding positions ``>= d`` of ``P`` never reach the output.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor

from rfd_torchrl import keys
from rfd_torchrl.flow import align_prefix, as_delay, prefix_mask, time_grid
from rfd_torchrl.models.interface import FlowPolicy
from rfd_torchrl.modules.keyed import KeyedModule
from rfd_torchrl.utils.checks import check_int

__all__ = ["ProposerKeys", "Conditioning", "Proposer", "positive_int"]


@dataclass(frozen=True)
class ProposerKeys:
    """Tensordict keys of a proposer (defaults: :mod:`rfd_torchrl.keys`).

    Attributes:
        observation: the observation passed to ``policy.encode`` (``o-``; ``o+`` for
            the synchronous actor).
        prefix: committed prefix ``P`` ``[*B, d_max, A]`` (physical, padding past ``d``).
        delay: delay ``d`` ``[*B]`` (long).
        prev_chunk: RTC's previous plan ``Y`` ``[*B, H, A]`` (physical).
        prev_valid: where ``Y`` is a real previous plan ``[*B, H]`` (bool; ``False`` at
            an episode's first handoff and past the previous chunk's end).
        proposals: output ``[*B, K, H, A]`` (physical).

    Example:
        >>> ProposerKeys(observation="obs").prefix
        ('handoff', 'prefix')
    """

    observation: NestedKey = keys.OBS_MINUS
    prefix: NestedKey = keys.PREFIX
    delay: NestedKey = keys.DELAY
    prev_chunk: NestedKey = keys.PREV_CHUNK
    prev_valid: NestedKey = keys.PREV_VALID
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
        prev_valid: where ``Y`` may guide ``[*B, K, H]``: the transform's validity mask,
            or'ed with ``i < d`` (``Y[0:d] = P`` is always real).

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
    prev_valid: Tensor | None = None


def positive_int(name: str, value) -> int:
    """``value`` as an int, or a ``ValueError`` quoting it when it is not a positive integer.

    Example:
        >>> positive_int("K", 4)
        4
    """
    check_int(name, value, 1)
    return int(value)


class Proposer(KeyedModule):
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

    #: Inputs besides the observation: a subset of ``("prefix", "delay", "prev_chunk", "prev_valid")``.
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
        self.policy = policy
        self.num_samples = positive_int("num_samples (K)", num_samples)
        self.num_steps = int(num_steps)
        self.generator = generator
        self._init_keys(tensor_keys)

    def _set_io_keys(self) -> None:
        k = self.tensor_keys
        self.in_keys = [k.observation] + [getattr(k, name) for name in self.reads]
        self.out_keys = [k.proposals]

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
        if prefix.ndim >= 2 and prefix.shape[-1] != policy.action_dim:
            raise ValueError(
                f"action-width mismatch: the policy's actions have A={policy.action_dim} entries, the env's "
                f"(the prefix at {self.tensor_keys.prefix!r}, shape {tuple(prefix.shape)}) have "
                f"A={prefix.shape[-1]}; build the policy with action_dim={prefix.shape[-1]} or use an env whose "
                f"actions have {policy.action_dim} entries"
            )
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
        if "prev_valid" in self.reads:
            valid = tensordict.get(self.tensor_keys.prev_valid)
            if tuple(valid.shape) != tuple(batch) + (H,) or valid.dtype != torch.bool:
                raise ValueError(
                    f"previous-plan validity at {self.tensor_keys.prev_valid!r} must be a bool tensor of shape "
                    f"{tuple(batch) + (H,)}, got {valid.dtype} {tuple(valid.shape)}"
                )
            cond.prev_valid = valid.to(device).unsqueeze(-2).expand(kb + (H,)) | mask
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
