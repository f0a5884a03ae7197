"""Distribution alignment (paper Sec. 5.1, Fig. 3 and 4): support precision / recall per state.

For every handoff state ``(o-, P, o+)`` at delay ``d``: ``K`` = 128 continuations from
each asynchronous method at ``(o-, P)``, and two independent banks of 128 VLA chunks at
``o+`` (support and query). Executed segments are ``B~[d:d+s]`` for proposals and
``B[0:s]`` for the VLA, compared in the VLA's normalised action space
(:func:`~rfd_torchrl.metrics.support_precision_recall`).

States come from demonstrations (:func:`demonstration_states`, with RTC's previous
plan taken as the demonstrated chunk, which starts with ``P``) or from closed-loop VLA
rollouts through the delay transform (:func:`rollout_states`).
"""
from __future__ import annotations

from typing import Callable, Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase, TransformedEnv
from tqdm.auto import tqdm

from .. import keys
from ..data.demos import Demonstrations
from ..data.handoff import HandoffSampler
from ..delays import DelayDistribution
from ..envs.delay import DelayTransform
from ..flow import behind_prefix
from ..metrics import executed_segments, support_precision_recall
from ..models.interface import FlowPolicy
from ..modules.proposers import Proposer, SynchronousProposer

__all__ = ["demonstration_states", "rollout_states", "support_alignment", "HANDOFF_KEYS", "VLAPlanActor"]

#: The entries of a handoff state used by proposers and the VLA reference.
HANDOFF_KEYS = (keys.OBS_MINUS, keys.OBS_PLUS, keys.PREFIX, keys.DELAY, keys.PREV_CHUNK)


def demonstration_states(demos: Demonstrations, *, delay: int, horizon: int, num_states: int, seed: int = 0) -> TensorDict:
    """``num_states`` handoff tuples at delay ``d`` drawn uniformly from the demonstrations.

    ``PREV_CHUNK`` (RTC's previous plan) is the demonstrated chunk from ``t - d``, whose
    first ``d`` actions are ``P``: the plan the demonstrator was executing.

    Example:
        >>> demos = Demonstrations.from_episodes([TensorDict({"observation": torch.randn(30, 3),
        ...     "action": torch.randn(30, 2)}, [30])])
        >>> td = demonstration_states(demos, delay=2, horizon=8, num_states=5)
        >>> td[keys.PREV_CHUNK].shape, td[keys.DELAY].tolist()
        (torch.Size([5, 8, 2]), [2, 2, 2, 2, 2])
    """
    sampler = HandoffSampler(demos, horizon=horizon, delays=DelayDistribution.fixed(delay), batch_size=num_states, seed=seed)
    td = sampler.sample()
    td.set(keys.PREV_CHUNK, td.get(keys.ACTION_CHUNK).clone())
    return td


class VLAPlanActor(torch.nn.Module):
    """Executes the VLA's own plan from ``o+`` through a delay transform at delay ``d``.

    Writes ``[P; B_VLA(o+)[0:H-d]]`` so that the executed continuation ``B~[d:d+s]`` is
    the VLA's synchronous segment ``B_VLA[0:s]``: VLA rollouts whose handoff tuples
    ``(o-, P, o+)`` are recorded by the transform (used for rollout-state alignment).
    """

    def __init__(self, vla: FlowPolicy, *, num_steps: int = 10):
        super().__init__()
        self.sync = SynchronousProposer(vla, num_samples=1, num_steps=num_steps)

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        chunk = self.sync(td.copy()).get(keys.PROPOSALS)[..., 0, :, :]
        shifted, _ = behind_prefix(chunk, td.get(keys.PREFIX), td.get(keys.DELAY))
        td.set(keys.ACTION_CHUNK, shifted)
        return td


