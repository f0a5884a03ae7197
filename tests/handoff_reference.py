"""Reference implementations of handoff and base-policy batches: the library's former direct routes.

The library has one implementation of handoff batches,
:func:`rfd_torchrl.data.make_training_buffer` (a TorchRL replay buffer whose
:class:`~rfd_torchrl.data.HandoffIndexSampler` draws windows of storage indices and whose
:class:`~rfd_torchrl.data.DemoWindowStorage` turns them into batches). The routes here
are the ones it replaced, kept as independent references it is checked against
(``tests/test_replay.py``: same batches, seed for seed) and timed against
(``benchmarks/bench_replay.py``, ``benchmarks/bench_handoff.py``):

* :class:`HandoffSampler`: direct gathers from the stored tensors (two observation rows
  and ``H + 1`` action rows per example), with indexed access (:meth:`HandoffSampler.gather`,
  :meth:`HandoffSampler.all_handoffs`);
* :class:`BaseBatchSampler`: base-policy batches from a ``d = 0`` :class:`HandoffSampler`;
* :func:`make_handoff_buffer`: a replay buffer over a plain
  :class:`~torchrl.data.TensorStorage` whose :class:`HandoffWindowTransform` assembles
  the tuple from the gathered window (every entry at every column);
* :func:`reference_window`: the sampler's window in its original (13-op) form.

The batch layout and sampling law are those of :mod:`rfd_torchrl.data.handoff`.
"""
from __future__ import annotations

from typing import Iterator

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.data import ReplayBuffer, TensorStorage
from torchrl.envs.transforms import Transform

from rfd_torchrl import keys
from rfd_torchrl.data.demos import Demonstrations
from rfd_torchrl.data.handoff import HandoffIndexSampler
from rfd_torchrl.delays import DelayDistribution
from rfd_torchrl.utils.checks import check_chunk_geometry, check_int

__all__ = ["reference_window", "HandoffWindowTransform", "make_handoff_buffer", "HandoffSampler", "BaseBatchSampler"]

EPISODE, STEP = keys.EPISODE, keys.STEP


def _prefix_from_window(actions: Tensor, d: Tensor, d_max: int) -> Tensor:
    """``P[i] = window[1 + min(i, d - 1)]``, ``i < d_max`` (column 0 at d = 0), from actions ``[B, >= H + 1, A]``."""
    columns = 1 + torch.minimum(torch.arange(d_max, device=d.device), (d - 1)[:, None])
    return torch.gather(actions, 1, columns[..., None].expand(-1, -1, actions.shape[-1]))


def reference_window(sampler: HandoffIndexSampler, e: Tensor, t: Tensor, d: Tensor) -> Tensor:
    """The storage-index window ``[B, H + 2]`` of each handoff, computed as the library first did (13 ops).

    Example:
        >>> sampler = HandoffIndexSampler(torch.tensor([0, 3]), torch.tensor([3, 4]), horizon=3,
        ...                               delays=DelayDistribution.fixed(1), seed=0)
        >>> reference_window(sampler, torch.tensor([1]), torch.tensor([2]), torch.tensor([1])).tolist()
        [[3, 4, 5, 6, 5]]
    """
    start = sampler.starts[e]
    last = start + sampler.lengths[e] - 1
    begin = start + t - d
    before = torch.maximum(begin - 1, start)
    chunk = torch.minimum(begin[:, None] + torch.arange(sampler.horizon), last[:, None])
    return torch.cat([before[:, None], chunk, (start + t)[:, None]], 1)


