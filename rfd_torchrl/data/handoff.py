"""Handoff tuples ``(o-, P, d, o+, B_D)`` and base-policy chunks sampled from demonstrations.

For a delay ``d`` and a handoff time ``t`` in episode ``e`` (paper, Sec. 2; method.md,
execution timeline and TT-RTC), with actions ``a`` and observations ``o`` of that
episode (``L`` steps):

* ``o- = o_{t-d}`` (:data:`~rfd_torchrl.keys.OBS_MINUS`) and ``o+ = o_t``
  (:data:`~rfd_torchrl.keys.OBS_PLUS`);
* ``B_D[i] = a_{min(t-d+i, L-1)}`` for ``i < H`` (:data:`~rfd_torchrl.keys.DEMO_CHUNK`),
  the demonstrated chunk starting at ``t - d``, i.e. at ``o-``'s time, not at ``o+``'s;
  positions with ``t - d + i >= L`` run past the episode's end, repeat the last real
  action and are ``True`` in :data:`~rfd_torchrl.keys.DEMO_IS_PAD` (never zeros);
* ``P[i] = a_{t-d+i}`` for ``i < d`` (:data:`~rfd_torchrl.keys.PREFIX`,
  ``[d_max, A]``), so ``B_D[0:d] = P[0:d]``. Positions ``i >= d`` repeat the last prefix
  action ``a_{t-1}``; for ``d = 0`` (no prefix) they hold ``a_{t-1}`` when ``t >= 1``
  and ``a_t`` at an episode's first step. Never zeros.

A handoff batch has no root :data:`~rfd_torchrl.keys.OBSERVATION` /
:data:`~rfd_torchrl.keys.ACTION_CHUNK`: ``B_D`` starts at ``t - d``, so pairing it with
``o+`` would misalign every example with ``d > 0``; the base flow-matching loss refuses
such batches. Base-policy batches ``(o_t, a_{t:t+H}, action_is_pad)`` at the root keys
come from :class:`BaseBatchSampler`.

Valid handoffs for a delay ``d`` are the pairs ``(e, t)`` with ``d <= t < L_e``
(``o_{t-d}`` lies in the episode and ``a_t`` was executed); there are
``N_d = sum_e max(L_e - d, 0)`` of them.

Two routes draw the same batches for the same seed (a test pins it):
:class:`HandoffSampler` gathers the entries it needs straight from the stored tensors
(the default), and :func:`make_handoff_buffer` samples through a TorchRL
:class:`~torchrl.data.ReplayBuffer` whose :class:`HandoffIndexSampler` draws a window of
storage indices per example and whose :class:`HandoffWindowTransform` assembles the
tuple. ``benchmarks/bench_handoff.py`` measures both, side by side.
"""
from __future__ import annotations

from typing import Any, Iterator

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.data import ReplayBuffer, TensorStorage
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.envs.transforms import Transform

from rfd_torchrl import keys
from rfd_torchrl.delays import DelayDistribution
from rfd_torchrl.utils.checks import check_int
from rfd_torchrl.data.demos import EPISODE, STEP, Demonstrations

__all__ = ["HandoffIndexSampler", "HandoffWindowTransform", "HandoffSampler", "BaseBatchSampler",
           "make_handoff_buffer"]


def _make_generator(seed: int | None, generator: torch.Generator | None) -> torch.Generator:
    if seed is not None and generator is not None:
        raise ValueError(f"pass seed or generator, not both (got seed={seed!r} and a generator)")
    if generator is not None:
        return generator
    if seed is None:
        seed = int(torch.randint(0, 2**62, ()))
    return torch.Generator().manual_seed(check_int("seed", seed, 0))


def _prefix_from_window(actions: Tensor, d: Tensor, d_max: int) -> Tensor:
    """``P[i] = window[1 + min(i, d - 1)]``, ``i < d_max``, from window actions ``[B, >= H + 1, A]`` (column 0 at d = 0)."""
    columns = 1 + torch.minimum(torch.arange(d_max, device=d.device), (d - 1)[:, None])
    return torch.gather(actions, 1, columns[..., None].expand(-1, -1, actions.shape[-1]))


