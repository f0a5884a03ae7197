"""TorchRL replay buffers for every training stage: base-policy batches, handoff tuples, teacher chunks.

:func:`make_training_buffer` returns a :class:`~torchrl.data.ReplayBuffer` whose
:meth:`~torchrl.data.ReplayBuffer.sample` draws (batch layout and sampling law:
:mod:`rfd_torchrl.data.handoff`):

* ``delays=None``: base-policy batches ``(o_t, a_{t:t+H}, action_is_pad)`` at the root
  keys (``fit_base_policy``);
* ``delays=law``: handoff tuples ``(o-, P, d, o+, B_D)`` (TT-RTC students);
* ``bank=...`` as well: plus a teacher chunk ``B_V`` at ``o+``
  (:data:`~rfd_torchrl.keys.TEACHER_CHUNK`; TSS and RFD students).

Its parts: the sampler is a :class:`~rfd_torchrl.data.handoff.HandoffIndexSampler`
(one window of ``H + 2`` storage indices per example, with the optional per-step
``weights`` of ``o+``), the storage a :class:`DemoWindowStorage` over the
demonstrations' tensors (no copy), which turns each window into its batch entry, and,
with a bank, the buffer transform :class:`TeacherChunkTransform`.

The storage gathers only the rows a batch reads (the observation at two columns, the
actions at ``H + 1``, one ``(e, t, L_e - 1 - t)`` table row) and returns the batch
itself, rather than a :class:`~torchrl.data.TensorStorage` gathering every entry at
every column followed by a transform that assembles the tuple: the library's former
routes (direct gathers, and that ``TensorStorage`` route) are kept in
``tests/handoff_reference.py``, which the tests check this buffer against batch by batch
and ``python benchmarks/bench_replay.py`` times it against.
"""
from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase, is_tensor_collection
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.data import ReplayBuffer, TensorStorage
from torchrl.envs.transforms import Compose, Transform

from rfd_torchrl import keys
from rfd_torchrl.delays import DelayDistribution
from rfd_torchrl.utils.checks import check_chunk_geometry, check_int
from rfd_torchrl.data.demos import Demonstrations
from rfd_torchrl.data.handoff import HandoffIndexSampler, _check_prefix_fits, _make_generator
from rfd_torchrl.data.teacher_bank import TeacherBank

__all__ = ["DemoWindowStorage", "TeacherChunkTransform", "TrainingReplayBuffer", "make_training_buffer"]


def _gather_rows(value, index: Tensor):
    """``value[index]``, ``[*index.shape, *value.shape[1:]]``, for a long ``index`` (a tensor or tensordict).

    One ``embedding`` (a row gather) for 2-d floating tables, else one ``index_select``;
    both avoid the slow path of advanced indexing by a 2-d index.
    """
    if is_tensor_collection(value):
        return value._fast_apply(lambda x: _gather_rows(x, index), batch_size=index.shape, propagate_lock=False)
    if value.dim() == 2 and value.is_floating_point():
        return torch.embedding(value, index)
    return value.index_select(0, index.reshape(-1)).view(*index.shape, *value.shape[1:])


def _nested(entries: dict[NestedKey, Any]) -> dict:
    """``{("a", "b"): x}`` -> ``{"a": {"b": x}}`` (the source of a tensordict built without key checks)."""
    out: dict = {}
    for key, value in entries.items():
        key = (key,) if isinstance(key, str) else tuple(key)
        node = out
        for part in key[:-1]:
            node = node.setdefault(part, {})
        node[key[-1]] = value
    return out


