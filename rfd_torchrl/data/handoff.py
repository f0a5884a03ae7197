"""Handoff tuples ``(o-, P, d, o+, B_D)`` and base-policy chunks from demonstrations: the sampling law.

For a delay ``d`` and a handoff time ``t`` in episode ``e`` (the paper's Sec. 2: the
next chunk is planned from ``o-`` while the ``d`` committed actions ``P`` run, and
handed off at ``o+``), with actions ``a`` and observations ``o`` of that episode (``L``
steps):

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
are the ``d = 0`` case with the chunk at ``o_t``'s own time.

Valid handoffs for a delay ``d`` are the pairs ``(e, t)`` with ``d <= t < L_e``
(``o_{t-d}`` lies in the episode and ``a_t`` was executed); there are
``N_d = sum_e max(L_e - d, 0)`` of them.

One implementation serves every batch: :func:`~rfd_torchrl.data.make_training_buffer`,
a TorchRL :class:`~torchrl.data.ReplayBuffer` whose sampler is the
:class:`HandoffIndexSampler` below (the law of ``(e, t, d)`` and one window of storage
indices per example) and whose storage,
:class:`~rfd_torchrl.data.replay.DemoWindowStorage`, turns each window into its batch
entry. The chunk length ``H`` is the keyword ``horizon=`` throughout this package.
"""
from __future__ import annotations

from typing import Any

import torch
from torch import Tensor
from torchrl.data.replay_buffers.samplers import Sampler

from rfd_torchrl.delays import DelayDistribution
from rfd_torchrl.utils.checks import check_int

__all__ = ["HandoffIndexSampler"]


def _make_generator(seed: int | None, generator: torch.Generator | None) -> torch.Generator:
    """``generator``, or a private one seeded with ``seed`` (with neither: seeded from the global torch RNG)."""
    if seed is not None and generator is not None:
        raise ValueError(f"pass seed or generator, not both (got seed={seed!r} and a generator)")
    if generator is not None:
        return generator
    if seed is None:
        seed = int(torch.randint(0, 2**62, ()))
    return torch.Generator().manual_seed(check_int("seed", seed, 0))


def _check_prefix_fits(d_max: int, horizon: int) -> None:
    """``d_max < H``: the prefix ``P`` of the longest delay leaves at least one action to plan."""
    if d_max >= horizon:
        raise ValueError(f"need d_max < H (the committed prefix leaves at least one action to plan), got "
                         f"d_max={d_max!r} and H (horizon)={horizon!r}; use a longer chunk or a smaller delay law")


class HandoffIndexSampler(Sampler):
    """A TorchRL replay-buffer sampler over handoffs ``(e, t, d)`` of contiguously stored episodes.

    Sampling law, per example and independently: ``d ~ delays``, then ``(e, t)``
    uniform over the ``N_d`` valid pairs for that ``d``: ``p(e, t | d) = 1 / N_d`` for
    ``d <= t < L_e``. (Long episodes therefore give proportionally more examples; a
    ``d`` with ``p(d) > 0`` and ``N_d = 0`` is rejected.) With ``weights`` (one per
    stored step, the weight of ``o+``), ``p(e, t | d) = w(s_e + t) / W_d`` with ``W_d``
    the sum over the valid pairs: e.g.
    :func:`~rfd_torchrl.data.weights.event_window_weights` over-weights the steps right
    after events, a data-sampling choice shared by every method.

    :meth:`sample` returns, for a replay buffer, the storage indices of one window per
    example, ``[B, H + 2]`` (with ``s_e`` the episode's first flat index and ``l_e`` its
    last): column ``0`` is ``max(s_e + t - d - 1, s_e)`` (the action before ``o-``,
    which ``P`` repeats when ``d = 0``), columns ``1 + i`` are ``min(s_e + t - d + i, l_e)``
    for ``i < H`` (``o-`` and ``B_D``) and column ``H + 1`` is ``s_e + t`` (``o+``).
    :class:`~rfd_torchrl.data.replay.DemoWindowStorage` turns the gathered window into the batch.

    Args:
        starts, lengths: ``[E]`` first flat index and length of every episode
            (:attr:`~rfd_torchrl.data.demos.Demonstrations.starts`,
            :attr:`~rfd_torchrl.data.demos.Demonstrations.lengths`).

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
        _check_prefix_fits(self.d_max, self.horizon)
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
        self._last = self.starts + self.lengths - 1  # each episode's last flat index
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
        plus = start + t
        begin = plus - d
        chunk = torch.minimum(begin[:, None] + self._pos, self._last[e][:, None])
        return torch.cat([torch.maximum(begin - 1, start)[:, None], chunk, plus[:, None]], 1)

    def sample(self, storage, batch_size: int) -> tuple[Tensor, dict]:
        """Draws ``batch_size`` handoffs; returns their windows and ``{}`` (TorchRL's sampler API)."""
        return self.window(*self.draw(check_int("batch_size", batch_size, 1))), {}

    def valid_pairs(self, d: int) -> tuple[Tensor, Tensor]:
        """All valid ``(episode, t)`` for delay ``d``, ordered by episode then ``t``."""
        d = check_int("d", d, 0)
        if d > self.d_max:
            raise ValueError(f"d must be an integer in [0, d_max={self.d_max}], got {d!r}; the delay law has no "
                             f"larger delay")
        counts = self.counts[d]
        e = torch.repeat_interleave(torch.arange(self.lengths.numel()), counts)
        first = torch.repeat_interleave(counts.cumsum(0) - counts, counts)
        return e, d + torch.arange(e.numel()) - first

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