class HandoffIndexSampler(Sampler):
    """A TorchRL replay-buffer sampler over handoffs ``(e, t, d)`` of contiguously stored episodes.

    Sampling law, per example and independently: ``d ~ delays``, then ``(e, t)``
    uniform over the ``N_d`` valid pairs for that ``d``: ``p(e, t | d) = 1 / N_d`` for
    ``d <= t < L_e``. (Long episodes therefore give proportionally more examples; a
    ``d`` with ``p(d) > 0`` and ``N_d = 0`` is rejected.) With ``weights`` (one per
    stored step, the weight of ``o+``), ``p(e, t | d) = w(s_e + t) / W_d`` with ``W_d``
    the sum over the valid pairs: e.g. :func:`event_window_weights` over-weights the
    steps right after events, a data-sampling choice shared by every method.

    :meth:`sample` returns, for a replay buffer, the storage indices of one window per
    example, ``[B, H + 2]`` (with ``s_e`` the episode's first flat index and ``l_e`` its
    last): column ``0`` is ``max(s_e + t - d - 1, s_e)`` (the action before ``o-``,
    which ``P`` repeats when ``d = 0``), columns ``1 + i`` are ``min(s_e + t - d + i, l_e)``
    for ``i < H`` (``o-`` and ``B_D``) and column ``H + 1`` is ``s_e + t`` (``o+``).
    :class:`HandoffWindowTransform` turns the gathered window into the tuple.

    Args:
        starts, lengths: ``[E]`` first flat index and length of every episode
            (:attr:`Demonstrations.starts`, :attr:`Demonstrations.lengths`).

    Keyword Args:
        horizon: chunk length ``H`` (``> d_max``).
        delays: the law of ``d``; ``d_max = delays.max``.
        seed, generator: randomness (at most one): a ``torch.Generator``, or a seed for
            a private one; with neither, a private generator is seeded from the global
            torch RNG. A replay buffer built with a ``generator`` of its own overrides it.
        weights: optional non-negative ``[num_steps]`` weights of the stored steps (as
            ``o+``); ``None`` is uniform.

    Example:
        >>> sampler = HandoffIndexSampler(torch.tensor([0, 3]), torch.tensor([3, 4]), horizon=3,
        ...                               delays=DelayDistribution.fixed(1), seed=0)
        >>> sampler.window(torch.tensor([1]), torch.tensor([2]), torch.tensor([1])).tolist()
        [[3, 4, 5, 6, 5]]
        >>> e, t, d = sampler.draw(4)
        >>> bool(((t >= d) & (t < sampler.lengths[e])).all())
        True
    """

    requires_shared_state = False

    def __init__(self, starts: Tensor, lengths: Tensor, *, horizon: int, delays: DelayDistribution,
                 seed: int | None = None, generator: torch.Generator | None = None, weights: Tensor | None = None):
        if not isinstance(delays, DelayDistribution):
            raise TypeError(f"delays must be a DelayDistribution, got {type(delays).__name__}")
        self.horizon = check_int("horizon", horizon, 1)
        self.d_max = delays.max
        if self.d_max >= self.horizon:
            raise ValueError(f"need d_max < horizon, got d_max={self.d_max!r} and horizon={self.horizon!r}")
        self.delays = delays
        self.starts = torch.as_tensor(starts).long().cpu()
        self.lengths = torch.as_tensor(lengths).long().cpu()
        self._generator = _make_generator(seed, generator)
        # Flat table of valid pairs, one block per delay: block d lists, episode by
        # episode, count[d, e] = max(L_e - d, 0) pairs. _bounds is its inclusive
        # cumulative sum, increasing across blocks, so one searchsorted maps a flat
        # draw to (d, e).
        d_grid = torch.arange(self.d_max + 1)
        self.counts = (self.lengths[None, :] - d_grid[:, None]).clamp_min(0)  # [D+1, E]
        self.num_valid = self.counts.sum(1)  # N_d
        for d in range(self.d_max + 1):
            if delays.probs[d] > 0 and self.num_valid[d] == 0:
                raise ValueError(
                    f"delay d={d} has probability {float(delays.probs[d]):.4g} but no episode is longer than {d} steps "
                    f"(lengths {self.lengths.tolist()})"
                )
        self._offsets = torch.cat([self.num_valid.new_zeros(1), self.num_valid.cumsum(0)[:-1]])  # [D+1]
        self._bounds = (self.counts.cumsum(1) + self._offsets[:, None]).flatten()  # [(D+1) * E]
        self._counts_flat = self.counts.flatten()
        self._pos = torch.arange(self.horizon)
        self.weights = None if weights is None else self._set_weights(weights)

    def _set_weights(self, weights: Tensor) -> Tensor:
        """Cumulative weights of the valid pairs, block by block (the pair order of :meth:`valid_pairs`)."""
        weights = torch.as_tensor(weights, dtype=torch.float64).cpu().flatten()
        num_steps = int(self.lengths.sum())
        if weights.numel() != num_steps or not bool(torch.isfinite(weights).all()) or bool((weights < 0).any()):
            raise ValueError(f"weights must be {num_steps} finite non-negative values (one per stored step), got "
                             f"{weights.numel()} values with min {float(weights.min()) if weights.numel() else None!r}")
        cum, totals = [], []
        offset = 0.0
        for d in range(self.d_max + 1):
            e, t = self.valid_pairs(d)
            w = weights[self.starts[e] + t]
            totals.append(float(w.sum()))
            if self.delays.probs[d] > 0 and totals[-1] <= 0:
                raise ValueError(f"delay d={d} has probability {float(self.delays.probs[d]):.4g} but zero total weight")
            cum.append(offset + w.cumsum(0))
            offset += totals[-1]
        self._w_cum = torch.cat(cum)
        self._w_total = torch.tensor(totals, dtype=torch.float64)
        self._w_offsets = torch.cat([torch.zeros(1, dtype=torch.float64), self._w_total.cumsum(0)[:-1]])
        return weights

    @property
    def generator(self) -> torch.Generator:
        """The generator of every draw: a replay buffer's own (``ReplayBuffer(generator=...)``) or the sampler's."""
        return self._generator if self._rng is None else self._rng

    def draw(self, n: int) -> tuple[Tensor, Tensor, Tensor]:
        """``n`` independent handoffs ``(e, t, d)`` ``[n]`` (long) under the sampling law above."""
        gen = self.generator
        d = self.delays.sample((n,), generator=gen)
        u = torch.rand(n, generator=gen, dtype=torch.float64)
        total = self.num_valid[d]
        if self.weights is None:
            v = (u * total).long().minimum(total - 1)  # uniform on {0, ..., N_d - 1}
        else:  # pair v of block d with probability w_v / W_d
            k = torch.searchsorted(self._w_cum, self._w_offsets[d] + u * self._w_total[d], right=True)
            v = (k - self._offsets[d]).clamp(min=0).minimum(total - 1)
        k = torch.searchsorted(self._bounds, v + self._offsets[d], right=True)
        e = k - d * self.lengths.numel()
        first = self._bounds[k] - self._counts_flat[k] - self._offsets[d]  # pairs before e in block d
        return e, d + (v - first), d

    def window(self, e: Tensor, t: Tensor, d: Tensor) -> Tensor:
        """The storage-index window ``[B, H + 2]`` of each handoff (layout in the class docstring)."""
        start = self.starts[e]
        last = start + self.lengths[e] - 1
        begin = start + t - d
        before = torch.maximum(begin - 1, start)
        chunk = torch.minimum(begin[:, None] + self._pos, last[:, None])
        return torch.cat([before[:, None], chunk, (start + t)[:, None]], 1)

    def sample(self, storage, batch_size: int) -> tuple[Tensor, dict]:
        """Draws ``batch_size`` handoffs; returns their windows and ``{}`` (TorchRL's sampler API)."""
        return self.window(*self.draw(check_int("batch_size", batch_size, 1))), {}

    def valid_pairs(self, d: int) -> tuple[Tensor, Tensor]:
        """All valid ``(episode, t)`` for delay ``d``, ordered by episode then ``t``."""
        if isinstance(d, bool) or int(d) != d or not 0 <= d <= self.d_max:
            raise ValueError(f"d must be an integer in [0, d_max={self.d_max}], got {d!r}")
        counts = self.counts[int(d)]
        e = torch.repeat_interleave(torch.arange(self.lengths.numel()), counts)
        first = torch.repeat_interleave(counts.cumsum(0) - counts, counts)
        return e, int(d) + torch.arange(e.numel()) - first

    # -- TorchRL Sampler interface: stateless beyond the generator --------------------
    def _empty(self) -> None:
        pass

    def dumps(self, path) -> None:
        pass

    def loads(self, path) -> None:
        pass

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        pass

    def __repr__(self) -> str:
        return f"{type(self).__name__}(episodes={self.lengths.numel()}, horizon={self.horizon}, delays={self.delays})"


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
    it in the padding mask). Chunking gathered ``H``-step windows with it gave 0.08-0.18x
    the batches/s of :class:`HandoffSampler` for the chunk alone (7-d observations;
    ``benchmarks/bench_handoff.py``); ``tests/test_handoff_data.py`` checks the two agree.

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
    :class:`~tensordict.TensorDict` of batch ``[batch_size]`` with

    ==================================  =====================  =============================
    key                                 shape                  content
    ==================================  =====================  =============================
    ``keys.OBS_MINUS``                  ``[B, *obs]``          ``o_{t-d}``
    ``keys.OBS_PLUS``                   ``[B, *obs]``          ``o_t``
    ``keys.PREFIX``                     ``[B, d_max, A]``      ``P``, padded (module doc)
    ``keys.DELAY``                      ``[B]`` long           ``d``
    ``keys.DEMO_CHUNK``                 ``[B, H, A]``          ``B_D``, padded (module doc)
    ``keys.DEMO_IS_PAD``                ``[B, H]`` bool        ``t - d + i >= L_e``
    ``"episode"``, ``"step"``           ``[B]`` long           ``e`` and ``t``
    ==================================  =====================  =============================

    ``*obs`` is the shape of the stored observation (a sub-tensordict works too). The
    sampler gathers only these entries from the stored tensors (two observation rows and
    ``H + 1`` action rows per example; memmap pages are read on demand). It is the
    default route because it is never slower: ``python benchmarks/bench_handoff.py``
    measured the replay-buffer route (:func:`make_handoff_buffer`, same batches) at
    0.69-1.06x its batches/s with the main job's 7-d observations (RAM and memmap, 1 and
    2 threads) and at 0.03x with ``3 x 64 x 64`` camera images, since a replay buffer's
    storage gathers every stored entry over the whole ``H + 2`` window.

    Args:
        demos: the demonstration set.

    Keyword Args:
        horizon: chunk length ``H`` (``> d_max``).
        delays: the law of ``d``; ``d_max = delays.max`` sizes :data:`~rfd_torchrl.keys.PREFIX`.
        batch_size: examples per :meth:`sample`.
        seed, generator: randomness (at most one), as :class:`HandoffIndexSampler`.
        s: execution horizon; when given, checks ``d_max <= s`` and ``s + d_max <= H``
            (method.md constraints). It does not change the sampling law.
        obs_key: the recorded observation entry to serve (default ``demos.obs_keys[0]``).
        device: device of the returned batches (default: the storage's).
        weights: per-step weights of ``o+`` (:class:`HandoffIndexSampler`), e.g.
            :func:`event_window_weights`.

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
            s = check_int("s", s, 1)
            if self.d_max > s or s + self.d_max > self.horizon:
                raise ValueError(
                    f"need d_max <= s and s + d_max <= horizon, got d_max={self.d_max}, s={s}, horizon={self.horizon}"
                )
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
        window = self.index_sampler.window(e, t, d)  # [n, H + 2]: a_{before}, o-/B_D, o+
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
    """Base-policy batches ``(o_t, B_D = a_{t:t+H}, action_is_pad)`` at the root keys (method.md, base VLA).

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

