"""Handoff tuples ``(o-, P, o+, B_D, action_is_pad)`` sampled from demonstrations.

For a delay ``d`` and a handoff time ``t`` in episode ``e`` (paper, Sec. 2; method.md,
execution timeline and TT-RTC), with actions ``a`` and observations ``o`` of that
episode (``L`` steps):

* ``o- = o_{t-d}`` (:data:`~rfd_torchrl.keys.OBS_MINUS`), ``o+ = o_t``
  (:data:`~rfd_torchrl.keys.OBS_PLUS`, also written at
  :data:`~rfd_torchrl.keys.OBSERVATION` so that the base flow-matching loss works on
  ``d = 0`` batches directly);
* ``B_D[i] = a_{min(t-d+i, L-1)}`` for ``i < H`` (:data:`~rfd_torchrl.keys.ACTION_CHUNK`),
  the demonstrated chunk starting at ``t - d``; positions with ``t - d + i >= L`` run
  past the episode's end, repeat the last real action and are ``True`` in
  :data:`~rfd_torchrl.keys.ACTION_IS_PAD` (never zeros);
* ``P[i] = a_{t-d+i}`` for ``i < d`` (:data:`~rfd_torchrl.keys.PREFIX`,
  ``[d_max, A]``), so ``B_D[0:d] = P[0:d]``. Positions ``i >= d`` repeat the last prefix
  action ``a_{t-1}``; for ``d = 0`` (no prefix) they hold ``a_{t-1}`` when ``t >= 1``
  and ``a_t`` at an episode's first step. Never zeros.

Valid handoffs for a delay ``d`` are the pairs ``(e, t)`` with ``d <= t < L_e``
(``o_{t-d}`` lies in the episode and ``a_t`` was executed); there are
``N_d = sum_e max(L_e - d, 0)`` of them.
"""
from __future__ import annotations

from typing import Iterator

import torch
from tensordict import TensorDict
from tensordict.utils import NestedKey
from torch import Tensor

from .. import keys
from ..delays import DelayDistribution
from .demos import EPISODE, STEP, Demonstrations

__all__ = ["HandoffSampler"]


def _check_int(value, name: str, low: int) -> int:
    if isinstance(value, bool) or int(value) != value or value < low:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