class DemoWindowStorage(TensorStorage):
    """A read-only TorchRL storage over a demonstration set that turns sampled windows into training batches.

    It is a :class:`~torchrl.data.TensorStorage` of the stored steps (the observation,
    action, episode and step entries, the demonstrations' own tensors: no copy, memmap
    pages are read on demand). :meth:`get` of a window ``w`` ``[B, H + 2]`` of storage
    indices (:class:`~rfd_torchrl.data.handoff.HandoffIndexSampler`'s layout: column
    ``0`` the action before ``o-``, columns ``1 .. H`` ``o-`` and ``B_D`` clamped at the
    episode's last step, column ``H + 1`` ``o+``) returns that window's batch entry:

    * handoff tuples (``base=False``, :mod:`rfd_torchrl.data.handoff`): ``o- = obs[w_1]``,
      ``o+ = obs[w_{H+1}]``, ``d = w_{H+1} - w_1``, ``B_D = action[w_{1..H}]``,
      ``P[i] = action[w_{min(i + 1, d)}]``, ``DEMO_IS_PAD[i] = i > L_e - 1 - t + d``
      (``t - d + i >= L_e``), ``keys.EPISODE`` and ``keys.STEP`` (``e``, ``t``);
    * base-policy batches (``base=True``, windows drawn with ``d = 0``):
      :data:`~rfd_torchrl.keys.OBSERVATION` ``= o_t``,
      :data:`~rfd_torchrl.keys.ACTION_CHUNK` ``= a_{t:t+H}`` (padded by repeating the
      last action), :data:`~rfd_torchrl.keys.ACTION_IS_PAD`, ``keys.EPISODE``, ``keys.STEP``.

    It gathers only the rows a batch reads, one row gather per entry (the observation at
    one or two columns, the actions over the window, ``(e, t, L_e - 1 - t)`` of ``o+``
    from a table built from ``starts`` and ``lengths``, 24 bytes a step). Any other index
    (an integer, a slice, a 1-d index) gets the stored steps, as
    :class:`~torchrl.data.TensorStorage`. Writing raises: the buffer serves recorded
    demonstrations. :meth:`at` gives the batch at chosen ``(episode, t, d)``.

    ==================================  =====================  =============================
    handoff batch (``base=False``)      shape                  content
    ==================================  =====================  =============================
    ``keys.OBS_MINUS``                  ``[B, *obs]``          ``o_{t-d}``
    ``keys.OBS_PLUS``                   ``[B, *obs]``          ``o_t``
    ``keys.PREFIX``                     ``[B, d_max, A]``      ``P``, padded (module doc)
    ``keys.DELAY``                      ``[B]`` long           ``d``
    ``keys.DEMO_CHUNK``                 ``[B, H, A]``          ``B_D``, padded (module doc)
    ``keys.DEMO_IS_PAD``                ``[B, H]`` bool        ``t - d + i >= L_e``
    ``keys.EPISODE``, ``keys.STEP``     ``[B]`` long           ``e`` and ``t``
    ==================================  =====================  =============================

    ``*obs`` is the shape of the stored observation (a sub-tensordict works too).

    Args:
        demos: the demonstration set.

    Keyword Args:
        horizon: chunk length ``H`` (``> d_max``).
        d_max: width of :data:`~rfd_torchrl.keys.PREFIX` (handoffs), the largest delay.
        base: base-policy batches instead of handoff tuples.
        obs_key: the observation entry to serve (default ``demos.obs_keys[0]``).
        cut_key: base batches only: a recorded boolean entry (an event flag, e.g.
            ``keys.EVENT``) that ends the chunks. An event fires on the step whose
            transition brought it, so the actions after it answer something ``o_t`` does
            not show: a chunk ``a_{t:t+H}`` keeps its actions up to the next flagged step
            ``t_e >= t`` and is padded beyond it, like a chunk running past its episode's
            end (masked in :data:`~rfd_torchrl.keys.ACTION_IS_PAD`, ``a_{t_e}`` repeated).
            This equals splitting each episode after its events.

    Example:
        >>> acts = torch.arange(5.0)[:, None]           # one 5-step episode, a_t = t, o_t = 10 + t
        >>> demos = Demonstrations.from_episodes([TensorDict({"observation": 10 + acts, "action": acts}, [5])])
        >>> td = DemoWindowStorage(demos, horizon=3, d_max=2).get(torch.tensor([[2, 3, 4, 4, 4]]))  # t=4, d=1
        >>> td["handoff", "delay"].tolist(), td["handoff", "demo_is_pad"].tolist()
        ([1], [[False, False, True]])
        >>> td["handoff", "prefix"][0, :, 0].tolist(), td["handoff", "obs_minus"].tolist()
        ([3.0, 3.0], [[13.0]])
        >>> base = DemoWindowStorage(demos, horizon=3, base=True).get(torch.tensor([[2, 3, 4, 4, 3]]))  # t=3
        >>> base["observation"].tolist(), base["vla_action", "chunk"][0, :, 0].tolist(), base["step"].tolist()
        ([[13.0]], [3.0, 4.0, 4.0], [3])
        >>> demos.data["event"] = torch.tensor([False, True, False, False, False])  # the transition of step 1
        >>> cut = DemoWindowStorage(demos, horizon=3, base=True, cut_key="event").get(torch.tensor([[0, 0, 1, 2, 0]]))
        >>> cut["vla_action", "chunk"][0, :, 0].tolist(), cut["action_is_pad"].tolist()  # t = 0: a_0, a_1, then cut
        ([0.0, 1.0, 1.0], [[False, False, True]])
    """

    def __init__(self, demos: Demonstrations, *, horizon: int, d_max: int = 0, base: bool = False,
                 obs_key: NestedKey | None = None, cut_key: NestedKey | None = None):
        if not isinstance(demos, Demonstrations):
            raise TypeError(f"demos must be a Demonstrations set, got {type(demos).__name__}")
        self.horizon = check_int("horizon", horizon, 1)
        self.d_max = check_int("d_max", d_max, 0)
        if not isinstance(base, bool):
            raise TypeError(f"base must be a bool, got {base!r}")
        if base and self.d_max:
            raise ValueError(f"base-policy batches have d = 0: got d_max={d_max!r} with base=True")
        _check_prefix_fits(self.d_max, self.horizon)
        self.base = base
        self.obs_key = demos.obs_keys[0] if obs_key is None else obs_key
        if self.obs_key not in set(demos.data.keys(include_nested=True)):
            raise KeyError(f"obs_key {self.obs_key!r} is not stored in the demonstrations (obs_keys={demos.obs_keys})")
        self.action_key = demos.action_key
        super().__init__(demos.data.select(self.obs_key, self.action_key, keys.EPISODE, keys.STEP))
        self._obs, self._action = self._storage.get(self.obs_key), self._storage.get(self.action_key)
        lengths = demos.lengths
        episode = torch.repeat_interleave(torch.arange(lengths.numel()), lengths)
        step = torch.arange(demos.num_steps) - torch.repeat_interleave(demos.starts, lengths)
        self._table = torch.stack([episode, step, lengths[episode] - 1 - step], 1)  # (e, t, L_e - 1 - t) per step
        self.cut_key = cut_key
        if cut_key is not None:  # base chunks end at the next flagged step: (e, t, t_e - t) per step instead
            if not base:
                raise ValueError(f"cut_key={cut_key!r} ends base-policy chunks; handoff tuples (base=False) keep theirs")
            if cut_key not in set(demos.data.keys(include_nested=True)):
                raise KeyError(f"cut_key {cut_key!r} is not stored in the demonstrations")
            ends = demos.data[cut_key][:].reshape(demos.num_steps).bool()
            ends[demos.starts + lengths - 1] = True  # every episode's last step ends its last segment
            last = ends.nonzero().flatten()
            index = torch.arange(demos.num_steps)
            self._table[:, 2] = last[torch.searchsorted(last, index)] - index
        self._pos = torch.arange(self.horizon)
        self._pos1 = torch.arange(1, self.d_max + 1)
        self._starts, self._lengths = demos.starts, demos.lengths

    def at(self, episode: Tensor, t: Tensor, d: int | Tensor = 0) -> TensorDict:
        """The batch entry (class docstring) at given ``(episode, t)`` pairs ``[B]`` with delay(s) ``d``.

        ``t`` is the step within the episode (that of ``o+``); each pair must satisfy
        ``d <= t < L_episode`` and ``0 <= d <= d_max`` (``d = 0`` for base batches). The
        window is :class:`~rfd_torchrl.data.handoff.HandoffIndexSampler`'s, so a sampled
        batch equals ``at`` of its own ``keys.EPISODE``, ``keys.STEP`` and delays.

        Example:
            >>> ep = TensorDict({"observation": torch.zeros(3, 1), "action": torch.arange(3.0)[:, None]}, [3])
            >>> storage = DemoWindowStorage(Demonstrations.from_episodes([ep]), horizon=2, d_max=1)
            >>> td = storage.at(torch.tensor([0, 0]), torch.tensor([0, 2]), 0)
            >>> td["handoff", "prefix"][:, 0, 0].tolist()   # d = 0: a_t at t = 0, else a_{t-1}
            [0.0, 1.0]
            >>> storage.at(torch.tensor([0]), torch.tensor([1]), 2)
            Traceback (most recent call last):
            ...
            ValueError: delays must lie in [0, d_max=1], got [2]; build the storage with a larger d_max
        """
        episode = torch.as_tensor(episode).long().reshape(-1).cpu()
        t = torch.as_tensor(t).long().reshape(-1).cpu()
        d = torch.as_tensor(d).long().cpu()
        d = d.expand_as(t).clone() if d.dim() == 0 else d.reshape(-1)
        if not (episode.shape == t.shape == d.shape):
            raise ValueError(f"episode, t and d must have the same length, got {tuple(episode.shape)}, "
                             f"{tuple(t.shape)}, {tuple(d.shape)}")
        num_episodes = self._lengths.numel()
        if ((episode < 0) | (episode >= num_episodes)).any():
            raise IndexError(f"episode indices must lie in [0, {num_episodes}), got {episode.tolist()}")
        if ((d < 0) | (d > self.d_max)).any():
            raise ValueError(f"delays must lie in [0, d_max={self.d_max}], got {d.tolist()}; build the storage "
                             f"with a larger d_max" + (" (base batches have d = 0)" if self.base else ""))
        bad = (t < d) | (t >= self._lengths[episode])
        if bad.any():
            raise IndexError(f"need d <= t < episode length (o- = o_(t-d) and o+ = o_t inside the episode); invalid "
                             f"(episode, t, d): {list(zip(episode[bad].tolist(), t[bad].tolist(), d[bad].tolist()))}")
        start = self._starts[episode]
        begin = start + t - d
        chunk = torch.minimum(begin[:, None] + self._pos, (start + self._lengths[episode] - 1)[:, None])
        return self.get(torch.cat([torch.maximum(begin - 1, start)[:, None], chunk, (start + t)[:, None]], 1))

    def get(self, index):
        """The batch entry (class docstring) of a ``[B, H + 2]`` window, else the stored steps at ``index``."""
        H = self.horizon
        if not (isinstance(index, Tensor) and index.dim() == 2 and index.shape[1] == H + 2):
            return super().get(index)
        index = index.contiguous()
        plus = self._table.index_select(0, index[:, H + 1])  # (e, t, L_e - 1 - t) of o+ (t_e - t with cut_key)
        actions = _gather_rows(self._action, index)  # [B, H + 2, A]
        if self.base:  # d = 0: o- = o+ = o_t
            chunk = actions[:, 1 : H + 1]
            if self.cut_key is not None:  # repeat a_{t_e} past the cut (the window clamps at the episode's end only)
                chunk = chunk.gather(1, torch.minimum(self._pos, plus[:, 2:3])[..., None].expand_as(chunk))
            entries = {keys.OBSERVATION: _gather_rows(self._obs, index[:, 1]),
                       keys.ACTION_CHUNK: chunk,
                       keys.ACTION_IS_PAD: self._pos > plus[:, 2:3]}
        else:
            obs = _gather_rows(self._obs, index[:, 1 :: H])  # columns 1 and H + 1
            d = index[:, H + 1] - index[:, 1]
            entries = {
                keys.OBS_MINUS: obs[:, 0],
                keys.OBS_PLUS: obs[:, 1],
                # P[i] = window action 1 + min(i, d - 1) = min(i + 1, d) (column 0 at d = 0)
                keys.PREFIX: torch.gather(actions, 1, torch.minimum(self._pos1, d[:, None])[..., None].expand(
                    -1, -1, actions.shape[-1])),
                keys.DELAY: d,
                keys.DEMO_CHUNK: actions[:, 1 : H + 1],
                keys.DEMO_IS_PAD: self._pos > (plus[:, 2] + d)[:, None],
            }
        entries[keys.EPISODE] = plus[:, 0]
        entries[keys.STEP] = plus[:, 1]
        return TensorDict._new_unsafe(_nested(entries), batch_size=torch.Size([index.shape[0]]))

    def set(self, *args, **kwargs):
        raise RuntimeError("DemoWindowStorage is read-only: it serves recorded demonstrations (no extend / add)")

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(steps={len(self)}, horizon={self.horizon}, d_max={self.d_max}, "
                f"base={self.base}, obs_key={self.obs_key!r})")


