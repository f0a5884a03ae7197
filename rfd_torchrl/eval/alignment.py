"""Distribution alignment (paper Sec. 5.1, Fig. 3 and 4): support precision / recall per state.

For every handoff state ``(o-, P, o+)`` at delay ``d``: ``K`` = 128 continuations from
each asynchronous method at ``(o-, P)``, and two independent banks of 128 VLA chunks at
``o+`` (support and query). Executed segments are ``B~[d:d+s]`` for proposals and
``B[0:s]`` for the VLA, compared in the VLA's normalised action space
(:func:`~rfd_torchrl.metrics.support_precision_recall`).

States come from demonstrations (:func:`demonstration_states`, with RTC's previous
plan taken as the demonstrated chunk, which starts with ``P``) or from closed-loop VLA
rollouts through the delay transform (:func:`rollout_states`, collected by the same
:class:`~rfd_torchrl.eval.closed_loop.DelayedRollout` as the closed-loop evaluation).

Every random draw comes from a ``torch.Generator`` seeded with the ``seed`` argument
(the rollout's VLA noise, the two VLA banks, the choice of states), never from the
global torch generator, so the results depend on the arguments only.
"""
from __future__ import annotations

import contextlib
from typing import Callable, Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor
from torchrl.envs import EnvBase
from tqdm.auto import tqdm

from rfd_torchrl import keys
from rfd_torchrl.data.demos import Demonstrations
from rfd_torchrl.data.replay import make_training_buffer
from rfd_torchrl.delays import DelayDistribution
from rfd_torchrl.flow import behind_prefix
from rfd_torchrl.metrics import SUPPORT_METRICS, executed_segments, support_precision_recall
from rfd_torchrl.models.interface import FlowPolicy
from rfd_torchrl.modules.proposers import Proposer, SynchronousProposer
from rfd_torchrl.eval.closed_loop import DelayedRollout
from rfd_torchrl.eval.stats import mean_confidence_interval
from rfd_torchrl.utils.checks import check_int
from rfd_torchrl.utils.distributed import World, gather_objects, world

__all__ = ["HANDOFF_KEYS", "demonstration_states", "VLAPlanActor", "rollout_states", "support_alignment", "summarize_support"]

#: The entries of a handoff state used by proposers and the VLA reference.
HANDOFF_KEYS = (keys.OBS_MINUS, keys.OBS_PLUS, keys.PREFIX, keys.DELAY, keys.PREV_CHUNK, keys.PREV_VALID)


#: The VLA's two banks at ``o+`` among the samplers of :func:`support_alignment`.
VLA_SUPPORT, VLA_QUERY = "vla/support", "vla/query"


def _generator(seed: int, device: torch.device) -> torch.Generator:
    return torch.Generator(device=device).manual_seed(int(seed))


def demonstration_states(demos: Demonstrations, *, delay: int, horizon: int, num_states: int, seed: int = 0
                         ) -> TensorDict:
    """``num_states`` handoff tuples at delay ``d`` drawn uniformly from the demonstrations.

    The tuples are one batch of :func:`~rfd_torchrl.data.replay.make_training_buffer`
    with the fixed delay ``d`` (sampler seeded with ``seed``: ``(e, t)`` uniform over the
    valid pairs). RTC's previous plan ``Y`` (:data:`keys.PREV_CHUNK`) is the demonstrated
    chunk ``B_D = a_{t-d : t-d+H}`` (:data:`keys.DEMO_CHUNK`), whose first ``d`` actions
    are ``P``: the plan the demonstrator was executing; it is valid
    (:data:`keys.PREV_VALID`) where it is not padding (:data:`keys.DEMO_IS_PAD`).
    ``horizon`` is the chunk length ``H`` (``> d``).

    Example:
        >>> demos = Demonstrations.from_episodes([TensorDict({"observation": torch.randn(30, 3),
        ...     "action": torch.randn(30, 2)}, [30])])
        >>> td = demonstration_states(demos, delay=2, horizon=8, num_states=5)
        >>> td[keys.PREV_CHUNK].shape, td[keys.DELAY].tolist()
        (torch.Size([5, 8, 2]), [2, 2, 2, 2, 2])
        >>> bool((td[keys.PREV_VALID] == ~td[keys.DEMO_IS_PAD]).all())
        True
    """
    buffer = make_training_buffer(demos, horizon=horizon, delays=DelayDistribution.fixed(delay),
                                  batch_size=num_states, seed=seed)
    td = buffer.sample()
    td.set(keys.PREV_CHUNK, td.get(keys.DEMO_CHUNK).clone())
    td.set(keys.PREV_VALID, ~td.get(keys.DEMO_IS_PAD))
    return td


