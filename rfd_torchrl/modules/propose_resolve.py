"""Propose–Resolve (paper Sec. 4.2): prepare ``K`` continuations ahead, pick one at handoff.

At ``t - d`` a proposer writes ``K`` chunks from ``(o-, P)`` (one encode, batched over
``K``). At ``t`` the resolver reads ``o+`` once, predicts one Gaussian for the
executed segment, and every ``U^k = B~^k[d:d+s]`` is scored by its diagonal-Gaussian
log density; the best is executed:

    k* = argmax_k  log N(U^k; mu(o+), diag sigma(o+)^2)

``K = 1`` bypasses the resolver. Non-finite proposals are never selected, and if every
proposal of an example is non-finite the actor raises instead of sending NaN to a
robot.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor

from rfd_torchrl import keys
from rfd_torchrl.flow import segment_at
from rfd_torchrl.modules.keyed import KeyedModule
from rfd_torchrl.modules.resolver import Resolver, gaussian_log_density
from rfd_torchrl.utils.checks import check_int

__all__ = ["ActorKeys", "ProposeResolveActor", "TakeProposal", "select_proposals"]


@dataclass(frozen=True)
class ActorKeys:
    """Tensordict keys of the executing actors (defaults: :mod:`rfd_torchrl.keys`).

    Attributes:
        proposals: the proposer's ``K`` chunks ``[*B, K, H, A]``.
        delay: ``d`` ``[*B]``, where the executed segment ``B~[d:d+s]`` starts.
        chunk: output, the chunk to execute ``[*B, H, A]``.
        scores: output, each proposal's score ``[*B, K]``.
        index: output, the executed proposal ``[*B]``.

    Example:
        >>> ActorKeys().chunk
        ('vla_action', 'chunk')
    """

    proposals: NestedKey = keys.PROPOSALS
    delay: NestedKey = keys.DELAY
    chunk: NestedKey = keys.ACTION_CHUNK
    scores: NestedKey = keys.RESOLVER_SCORES
    index: NestedKey = keys.RESOLVER_INDEX


def select_proposals(proposals: Tensor, scores: Tensor) -> tuple[Tensor, Tensor]:
    """Picks, per example, the highest-scoring finite proposal.

    Args:
        proposals: ``[*B, K, H, A]``.
        scores: ``[*B, K]``; proposals with any non-finite entry (or a non-finite
            score) are excluded.

    Returns ``(chunk [*B, H, A], index [*B])``. Raises ``RuntimeError`` naming the
    examples whose proposals are all non-finite (one host sync per call).

    Example:
        >>> p = torch.stack([torch.full((2, 1), float("nan")), torch.ones(2, 1), torch.zeros(2, 1)]).unsqueeze(0)
        >>> chunk, idx = select_proposals(p, torch.tensor([[9.0, 1.0, 0.5]]))
        >>> int(idx), chunk[0, :, 0].tolist()
        (1, [1.0, 1.0])
    """
    finite = torch.isfinite(proposals).flatten(-2).all(-1) & torch.isfinite(scores)
    ok = finite.any(-1)
    if not bool(ok.all()):
        bad = torch.nonzero(~ok).tolist()
        raise RuntimeError(
            f"all {proposals.shape[-3]} proposals are non-finite for batch entries {bad}; refusing to execute them"
        )
    masked = torch.where(finite, scores, torch.full_like(scores, -torch.inf))
    index = masked.argmax(-1)
    gather = index.reshape(*index.shape, 1, 1, 1).expand(*index.shape, 1, *proposals.shape[-2:])
    return torch.gather(proposals, -3, gather).squeeze(-3), index


class ProposeResolveActor(KeyedModule):
    """Composes any proposer with a :class:`Resolver` into an executing actor.

    The proposer writes ``("proposals", "chunks")`` ``[*B, K, H, A]`` from what it may
    see (``o-``, ``P``, ``d``, previous plan); the actor then computes the resolver's
    Gaussian at ``o+`` once, scores the ``K`` executed segments jointly and writes the
    chosen chunk to ``("vla_action", "chunk")``, with ``("resolver", "scores")`` and
    ``("resolver", "index")``. With ``K = 1`` (or ``resolver=None``) the single
    proposal is executed unscored (still checked to be finite).

    Args:
        proposer: a module writing ``proposals_key``.
        resolver: the trained resolver (``None`` executes proposal 0; ``K`` must be 1).
        s: the number of actions executed from position ``d``.
        tensor_keys: an :class:`ActorKeys` (or rename later with ``set_keys``).

    Example:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> vla = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=8, width=16, depth=1)
        >>> resolver = Resolver(vla, s=4, hidden=(16,))
        >>> fake = TensorDictModule(lambda o: torch.randn(*o.shape[:-1], 6, 8, 2),
        ...                         in_keys=[("handoff", "obs_minus")], out_keys=[("proposals", "chunks")])
        >>> actor = ProposeResolveActor(fake, resolver, s=4)
        >>> td = TensorDict({("handoff", "obs_minus"): torch.randn(3, 3), ("handoff", "obs_plus"): torch.randn(3, 3),
        ...                  ("handoff", "delay"): torch.tensor([0, 2, 4])}, batch_size=[3])
        >>> actor(td)["vla_action", "chunk"].shape, td["resolver", "index"].shape
        (torch.Size([3, 8, 2]), torch.Size([3]))
    """

    def __init__(
        self,
        proposer: TensorDictModuleBase,
        resolver: Resolver | None,
        *,
        s: int,
        tensor_keys: ActorKeys | None = None,
    ):
        super().__init__()
        s = check_int("execution horizon s", s, 1)
        if resolver is not None and resolver.s != s:
            raise ValueError(f"resolver predicts segments of {resolver.s} actions, but s={s}")
        self.proposer = proposer
        self.resolver = resolver
        self.s = int(s)
        self._init_keys(tensor_keys)

    default_keys = ActorKeys()

    def _set_io_keys(self) -> None:
        k = self.tensor_keys
        resolver_in = [] if self.resolver is None else list(self.resolver.in_keys)
        self.in_keys = list(dict.fromkeys([*self.proposer.in_keys, k.delay, *resolver_in]))
        self.out_keys = [k.chunk, k.scores, k.index, k.proposals]

    def resolve(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Scores ``tensordict``'s proposals with the resolver at ``o+`` and writes the choice."""
        k = self.tensor_keys
        proposals = tensordict.get(k.proposals)
        K = proposals.shape[-3]
        if K == 1 or self.resolver is None:
            if K != 1:
                raise ValueError(f"{K} proposals but no resolver to choose among them")
            scores = torch.zeros(proposals.shape[:-2], dtype=proposals.dtype, device=proposals.device)
        else:
            with torch.no_grad():
                self.resolver(tensordict)
                loc = tensordict.get(self.resolver.out_keys[0])
                log_scale = tensordict.get(self.resolver.out_keys[1])
                d = tensordict.get(k.delay)
                segments = self.resolver.normalize(segment_at(proposals, d, self.s))
                scores = gaussian_log_density(torch.nan_to_num(segments, nan=0.0, posinf=0.0, neginf=0.0), loc, log_scale)
                finite = torch.isfinite(proposals).flatten(-2).all(-1)
                scores = scores.masked_fill(~finite, -torch.inf)
        chunk, index = select_proposals(proposals, scores)
        tensordict.set(k.chunk, chunk)
        tensordict.set(k.scores, scores)
        tensordict.set(k.index, index)
        return tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.proposer(tensordict)
        return self.resolve(tensordict)