class HandoffWindowTransform(Transform):
    """Assembles handoff tuples from gathered windows ``[B, H + 2]`` (:class:`HandoffIndexSampler`'s layout).

    Everything is read from the window's own entries: ``d = step[H+1] - step[1]``,
    ``o- = obs[1]``, ``o+ = obs[H+1]``, ``B_D = action[1:H+1]``, ``P[i] =
    action[1 + min(i, d - 1)]`` and ``DEMO_IS_PAD[i] = step[1+i] != step[1] + i`` (the
    index was clamped at the episode's last step). Returns a tensordict ``[B]`` with the
    entries of :class:`HandoffSampler`.

    Why not TorchRL's :class:`~torchrl.envs.transforms.ActionChunkTransform`: it builds a
    chunk for *every* step of a contiguous window (``[B, T, H, A]`` from ``[B, T, A]``)
    and needs a window of ``T >= H`` steps of every entry, while a handoff batch needs one
    chunk per example at a random start; the window above holds exactly those ``H``
    clamped indices, with the same convention (repeat the last in-episode action, flag
    it in the padding mask); ``benchmarks/bench_handoff.py`` times chunking gathered
    windows with it, and ``tests/test_handoff_data.py`` checks that the library's chunks
    agree with it.

    Keyword Args:
        horizon: ``H``. d_max: width of :data:`~rfd_torchrl.keys.PREFIX`.
        obs_key, action_key: the stored observation and action entries.

    Example:
        >>> window = TensorDict({"observation": torch.arange(5.0)[None, :, None] + 10,
        ...                      "action": torch.tensor([[0.0, 1.0, 2.0, 2.0, 3.0]])[..., None],
        ...                      "step": torch.tensor([[0, 1, 2, 2, 3]]),
        ...                      "episode": torch.zeros(1, 5, dtype=torch.long)}, [1, 5])
        >>> td = HandoffWindowTransform(horizon=3, d_max=2)(window)
        >>> td["handoff", "delay"].tolist(), td["handoff", "demo_is_pad"].tolist()
        ([2], [[False, False, True]])
        >>> td["handoff", "prefix"][0, :, 0].tolist(), td["handoff", "obs_plus"].tolist()
        ([1.0, 2.0], [[14.0]])
    """

    def __init__(self, *, horizon: int, d_max: int, obs_key: NestedKey = keys.OBSERVATION,
                 action_key: NestedKey = keys.ACTION):
        super().__init__(in_keys=[obs_key, action_key, EPISODE, STEP],
                         out_keys=[keys.OBS_MINUS, keys.OBS_PLUS, keys.PREFIX, keys.DELAY, keys.DEMO_CHUNK,
                                   keys.DEMO_IS_PAD, EPISODE, STEP])
        self.horizon = check_int("horizon", horizon, 1)
        self.d_max = check_int("d_max", d_max, 0)
        self.obs_key, self.action_key = obs_key, action_key

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        H = self.horizon
        if tensordict.batch_dims != 2 or tensordict.shape[1] != H + 2:
            raise ValueError(f"expected a window of batch [B, H + 2 = {H + 2}], got {tuple(tensordict.shape)}")
        step = tensordict.get(STEP)
        d = step[:, H + 1] - step[:, 1]
        actions = tensordict.get(self.action_key)
        prefix = _prefix_from_window(actions, d, self.d_max)
        obs = tensordict.get(self.obs_key)
        return TensorDict(
            {
                keys.OBS_MINUS: obs[:, 1],
                keys.OBS_PLUS: obs[:, H + 1],
                keys.PREFIX: prefix,
                keys.DELAY: d,
                keys.DEMO_CHUNK: actions[:, 1 : H + 1],
                keys.DEMO_IS_PAD: step[:, 1 : H + 1] != step[:, 1:2] + torch.arange(H, device=step.device),
                EPISODE: tensordict.get(EPISODE)[:, 1],
                STEP: step[:, H + 1],
            },
            batch_size=tensordict.shape[:1],
            device=tensordict.device,
        )


def make_handoff_buffer(demos: Demonstrations, *, horizon: int, delays: DelayDistribution, batch_size: int,
                        seed: int | None = None, generator: torch.Generator | None = None,
                        obs_key: NestedKey | None = None, weights: Tensor | None = None) -> ReplayBuffer:
    """A TorchRL :class:`~torchrl.data.ReplayBuffer` over the demonstrations' storage that samples handoff tuples.

    Its storage is a view of the stored steps (the observation, action, episode and
    step entries; no copy: memmap pages are read on demand), its sampler a
    :class:`HandoffIndexSampler` and its transform a :class:`HandoffWindowTransform`.
    With the same seed (and ``weights``, the per-step weights of ``o+`` of
    :class:`HandoffIndexSampler`) it returns the same batches as :class:`HandoffSampler`.
    :func:`~rfd_torchrl.data.replay.make_training_buffer` is the faster route (a storage
    that gathers only the rows a batch reads) and adds base-policy batches and teacher chunks.

    Example:
        >>> acts = torch.arange(5.0)[:, None]
        >>> demos = Demonstrations.from_episodes([TensorDict({"observation": 10 + acts, "action": acts}, [5])])
        >>> rb = make_handoff_buffer(demos, horizon=4, delays=DelayDistribution.fixed(2), batch_size=3, seed=0)
        >>> td = rb.sample()
        >>> td["handoff", "delay"].tolist(), bool((td["handoff", "obs_plus"][:, 0] - 10 == td["step"]).all())
        ([2, 2, 2], True)
    """
    obs_key = demos.obs_keys[0] if obs_key is None else obs_key
    view = demos.data.select(obs_key, demos.action_key, EPISODE, STEP)
    sampler = HandoffIndexSampler(demos.starts, demos.lengths, horizon=horizon, delays=delays, seed=seed,
                                  generator=generator, weights=weights)
    transform = HandoffWindowTransform(horizon=horizon, d_max=sampler.d_max, obs_key=obs_key,
                                       action_key=demos.action_key)
    return ReplayBuffer(storage=TensorStorage(view), sampler=sampler, transform=transform,
                        batch_size=check_int("batch_size", batch_size, 1))