class TeacherChunkTransform(Transform):
    """A replay-buffer transform that attaches a teacher chunk ``B_V`` at ``o+`` from a :class:`TeacherBank`.

    For each example, ``B_V = bank.sample(index, generator=self.generator,
    num_samples=num_samples)`` at the flat storage index ``index`` of ``o+`` (one of the
    first ``m`` bank chunks of that observation, uniformly), written to
    :data:`~rfd_torchrl.keys.TEACHER_CHUNK` ``[B, H, A]``, so a generator seeded alike
    gives the chunks of :meth:`TeacherBank.sample` (a test pins it; the rows are gathered
    with one ``index_select`` rather than ``bank.sample``'s two-index gather and clone).
    The bank holds one row per stored step
    (built at ``demos.data[obs_key]``). The draw uses the transform's own generator: a
    replay buffer's ``generator`` does not reach its transforms.

    ``index = starts[episode] + step``, from the batch's ``keys.EPISODE`` and ``keys.STEP``
    (those of ``o+`` in handoff and base batches alike): it equals the window's last
    column, since :class:`~rfd_torchrl.data.demos.Demonstrations` stores its episodes
    contiguously in order (checked when it is built), and unlike the window it is in
    every batch, so the transform works on :class:`DemoWindowStorage`'s batches and on
    any other buffer whose batches carry those two entries (e.g. after a transform that
    assembles handoffs from a plain :class:`~torchrl.data.TensorStorage`, in a
    :class:`~torchrl.envs.transforms.Compose`).

    Args:
        bank: a complete teacher bank ``[num_steps, M, H, A]``.
        starts: ``[E]`` first flat index of every episode (:attr:`Demonstrations.starts`).

    Keyword Args:
        seed, generator: randomness (at most one), as
            :class:`~rfd_torchrl.data.handoff.HandoffIndexSampler`.
        num_samples: draw among the first ``m <= M`` chunks only (``None``: all ``M``).
        out_key: where ``B_V`` goes.

    Example:
        >>> import tempfile
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> vla = MixerFlowPolicy(obs_dim=1, action_dim=1, horizon=2, width=8, depth=1)
        >>> bank = TeacherBank.build(vla, torch.randn(5, 1), num_samples=2, root=tempfile.mkdtemp(), progress=False)
        >>> tr = TeacherChunkTransform(bank, torch.tensor([0, 3]), seed=1)
        >>> td = tr(TensorDict({"episode": torch.tensor([1, 0]), "step": torch.tensor([1, 2])}, [2]))
        >>> expected = bank.sample(torch.tensor([4, 2]), generator=torch.Generator().manual_seed(1))
        >>> bool((td["teacher", "chunk"] == expected).all())
        True
    """

    def __init__(self, bank: TeacherBank, starts: Tensor, *, seed: int | None = None,
                 generator: torch.Generator | None = None, num_samples: int | None = None,
                 out_key: NestedKey = keys.TEACHER_CHUNK):
        if not isinstance(bank, TeacherBank):
            raise TypeError(f"bank must be a TeacherBank, got {type(bank).__name__}")
        if not bank.complete:
            raise RuntimeError(f"teacher bank at {bank.path} is incomplete; finish it with TeacherBank.build(...)")
        M = bank.chunks.shape[1]
        if num_samples is not None:
            num_samples = check_int("num_samples", num_samples, 1)
            if num_samples > M:
                raise ValueError(f"num_samples must be in [1, M={M}], got {num_samples!r}")
        starts = torch.as_tensor(starts)
        if starts.dim() != 1 or starts.is_floating_point():
            raise ValueError(f"starts must be a 1-d integer tensor, got dtype {starts.dtype} and shape "
                             f"{tuple(starts.shape)}")
        super().__init__(in_keys=[keys.EPISODE, keys.STEP], out_keys=[out_key])
        self.bank = bank
        self.starts = starts.long().cpu()
        self.num_samples = num_samples
        self.out_key = out_key
        self.generator = _make_generator(seed, generator)
        self._m, self._M = (M if num_samples is None else num_samples), M
        self._rows = bank.chunks.view(-1, *bank.chunks.shape[2:])  # [num_obs * M, H, A], a view of the memmap

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        index = self.starts[tensordict.get(keys.EPISODE)] + tensordict.get(keys.STEP)  # flat index of o+
        # TeacherBank.sample's draw (the same randint), gathered with one index_select of rows index * M + pick
        # rather than its two-index advanced indexing and clone (a test pins the equality).
        pick = torch.randint(0, self._m, (index.numel(),), generator=self.generator)
        tensordict.set(self.out_key, self._rows.index_select(0, index * self._M + pick))
        return tensordict

    def __repr__(self) -> str:
        return f"{type(self).__name__}(bank={self.bank.path.name}, num_samples={self.num_samples})"