class TakeProposal(KeyedModule):
    """Writes proposal ``index`` ``[*B, H, A]`` of ``[*B, K, H, A]`` as the chunk to execute.

    ``K = 1`` execution without a resolver: ``chunk = proposals[..., index, :, :]``.
    Chain it after a proposer (e.g. in a ``TensorDictSequential``). Keys: the
    ``proposals`` and ``chunk`` fields of :class:`ActorKeys`.

    Example:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({keys.PROPOSALS: torch.randn(3, 2, 5, 4)}, batch_size=[3])
        >>> TakeProposal(1)(td)[keys.ACTION_CHUNK].shape
        torch.Size([3, 5, 4])
    """

    default_keys = ActorKeys()

    def __init__(self, index: int = 0, *, tensor_keys: ActorKeys | None = None):
        super().__init__()
        check_int("index", index, 0)
        self.index = int(index)
        self._init_keys(tensor_keys)

    def _set_io_keys(self) -> None:
        self.in_keys, self.out_keys = [self.tensor_keys.proposals], [self.tensor_keys.chunk]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        proposals = tensordict.get(self.tensor_keys.proposals)
        if proposals.dim() < 3 or proposals.shape[-3] <= self.index:
            raise ValueError(
                f"proposals at {self.tensor_keys.proposals!r} have shape {tuple(proposals.shape)}; "
                f"cannot take proposal {self.index} along the K axis (-3)"
            )
        tensordict.set(self.tensor_keys.chunk, proposals[..., self.index, :, :])
        return tensordict