def rollout_states(
    env_factory: Callable[[int], EnvBase],
    vla: FlowPolicy,
    *,
    delay: int,
    s: int,
    horizon: int,
    num_states: int,
    num_envs: int = 64,
    seed: int = 0,
    max_handoffs: int = 200,
) -> TensorDict:
    """Handoff states at delay ``d`` visited by VLA rollouts (:class:`VLAPlanActor`).

    Runs ``num_envs`` envs (auto-reset) and keeps every ``(o-, P, o+, d, Y)`` of a live
    env after its first handoff, until ``num_states`` are collected (or ``max_handoffs``
    macro-steps). Returns a tensordict ``[num_states]`` with :data:`HANDOFF_KEYS`.
    """
    base = env_factory(num_envs)
    base.set_seed(seed)
    env = TransformedEnv(base, DelayTransform(delay, s=s, H=horizon, seed=seed))
    actor = VLAPlanActor(vla)
    collected: list[TensorDict] = []
    total = 0
    td = env.reset()
    with torch.no_grad():
        for _ in range(max_handoffs):
            td = actor(td)
            td = env.step(td)
            nxt = td.get("next")
            done = nxt.get("done").reshape(num_envs)
            keep = ~done
            if bool(keep.any()):
                collected.append(nxt.select(*HANDOFF_KEYS)[keep].clone())
                total += int(keep.sum())
            if total >= num_states:
                break
            td = env.step_mdp(td)
            if bool(done.any()):
                td = env.reset(td.set("_reset", done.reshape(num_envs, 1)))
    if total == 0:
        raise RuntimeError("no live handoff state was collected from the rollouts")
    states = torch.cat(collected)
    pick = torch.randperm(len(states), generator=torch.Generator().manual_seed(seed))[:num_states]
    return states[pick]


def support_alignment(
    proposers: Mapping[str, Proposer],
    vla: FlowPolicy,
    states: TensorDictBase,
    *,
    s: int,
    num_vla_samples: int = 128,
    k: int = 5,
    block: int = 16,
    seed: int = 0,
    progress: bool = True,
    keep_samples: int = 0,
) -> dict[str, TensorDict]:
    """Per-state support precision / recall of each proposer against the VLA at ``o+``.

    ``proposers`` map names to :class:`Proposer` modules built with ``num_samples`` =
    the number of proposals per state (the paper: 128). Returns, per name, a tensordict
    ``[num_states]`` with ``precision``, ``recall``, ``self_coverage``,
    ``relative_precision``, ``relative_recall``. With ``keep_samples = n`` the first
    ``n`` states' normalised segments are also returned under ``"_samples"`` (for the
    PCA figure).
    """
    n = len(states)
    torch.manual_seed(seed)
    support = SynchronousProposer(vla, num_samples=num_vla_samples)
    query = SynchronousProposer(vla, num_samples=num_vla_samples)
    results: dict[str, list[TensorDict]] = {name: [] for name in proposers}
    samples: dict[str, list[torch.Tensor]] = {name: [] for name in [*proposers, "vla"]}
    bar = tqdm(range(0, n, block), desc="alignment", disable=not progress, mininterval=1.0)
    with torch.no_grad():
        for lo in bar:
            td = states[lo : lo + block]
            delay = td.get(keys.DELAY)
            vla_support = executed_segments(support(td.copy()).get(keys.PROPOSALS), 0, s, vla)
            vla_query = executed_segments(query(td.copy()).get(keys.PROPOSALS), 0, s, vla)
            if lo < keep_samples:
                samples["vla"].append(vla_support[: keep_samples - lo])
            for name, proposer in proposers.items():
                chunks = proposer(td.copy()).get(keys.PROPOSALS)
                segs = executed_segments(chunks, delay, s, vla)
                results[name].append(support_precision_recall(segs, vla_support, vla_query, k=k))
                if lo < keep_samples:
                    samples[name].append(segs[: keep_samples - lo])
    out = {name: torch.cat(parts) for name, parts in results.items()}
    if keep_samples:
        out["_samples"] = {name: torch.cat(parts) for name, parts in samples.items() if parts}
    return out