class TrainingReplayBuffer(ReplayBuffer):
    """The :class:`~torchrl.data.ReplayBuffer` of :func:`make_training_buffer`, with its generators exposed.

    Every batch is determined by :attr:`generators`: ``"sampler"`` (the
    :class:`~rfd_torchrl.data.handoff.HandoffIndexSampler`'s: ``d``, ``e``, ``t``) and,
    with a bank, ``"teacher"`` (the :class:`TeacherChunkTransform`'s: which bank
    chunk). :meth:`rng_state` / :meth:`set_rng_state` save and restore them for a
    checkpoint (the storage, the demonstrations, is not part of it).

    Example (a restored state gives the same next batch):
        >>> acts = torch.arange(6.0)[:, None]
        >>> demos = Demonstrations.from_episodes([TensorDict({"observation": 10 + acts, "action": acts}, [6])])
        >>> rb = make_training_buffer(demos, horizon=3, delays=DelayDistribution.uniform(2), batch_size=4, seed=0)
        >>> state = rb.rng_state()
        >>> first = rb.sample()
        >>> rb.set_rng_state(state)
        >>> list(state), bool((rb.sample() == first).all())
        (['sampler'], True)
    """

    @property
    def generators(self) -> dict[str, torch.Generator]:
        """The generators whose states determine the next batches, by name."""
        gens = {"sampler": self.sampler.generator}
        for t in self._transform.modules():
            if isinstance(t, TeacherChunkTransform):
                gens["teacher"] = t.generator
        return gens

    def rng_state(self) -> dict[str, Tensor]:
        """The generators' states (``torch.Generator.get_state``), by name."""
        return {name: g.get_state() for name, g in self.generators.items()}

    def set_rng_state(self, state: dict[str, Tensor]) -> None:
        """Restores states saved by :meth:`rng_state` (the same names)."""
        gens = self.generators
        if not isinstance(state, dict) or set(state) != set(gens):
            got = sorted(state) if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"rng state must hold exactly the generators {sorted(gens)}, got {got}")
        for name, g in gens.items():
            g.set_state(state[name])