class HandoffSampler:
    """Draws batches of handoff tuples from a :class:`~rfd_torchrl.data.demos.Demonstrations` set.

    The sampling law is :class:`HandoffIndexSampler`'s (``d ~ delays``, then ``(e, t)``
    uniform over the ``N_d`` valid pairs). Every batch is a
    :class:`~tensordict.TensorDict` of batch ``[batch_size]`` with the entries of a handoff batch of
    :func:`~rfd_torchrl.data.make_training_buffer` (the table in
    :class:`~rfd_torchrl.data.replay.DemoWindowStorage`'s docstring), ``"episode"`` and ``"step"`` included.

    ``*obs`` is the shape of the stored observation (a sub-tensordict works too). The
    sampler gathers only these entries from the stored tensors (two observation rows and
    ``H + 1`` action rows per example; memmap pages are read on demand). It was the
    library's default route until :func:`~rfd_torchrl.data.make_training_buffer`
    (measurements: ``python benchmarks/bench_handoff.py``).

    Args:
        demos: the demonstration set.

    Keyword Args:
        horizon: chunk length ``H`` (``> d_max``).
        delays: the law of ``d``; ``d_max = delays.max`` sizes :data:`~rfd_torchrl.keys.PREFIX`.
        batch_size: examples per :meth:`sample`.
        seed, generator: randomness (at most one), as :class:`HandoffIndexSampler`.
        s: execution horizon; when given, checks ``d_max <= s`` and ``s + d_max <= H``
            (the paper's Sec. 2). It does not change the sampling law.
        obs_key: the recorded observation entry to serve (default ``demos.obs_keys[0]``).
        device: device of the returned batches (default: the storage's).
        weights: per-step weights of ``o+`` (:class:`HandoffIndexSampler`), e.g.
            :func:`~rfd_torchrl.data.event_window_weights`.

    Example:
        >>> from rfd_torchrl.delays import DelayDistribution
        >>> acts = torch.arange(5.0)[:, None]            # a_t = t, one episode of 5 steps
        >>> ep = TensorDict({"observation": 10 + acts, "action": acts}, [5])
        >>> demos = Demonstrations.from_episodes([ep])
        >>> sampler = HandoffSampler(demos, horizon=4, delays=DelayDistribution.fixed(2),
        ...                          batch_size=3, seed=0)
        >>> td = sampler.gather(torch.tensor([0]), torch.tensor([3]), 2)
        >>> td["handoff", "obs_minus"].tolist(), td["handoff", "obs_plus"].tolist()
        ([[11.0]], [[13.0]])
        >>> td["handoff", "prefix"][0, :, 0].tolist()
        [1.0, 2.0]
        >>> td["handoff", "demo_chunk"][0, :, 0].tolist(), td["handoff", "demo_is_pad"][0].tolist()
        ([1.0, 2.0, 3.0, 4.0], [False, False, False, False])
        >>> sampler.gather(torch.tensor([0]), torch.tensor([4]), 2)["handoff", "demo_is_pad"][0].tolist()
        [False, False, False, True]
        >>> sampler.sample()["handoff", "delay"].tolist()
        [2, 2, 2]
    """

    def __init__(
        self,
        demos: Demonstrations,
        *,
        horizon: int,
        delays: DelayDistribution,
        batch_size: int,
        seed: int | None = None,
        generator: torch.Generator | None = None,
        s: int | None = None,
        obs_key: NestedKey | None = None,
        device: torch.device | str | None = None,
        weights: Tensor | None = None,
    ):
        if not isinstance(demos, Demonstrations):
            raise TypeError(f"demos must be a Demonstrations set, got {type(demos).__name__}")
        self.index_sampler = HandoffIndexSampler(demos.starts, demos.lengths, horizon=horizon, delays=delays,
                                                 seed=seed, generator=generator, weights=weights)
        self.horizon, self.d_max, self.delays = self.index_sampler.horizon, self.index_sampler.d_max, delays
        self.batch_size = check_int("batch_size", batch_size, 1)
        if s is not None:
            s = check_chunk_geometry(self.horizon, s, self.d_max, what="HandoffSampler")[1]
        self.s = s
        self.demos = demos
        self.obs_key = demos.obs_keys[0] if obs_key is None else obs_key
        if self.obs_key not in set(demos.data.keys(include_nested=True)):
            raise KeyError(f"obs_key {self.obs_key!r} is not stored in the demonstrations (obs_keys={demos.obs_keys})")
        self.device = device

    @property
    def generator(self) -> torch.Generator:
        """The generator of every draw."""
        return self.index_sampler.generator

    @property
    def num_valid(self) -> Tensor:
        """``N_d`` for ``d = 0..d_max`` ``[d_max + 1]``."""
        return self.index_sampler.num_valid

    # -- sampling ---------------------------------------------------------------------
    def sample(self, batch_size: int | None = None) -> TensorDict:
        """Draws a batch of handoff tuples under the sampling law in the class docstring."""
        n = self.batch_size if batch_size is None else check_int("batch_size", batch_size, 1)
        return self._gather(*self.index_sampler.draw(n))

    def __iter__(self) -> Iterator[TensorDict]:
        """Endless stream of :meth:`sample` batches."""
        while True:
            yield self.sample()

    # -- indexed access ---------------------------------------------------------------
    def valid_pairs(self, d: int) -> tuple[Tensor, Tensor]:
        """All valid ``(episode, t)`` for delay ``d``, ordered by episode then ``t``.

        Example:
            >>> eps = [TensorDict({"observation": torch.zeros(n, 1), "action": torch.zeros(n, 1)}, [n]) for n in (3, 1)]
            >>> sampler = HandoffSampler(Demonstrations.from_episodes(eps), horizon=2,
            ...                          delays=DelayDistribution.uniform(1), batch_size=1, seed=0)
            >>> [x.tolist() for x in sampler.valid_pairs(1)]
            [[0, 0], [1, 2]]
        """
        return self.index_sampler.valid_pairs(d)

    def all_handoffs(self, d: int, *, batch_size: int | None = None) -> Iterator[TensorDict]:
        """Iterates over every valid handoff for delay ``d`` (order of :meth:`valid_pairs`) in batches.

        Example:
            >>> ep = TensorDict({"observation": torch.zeros(5, 1), "action": torch.zeros(5, 1)}, [5])
            >>> sampler = HandoffSampler(Demonstrations.from_episodes([ep]), horizon=3,
            ...                          delays=DelayDistribution.fixed(2), batch_size=2, seed=0)
            >>> [b["step"].tolist() for b in sampler.all_handoffs(2)]
            [[2, 3], [4]]
        """
        n = self.batch_size if batch_size is None else check_int("batch_size", batch_size, 1)
        e, t = self.valid_pairs(d)
        for lo in range(0, e.numel(), n):
            yield self._gather(e[lo : lo + n], t[lo : lo + n], torch.full_like(e[lo : lo + n], d))

    def gather(self, episode: Tensor, t: Tensor, d: int | Tensor) -> TensorDict:
        """The handoff tuples at given ``(episode, t)`` pairs ``[B]`` with delay(s) ``d``.

        ``t`` is the step within the episode; each pair must satisfy
        ``d <= t < L_episode`` and ``0 <= d <= d_max``.

        Example:
            >>> ep = TensorDict({"observation": torch.zeros(3, 1), "action": torch.arange(3.0)[:, None]}, [3])
            >>> sampler = HandoffSampler(Demonstrations.from_episodes([ep]), horizon=2,
            ...                          delays=DelayDistribution.uniform(1), batch_size=1, seed=0)
            >>> td = sampler.gather(torch.tensor([0, 0]), torch.tensor([0, 2]), 0)
            >>> td["handoff", "prefix"][:, 0, 0].tolist()   # d = 0: a_t at t = 0, else a_{t-1}
            [0.0, 1.0]
        """
        episode = torch.as_tensor(episode).long().reshape(-1).cpu()
        t = torch.as_tensor(t).long().reshape(-1).cpu()
        d = torch.as_tensor(d).long().cpu()
        d = d.expand_as(t).clone() if d.dim() == 0 else d.reshape(-1)
        if not (episode.shape == t.shape == d.shape):
            raise ValueError(
                f"episode, t and d must have the same length, got {tuple(episode.shape)}, {tuple(t.shape)}, "
                f"{tuple(d.shape)}"
            )
        num_episodes = self.demos.num_episodes
        if ((episode < 0) | (episode >= num_episodes)).any():
            raise IndexError(f"episode indices must lie in [0, {num_episodes}), got {episode.tolist()}")
        if ((d < 0) | (d > self.d_max)).any():
            raise ValueError(f"delays must lie in [0, d_max={self.d_max}], got {d.tolist()}")
        bad = (t < d) | (t >= self.demos.lengths[episode])
        if bad.any():
            raise IndexError(
                f"need d <= t < episode length; invalid (episode, t, d): "
                f"{list(zip(episode[bad].tolist(), t[bad].tolist(), d[bad].tolist()))}"
            )
        return self._gather(episode, t, d)

    def _gather(self, e: Tensor, t: Tensor, d: Tensor) -> TensorDict:
        n, H = e.numel(), self.horizon
        window = reference_window(self.index_sampler, e, t, d)  # [n, H + 2]: a_{before}, o-/B_D, o+
        last = (self.demos.starts[e] + self.demos.lengths[e] - 1)[:, None]
        actions = self.demos.actions
        acts = actions.index_select(0, window[:, : H + 1].flatten()).view(n, H + 1, actions.shape[-1])
        prefix = _prefix_from_window(acts, d, self.d_max)
        obs = self.demos.data.get(self.obs_key)
        out = TensorDict(
            {
                keys.OBS_MINUS: obs[window[:, 1]],
                keys.OBS_PLUS: obs[window[:, H + 1]],
                keys.PREFIX: prefix,
                keys.DELAY: d,
                keys.DEMO_CHUNK: acts[:, 1:],
                keys.DEMO_IS_PAD: window[:, 1:2] + torch.arange(H) > last,
                EPISODE: e,
                STEP: t,
            },
            batch_size=[n],
        )
        return out if self.device is None else out.to(self.device)

    def __repr__(self) -> str:
        return (
            f"HandoffSampler(episodes={self.demos.num_episodes}, horizon={self.horizon}, d_max={self.d_max}, "
            f"batch_size={self.batch_size}, delays={self.delays})"
        )