class VLAPlanActor(TensorDictModuleBase):
    """Executes the VLA's own plan from ``o+`` through a delay transform at delay ``d``.

    Writes ``[P; B_VLA(o+)[0:H-d]]`` (:func:`~rfd_torchrl.flow.behind_prefix`) so that
    the executed continuation ``B~[d:d+s]`` is the VLA's synchronous segment
    ``B_VLA[0:s]``: VLA rollouts whose handoff tuples ``(o-, P, o+)`` are recorded by the
    transform (used for rollout-state alignment).

    Args:
        vla: the base policy.

    Keyword Args:
        num_steps: Euler steps ``N``.
        generator: the ``torch.Generator`` of the VLA's noise (on the VLA's device).

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> vla = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=6, width=8, depth=1)
        >>> td = TensorDict({keys.OBS_PLUS: torch.randn(4, 3), keys.PREFIX: torch.ones(4, 2, 2),
        ...                  keys.DELAY: torch.tensor([0, 1, 2, 2])}, [4])
        >>> chunk = VLAPlanActor(vla)(td)[keys.ACTION_CHUNK]
        >>> chunk.shape, chunk[3, :2].tolist()
        (torch.Size([4, 6, 2]), [[1.0, 1.0], [1.0, 1.0]])
    """

    def __init__(self, vla: FlowPolicy, *, num_steps: int = 10, generator: torch.Generator | None = None):
        super().__init__()
        self.sync = SynchronousProposer(vla, num_samples=1, num_steps=num_steps, generator=generator)
        self.in_keys = [*self.sync.in_keys, keys.PREFIX, keys.DELAY]
        self.out_keys = [keys.ACTION_CHUNK]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        chunk = self.sync(tensordict.copy()).get(keys.PROPOSALS)[..., 0, :, :]
        shifted, _ = behind_prefix(chunk, tensordict.get(keys.PREFIX), tensordict.get(keys.DELAY))
        tensordict.set(keys.ACTION_CHUNK, shifted)
        return tensordict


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
    num_steps: int = 10,
) -> TensorDict:
    """Handoff states at delay ``d`` visited by VLA rollouts (:class:`VLAPlanActor`).

    Runs ``num_envs`` envs through :class:`~rfd_torchrl.eval.closed_loop.DelayedRollout`
    (TorchRL's ``Collector``, finished envs reset automatically; env, delay transform and
    the VLA's noise seeded with ``seed``) and keeps every ``(o-, P, o+, d, Y)`` of an env
    whose episode goes on after the macro-step (the env's ``done_keys``), until at least
    ``num_states`` are collected (or ``max_handoffs`` macro-steps ran). Returns
    ``num_states`` of them, chosen at random with ``seed``: a tensordict
    ``[num_states]`` with :data:`HANDOFF_KEYS`. ``num_steps``: the VLA's Euler steps ``N``;
    ``horizon``: the chunk length ``H``; ``s``: the actions executed per chunk.

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> from rfd_torchrl.tasks.embedded.env import EmbeddedEnv, EmbeddedEnvConfig
        >>> vla = MixerFlowPolicy(obs_dim=7, action_dim=2, horizon=6, width=8, depth=1)
        >>> make_env = lambda n: EmbeddedEnv(EmbeddedEnvConfig(max_steps=12), n)
        >>> states = rollout_states(make_env, vla, delay=2, s=3, horizon=6, num_states=5, num_envs=4)
        >>> states.batch_size, states[keys.DELAY].tolist()
        (torch.Size([5]), [2, 2, 2, 2, 2])
    """
    num_states = check_int("num_states", num_states, 1)
    rollout = DelayedRollout(env_factory, num_envs=num_envs, delay=delay, s=s, H=horizon, seed=seed)
    actor = VLAPlanActor(vla, num_steps=num_steps, generator=_generator(seed, vla.action_loc.device))
    collected: list[TensorDict] = []
    total = 0
    with contextlib.closing(rollout), torch.no_grad():
        for nxt in rollout.steps(actor, max_macro_steps=max_handoffs):
            keep = ~rollout.done(nxt)
            if bool(keep.any()):
                collected.append(nxt.select(*HANDOFF_KEYS)[keep].clone())
                total += int(keep.sum())
            if total >= num_states:
                break
    if total == 0:
        raise RuntimeError(f"no live handoff state was collected from {max_handoffs} macro-steps of the rollouts")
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
    num_steps: int = 10,
    distributed: bool = False,
) -> dict[str, TensorDict]:
    """Per-state support precision / recall of each proposer against the VLA at ``o+`` (paper Sec. 5.1).

    ``proposers`` map names to :class:`Proposer` modules built with ``num_samples`` =
    the number of proposals per state (the paper: 128); give each its own seeded
    ``generator`` for reproducible results. The VLA's support and query banks
    (``num_vla_samples`` chunks each at ``o+``, ``num_steps`` Euler steps) draw from
    generators seeded with ``seed`` and ``seed + 1``. Returns, per name, a tensordict ``[num_states]`` with
    ``precision``, ``recall``, ``self_coverage``, ``relative_precision``,
    ``relative_recall`` (:func:`~rfd_torchrl.metrics.support_precision_recall`). With
    ``keep_samples = n`` the first ``n`` states' normalised segments are also returned
    under ``"_samples"`` (for the PCA figure).

    ``distributed``: every rank of the ``torch.distributed`` process group calls this with
    the same arguments; the samplers (the two VLA banks, then each proposer) are shared out,
    sampler ``i`` on rank ``i mod world_size``, and every rank returns the whole result. Each
    sampler draws from its own generator over the same blocks of ``block`` states wherever it
    runs, so the result is one process's. There ``"_ran_on"`` maps each sampler to the rank that ran it.

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> from rfd_torchrl.modules.proposers import NaiveAsyncProposer
        >>> vla = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=8, width=8, depth=1)
        >>> states = TensorDict({keys.OBS_MINUS: torch.randn(3, 3), keys.OBS_PLUS: torch.randn(3, 3),
        ...                      keys.DELAY: torch.full((3,), 2)}, [3])
        >>> out = support_alignment({"naive": NaiveAsyncProposer(vla, num_samples=16)}, vla, states, s=3,
        ...                         num_vla_samples=16, progress=False)
        >>> out["naive"]["precision"].shape
        torch.Size([3])
    """

    n = len(states)
    device = vla.action_loc.device
    support = SynchronousProposer(vla, num_samples=num_vla_samples, num_steps=num_steps, generator=_generator(seed, device))
    query = SynchronousProposer(vla, num_samples=num_vla_samples, num_steps=num_steps,
                                generator=_generator(seed + 1, device))
    # Every sampler draws from its own generator, block after block: its segments do not depend on which
    # other samplers run, or where. So each rank runs its share of the samplers (sampler i on rank i mod W).
    samplers = {VLA_SUPPORT: support, VLA_QUERY: query, **{name: p for name, p in proposers.items()}}
    where = world() if distributed else World()
    mine = [name for i, name in enumerate(samplers) if i % where.size == where.rank]
    blocks = range(0, n, block)
    segments: dict[str, Tensor] = {}
    bar = tqdm(total=len(mine) * len(blocks), desc="alignment", disable=not progress or not where.main,
               mininterval=1.0)
    with torch.no_grad():
        for name in mine:
            parts = []
            for lo in blocks:
                td = states[lo : lo + block]
                chunks = samplers[name](td.copy()).get(keys.PROPOSALS)
                delay = 0 if name in (VLA_SUPPORT, VLA_QUERY) else td.get(keys.DELAY)  # the VLA plans at o+
                parts.append(executed_segments(chunks, delay, s, vla))
                bar.update(1)
            segments[name] = torch.cat(parts)
    bar.close()
    ran_on = dict.fromkeys(mine, where.rank)
    if where.distributed:  # every rank gets every sampler's segments (on the CPU through the process group)
        for rank, part in enumerate(gather_objects({k: v.cpu() for k, v in segments.items()})):
            segments.update({k: v.to(device) for k, v in part.items() if k not in mine})
            ran_on.update(dict.fromkeys(part, rank))
    results: dict[str, list[TensorDict]] = {name: [] for name in proposers}
    with torch.no_grad():
        for lo in blocks:
            window = slice(lo, lo + block)
            for name in proposers:
                results[name].append(support_precision_recall(segments[name][window], segments[VLA_SUPPORT][window],
                                                              segments[VLA_QUERY][window], k=k))
    out = {name: torch.cat(parts) for name, parts in results.items()}
    if where.distributed:
        out["_ran_on"] = {name: ran_on[name] for name in samplers}
    if keep_samples:
        out["_samples"] = {("vla" if name == VLA_SUPPORT else name): segments[name][:keep_samples]
                           for name in (*proposers, VLA_SUPPORT)}
    return out