def make_training_buffer(
    demos: Demonstrations,
    *,
    horizon: int,
    batch_size: int,
    delays: DelayDistribution | None = None,
    weights: Tensor | None = None,
    bank: TeacherBank | None = None,
    bank_samples: int | None = None,
    seed: int = 0,
    obs_key: NestedKey | None = None,
    cut_key: NestedKey | None = None,
    s: int | None = None,
) -> TrainingReplayBuffer:
    """The replay buffer of a training stage: base-policy batches, handoff tuples, or those with teacher chunks.

    =====================================  ==============================================================
    arguments                              each ``rb.sample()``
    =====================================  ==============================================================
    ``delays=None``                        base-policy batches ``(o_t, a_{t:t+H}, action_is_pad)`` at
                                           the root keys, ``(e, t)`` drawn as a ``d = 0`` handoff
    ``delays=law``                         handoff tuples (:class:`DemoWindowStorage`'s table), ``d ~ law``
    ``delays=law, bank=b``                 the above plus ``TEACHER_CHUNK = b.sample(starts[e] + t,
                                           generator=Generator().manual_seed(seed + 1), num_samples=bank_samples)``
    =====================================  ==============================================================

    ``(e, t)`` is drawn with probability proportional to ``weights[starts[e] + t]`` (the
    weight of ``o+``, one per stored step; ``None``: uniform) among the valid pairs of the
    drawn ``d`` (``d = 0`` for base batches; :class:`~rfd_torchrl.data.handoff.HandoffIndexSampler`).
    The sampler's generator is seeded with ``seed`` and the teacher's with ``seed + 1``;
    both are exposed as :attr:`TrainingReplayBuffer.generators` for checkpoints. A bank
    with ``delays=None`` attaches ``B_V`` at ``o_t``. ``rb.storage.at(e, t, d)``
    (:meth:`DemoWindowStorage.at`) gives the batch at chosen handoffs.

    Args:
        demos: the demonstration set.

    Keyword Args:
        horizon: chunk length ``H`` (``> d_max``).
        batch_size: examples per :meth:`~torchrl.data.ReplayBuffer.sample`.
        delays: the law of ``d`` for handoff tuples; ``None`` gives base-policy batches.
        weights: optional non-negative ``[num_steps]`` weights of ``o+``
            (e.g. :func:`~rfd_torchrl.data.weights.event_window_weights`).
        bank: a teacher bank at every stored step ``[num_steps, M, H, A]``, or ``None``.
        bank_samples: draw among the first ``m`` bank chunks only (needs ``bank``).
        seed: seed of the sampler (``seed``) and of the teacher draws (``seed + 1``).
        obs_key: the observation entry to serve (default ``demos.obs_keys[0]``).
        cut_key: base batches only: chunks end at the steps this flag marks
            (:class:`DemoWindowStorage`).
        s: actions executed per chunk; when given, the chunk geometry ``d_max <= s``,
            ``s + d_max <= H`` is checked (:func:`~rfd_torchrl.utils.checks.check_chunk_geometry`).
            It does not change the batches.

    Example:
        >>> acts = torch.arange(6.0)[:, None]                 # one 6-step episode, a_t = t, o_t = 10 + t
        >>> demos = Demonstrations.from_episodes([TensorDict({"observation": 10 + acts, "action": acts}, [6])])
        >>> rb = make_training_buffer(demos, horizon=3, delays=DelayDistribution.uniform(2), batch_size=4, seed=0)
        >>> td = rb.sample()
        >>> bool((td["handoff", "obs_minus"][:, 0] == 10 + td["step"] - td["handoff", "delay"]).all())
        True
        >>> bool((rb.storage.at(td["episode"], td["step"], td["handoff", "delay"]) == td).all())
        True
        >>> base = make_training_buffer(demos, horizon=3, batch_size=2, seed=0).sample()
        >>> base["observation"][:, 0].tolist() == (10 + base["step"]).tolist()
        True
        >>> make_training_buffer(demos, horizon=3, batch_size=2, delays=DelayDistribution.uniform(2), s=2)
        Traceback (most recent call last):
        ...
        ValueError: need s + d_max <= H (the executed segment d:d+s inside the chunk), got H=3, s=2, d_max=2 (make_training_buffer); use a longer chunk or a smaller s or d_max
    """
    if not isinstance(demos, Demonstrations):
        raise TypeError(f"demos must be a Demonstrations set, got {type(demos).__name__}")
    horizon = check_int("horizon", horizon, 1)
    batch_size = check_int("batch_size", batch_size, 1)
    seed = check_int("seed", seed, 0)
    if delays is not None and not isinstance(delays, DelayDistribution):
        raise TypeError(f"delays must be a DelayDistribution or None (base-policy batches), got "
                        f"{type(delays).__name__}")
    if bank_samples is not None and bank is None:
        raise ValueError(f"bank_samples={bank_samples!r} needs a teacher bank (bank=None)")
    base = delays is None
    law = DelayDistribution.fixed(0) if base else delays
    if s is not None:
        check_chunk_geometry(horizon, s, law.max, what="make_training_buffer")
    sampler = HandoffIndexSampler(demos.starts, demos.lengths, horizon=horizon, delays=law, seed=seed, weights=weights)
    storage = DemoWindowStorage(demos, horizon=horizon, d_max=sampler.d_max, base=base, obs_key=obs_key,
                                cut_key=cut_key)
    transforms = []
    if bank is not None:
        if not isinstance(bank, TeacherBank):
            raise TypeError(f"bank must be a TeacherBank, got {type(bank).__name__}")
        shape = tuple(bank.chunks.shape)
        if shape[0] != demos.num_steps or shape[2:] != (horizon, demos.action_dim):
            raise ValueError(f"the bank must hold [num_steps={demos.num_steps}, M, H={horizon}, A={demos.action_dim}] "
                             f"chunks (one row per stored step), got {list(shape)}")
        transforms.append(TeacherChunkTransform(bank, demos.starts, seed=seed + 1, num_samples=bank_samples))
    transform = Compose(*transforms) if transforms else None
    return TrainingReplayBuffer(storage=storage, sampler=sampler, transform=transform, batch_size=batch_size)