class HandoffSampler:
    """Draws batches of handoff tuples from a :class:`~rfd_torchrl.data.demos.Demonstrations` set.

    Sampling law of :meth:`sample`, per example and independently: ``d ~ delays``, then
    ``(e, t)`` uniform over the ``N_d`` valid pairs for that ``d``:
    ``p(e, t | d) = 1 / N_d`` for ``d <= t < L_e``. (Long episodes therefore give
    proportionally more examples; a ``d`` with ``p(d) > 0`` and ``N_d = 0`` is
    rejected.) ``d = 0`` (``DelayDistribution.fixed(0)``) gives base-policy examples
    ``(o_t, a_{t:t+H})``.

    Every batch is a :class:`~tensordict.TensorDict` of batch ``[batch_size]`` with

    ==================================  =====================  =============================
    key                                 shape                  content
    ==================================  =====================  =============================
    ``keys.OBS_MINUS``                  ``[B, *obs]``          ``o_{t-d}``
    ``keys.OBS_PLUS``                   ``[B, *obs]``          ``o_t``
    ``keys.OBSERVATION``                ``[B, *obs]``          ``o_t`` (a copy)
    ``keys.PREFIX``                     ``[B, d_max, A]``      ``P``, padded (module doc)
    ``keys.DELAY``                      ``[B]`` long           ``d``
    ``keys.ACTION_CHUNK``               ``[B, H, A]``          ``B_D``, padded (module doc)
    ``keys.ACTION_IS_PAD``              ``[B, H]`` bool        ``t - d + i >= L_e``
    ``"episode"``, ``"step"``           ``[B]`` long           ``e`` and ``t``
    ==================================  =====================  =============================

    ``*obs`` is the shape of the stored observation (a sub-tensordict works too).
    Gathers are vectorised index ops on the stored tensors (memmap pages are read on
    demand); with the same seed, two samplers give identical batches.

    Args:
        demos: the demonstration set.

    Keyword Args:
        horizon: chunk length ``H`` (``> d_max``).
        delays: the law of ``d``; ``d_max = delays.max`` sizes :data:`~rfd_torchrl.keys.PREFIX`.
        batch_size: examples per :meth:`sample`.
        seed, generator: randomness (at most one): a ``torch.Generator``, or a seed for
            a private one; with neither, a private generator is seeded from the global
            torch RNG.
        s: execution horizon; when given, checks ``d_max <= s`` and ``s + d_max <= H``
            (method.md constraints). It does not change the sampling law.
        obs_key: the recorded observation entry to serve (default ``demos.obs_keys[0]``).
        device: device of the returned batches (default: the storage's).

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
        >>> td["vla_action", "chunk"][0, :, 0].tolist(), td["action_is_pad"][0].tolist()
        ([1.0, 2.0, 3.0, 4.0], [False, False, False, False])
        >>> sampler.gather(torch.tensor([0]), torch.tensor([4]), 2)["action_is_pad"][0].tolist()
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
    ):
        if not isinstance(demos, Demonstrations):
            raise TypeError(f"demos must be a Demonstrations set, got {type(demos).__name__}")
        if not isinstance(delays, DelayDistribution):
            raise TypeError(f"delays must be a DelayDistribution, got {type(delays).__name__}")
        self.horizon = _check_int(horizon, "horizon", 1)
        self.batch_size = _check_int(batch_size, "batch_size", 1)
        self.d_max = delays.max
        if self.d_max >= self.horizon:
            raise ValueError(f"need d_max < horizon, got d_max={self.d_max!r} and horizon={self.horizon!r}")
        if s is not None:
            s = _check_int(s, "s", 1)
            if self.d_max > s or s + self.d_max > self.horizon:
                raise ValueError(
                    f"need d_max <= s and s + d_max <= horizon, got d_max={self.d_max}, s={s}, horizon={self.horizon}"
                )
        self.s = s
        self.delays = delays
        if seed is not None and generator is not None:
            raise ValueError(f"pass seed or generator, not both (got seed={seed!r} and a generator)")
        if generator is None:
            if seed is None:
                seed = int(torch.randint(0, 2**62, ()))
            generator = torch.Generator().manual_seed(_check_int(seed, "seed", 0))
        self.generator = generator
        self.demos = demos
        self.obs_key = demos.obs_keys[0] if obs_key is None else obs_key
        if self.obs_key not in set(demos.data.keys(include_nested=True)):
            raise KeyError(f"obs_key {self.obs_key!r} is not stored in the demonstrations (obs_keys={demos.obs_keys})")
        self.device = device

        # Flat table of valid pairs, one block per delay: block d lists, episode by
        # episode, count[d, e] = max(L_e - d, 0) pairs. _bounds is its inclusive
        # cumulative sum, increasing across blocks, so one searchsorted maps a flat
        # draw to (d, e).
        lengths = demos.lengths
        d_grid = torch.arange(self.d_max + 1)
        self._counts = (lengths[None, :] - d_grid[:, None]).clamp_min(0)  # [D+1, E]
        per_delay = self._counts.sum(1)  # N_d
        for d in range(self.d_max + 1):
            if delays.probs[d] > 0 and per_delay[d] == 0:
                raise ValueError(
                    f"delay d={d} has probability {float(delays.probs[d]):.4g} but no episode is longer than {d} steps "
                    f"(lengths {lengths.tolist()})"
                )
        self.num_valid = per_delay  # [D+1]
        self._offsets = torch.cat([per_delay.new_zeros(1), per_delay.cumsum(0)[:-1]])  # [D+1]
        self._bounds = (self._counts.cumsum(1) + self._offsets[:, None]).flatten()  # [(D+1) * E]
        self._counts_flat = self._counts.flatten()
        self._num_episodes = lengths.numel()
        self._pos = torch.arange(self.horizon)
        self._prefix_pos = torch.arange(self.d_max)

    # -- sampling ---------------------------------------------------------------------
    def sample(self, batch_size: int | None = None) -> TensorDict:
        """Draws a batch of handoff tuples under the sampling law in the class docstring."""
        n = self.batch_size if batch_size is None else _check_int(batch_size, "batch_size", 1)
        d = self.delays.sample((n,), generator=self.generator)
        u = torch.rand(n, generator=self.generator, dtype=torch.float64)
        total = self.num_valid[d]
        v = (u * total).long().minimum(total - 1)  # uniform on {0, ..., N_d - 1}
        k = torch.searchsorted(self._bounds, v + self._offsets[d], right=True)
        e = k - d * self._num_episodes
        first = self._bounds[k] - self._counts_flat[k] - self._offsets[d]  # pairs before e in block d
        t = d + (v - first)
        return self._gather(e, t, d)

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
        d = self._check_delay(d)
        counts = self._counts[d]
        e = torch.repeat_interleave(torch.arange(self._num_episodes), counts)
        first = torch.repeat_interleave(counts.cumsum(0) - counts, counts)
        t = d + torch.arange(e.numel()) - first
        return e, t

    def all_handoffs(self, d: int, *, batch_size: int | None = None) -> Iterator[TensorDict]:
        """Iterates over every valid handoff for delay ``d`` (order of :meth:`valid_pairs`) in batches.

        Example:
            >>> ep = TensorDict({"observation": torch.zeros(5, 1), "action": torch.zeros(5, 1)}, [5])
            >>> sampler = HandoffSampler(Demonstrations.from_episodes([ep]), horizon=3,
            ...                          delays=DelayDistribution.fixed(2), batch_size=2, seed=0)
            >>> [b["step"].tolist() for b in sampler.all_handoffs(2)]
            [[2, 3], [4]]
        """
        n = self.batch_size if batch_size is None else _check_int(batch_size, "batch_size", 1)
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
                f"episode, t and d must have the same length, got {tuple(episode.shape)}, {tuple(t.shape)}, {tuple(d.shape)}"
            )
        if ((episode < 0) | (episode >= self._num_episodes)).any():
            raise IndexError(f"episode indices must lie in [0, {self._num_episodes}), got {episode.tolist()}")
        if ((d < 0) | (d > self.d_max)).any():
            raise ValueError(f"delays must lie in [0, d_max={self.d_max}], got {d.tolist()}")
        bad = (t < d) | (t >= self.demos.lengths[episode])
        if bad.any():
            raise IndexError(
                f"need d <= t < episode length; invalid (episode, t, d): "
                f"{list(zip(episode[bad].tolist(), t[bad].tolist(), d[bad].tolist()))}"
            )
        return self._gather(episode, t, d)

    def _check_delay(self, d) -> int:
        if isinstance(d, bool) or int(d) != d or not 0 <= d <= self.d_max:
            raise ValueError(f"d must be an integer in [0, d_max={self.d_max}], got {d!r}")
        return int(d)

    def _gather(self, e: Tensor, t: Tensor, d: Tensor) -> TensorDict:
        n = e.numel()
        start = self.demos.starts[e]
        last = start + self.demos.lengths[e] - 1  # flat index of the episode's last step
        flat_t = start + t
        begin = flat_t - d  # flat index of t - d
        # B_D: a_{t-d+i}, clamped to the last real action.
        chunk_idx = begin[:, None] + self._pos
        is_pad = chunk_idx > last[:, None]
        chunk_idx = torch.minimum(chunk_idx, last[:, None])
        # P: a_{t-d+min(i, d-1)}; for d = 0 that is a_{t-1}, or a_t at the episode start.
        prefix_idx = begin[:, None] + torch.minimum(self._prefix_pos, (d - 1)[:, None])
        prefix_idx = torch.maximum(prefix_idx, start[:, None])
        actions = self.demos.actions
        chunk = actions.index_select(0, chunk_idx.flatten()).view(n, self.horizon, -1)
        prefix = actions.index_select(0, prefix_idx.flatten()).view(n, self.d_max, actions.shape[-1])
        obs = self.demos.data.get(self.obs_key)
        obs_minus = obs[begin]
        obs_plus = obs[flat_t]
        out = TensorDict(
            {
                keys.OBS_MINUS: obs_minus,
                keys.OBS_PLUS: obs_plus,
                keys.OBSERVATION: obs_plus.clone(),
                keys.PREFIX: prefix,
                keys.DELAY: d,
                keys.ACTION_CHUNK: chunk,
                keys.ACTION_IS_PAD: is_pad,
                EPISODE: e,
                STEP: t,
            },
            batch_size=[n],
        )
        return out if self.device is None else out.to(self.device)

    def __repr__(self) -> str:
        return (
            f"HandoffSampler(episodes={self._num_episodes}, horizon={self.horizon}, d_max={self.d_max}, "
            f"batch_size={self.batch_size}, delays={self.delays})"
        )