class BaseBatchSampler:
    """Base-policy batches ``(o_t, B_D = a_{t:t+H}, action_is_pad)`` at the root keys (base policy).

    ``(e, t)`` is uniform over every stored step (the ``d = 0`` law of
    :class:`HandoffIndexSampler`); the chunk starts at ``o_t``'s own time, so
    :class:`~rfd_torchrl.objectives.FlowMatchingLoss` trains on aligned pairs. Each
    batch holds :data:`~rfd_torchrl.keys.OBSERVATION` ``[B, *obs]``,
    :data:`~rfd_torchrl.keys.ACTION_CHUNK` ``[B, H, A]`` (padded by repeating the last
    action), :data:`~rfd_torchrl.keys.ACTION_IS_PAD` ``[B, H]``, ``"episode"`` and
    ``"step"``, and no handoff entry.

    Keyword Args:
        horizon, batch_size, seed, generator, obs_key, device, weights: as :class:`HandoffSampler`.

    Example:
        >>> acts = torch.arange(4.0)[:, None]
        >>> demos = Demonstrations.from_episodes([TensorDict({"observation": 10 + acts, "action": acts}, [4])])
        >>> td = BaseBatchSampler(demos, horizon=3, batch_size=2, seed=0).sample()
        >>> sorted(map(str, td.keys(include_nested=True, leaves_only=True)))
        ["('vla_action', 'chunk')", 'action_is_pad', 'episode', 'observation', 'step']
        >>> bool((td["vla_action", "chunk"][:, 0, 0] == td["observation"][:, 0] - 10).all())
        True
    """

    def __init__(self, demos: Demonstrations, *, horizon: int, batch_size: int, seed: int | None = None,
                 generator: torch.Generator | None = None, obs_key: NestedKey | None = None,
                 device: torch.device | str | None = None, weights: Tensor | None = None):
        self.handoffs = HandoffSampler(demos, horizon=horizon, delays=DelayDistribution.fixed(0), batch_size=batch_size,
                                       seed=seed, generator=generator, obs_key=obs_key, device=device, weights=weights)

    def sample(self, batch_size: int | None = None) -> TensorDict:
        """Draws a batch of base-policy examples."""
        td = self.handoffs.sample(batch_size)
        return TensorDict(
            {keys.OBSERVATION: td.get(keys.OBS_PLUS), keys.ACTION_CHUNK: td.get(keys.DEMO_CHUNK),
             keys.ACTION_IS_PAD: td.get(keys.DEMO_IS_PAD), EPISODE: td.get(EPISODE), STEP: td.get(STEP)},
            batch_size=td.batch_size,
            device=td.device,
        )

    def __iter__(self) -> Iterator[TensorDict]:
        """Endless stream of :meth:`sample` batches."""
        while True:
            yield self.sample()