def summarize_support(metrics: Mapping[str, Tensor], *, level: float = 0.95) -> TensorDict:
    """Mean and confidence interval across states of every quantity of :func:`support_precision_recall`.

    Each entry is :func:`rfd_torchrl.eval.stats.mean_confidence_interval` of the per-state
    values (``mean ± z std / sqrt(N)``, computed on their device): the numbers the
    alignment stage records and the report's alignment tables show.

    Returns:
        A :class:`TensorDict` ``{name: {mean, half_width, low, high}}`` over
        :data:`~rfd_torchrl.metrics.SUPPORT_METRICS` (entries missing from ``metrics`` raise).

    Example:
        >>> from rfd_torchrl.metrics import support_precision_recall
        >>> g = torch.Generator().manual_seed(0)
        >>> sup, query = torch.randn(2, 8, 64, 3, 2, generator=g)
        >>> summary = summarize_support(support_precision_recall(query, sup, query))
        >>> summary["recall", "mean"], summary["relative_precision", "mean"]
        (tensor(1.), tensor(1.))
    """
    missing = [name for name in SUPPORT_METRICS if name not in metrics.keys()]
    if missing:
        raise KeyError(f"metrics lack the entries {missing}; expected {list(SUPPORT_METRICS)}")
    return TensorDict(
        {name: mean_confidence_interval(metrics[name], level=level) for name in SUPPORT_METRICS}, batch_size=[]
    )
