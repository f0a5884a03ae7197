"""Demonstrations recorded at control rate, stored episode by episode in a replay buffer.

A demonstration set is a flat sequence of per-step entries (one per executed control
step) kept in a TorchRL :class:`~torchrl.data.ReplayBuffer`, with
:class:`~torchrl.data.LazyMemmapStorage` when a storage directory is given (a large
set stays on disk, pages are read on demand) and
:class:`~torchrl.data.LazyTensorStorage` otherwise. Episodes are stored contiguously:
episode ``e`` occupies flat indices ``starts[e] .. starts[e] + lengths[e] - 1``, so the
handoff sampler (:class:`~rfd_torchrl.data.handoff.HandoffIndexSampler`) locates any ``(episode, t)`` in O(1).

Each step ``t`` of an episode holds the observation ``o_t`` seen before acting, the
action ``a_t`` executed from it, the episode id (:data:`~rfd_torchrl.keys.EPISODE`) and the step index
within the episode (:data:`~rfd_torchrl.keys.STEP`), plus any extra per-step entries (e.g. ``"success"``).
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import uuid
from pathlib import Path
from typing import Any, Callable, Sequence

import torch
from tensordict import MemoryMappedTensor, TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer, TensorStorage
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp

from rfd_torchrl import keys
from rfd_torchrl.utils.checks import check_int
from rfd_torchrl.utils.io import atomic_save, atomic_write_json

__all__ = ["EPISODE", "STEP", "Demonstrations", "record_demonstrations"]

#: Aliases of :data:`rfd_torchrl.keys.EPISODE` (per-step episode id, long, ``0 .. num_episodes - 1`` in storage
#: order) and :data:`rfd_torchrl.keys.STEP` (per-step index within its episode), kept for
#: :mod:`rfd_torchrl.data.lerobot`; new code uses ``keys.EPISODE`` / ``keys.STEP``.
EPISODE = keys.EPISODE
STEP = keys.STEP

_FORMAT = "rfd_torchrl.demonstrations/1"


def _key_to_json(key: NestedKey):
    return key if isinstance(key, str) else list(key)


def _key_from_json(key) -> NestedKey:
    return key if isinstance(key, str) else tuple(key)


def _norm_key(key: NestedKey) -> NestedKey:
    if isinstance(key, str):
        return key
    key = tuple(key)
    return key[0] if len(key) == 1 else key


def _as_key_tuple(keys_: NestedKey | Sequence[NestedKey], name: str) -> tuple[NestedKey, ...]:
    """A str or tuple is one (nested) key; a list holds several."""
    if isinstance(keys_, (str, tuple)):
        keys_ = [keys_]
    out = tuple(_norm_key(k) for k in keys_)
    if not out:
        raise ValueError(f"{name} must name at least one key, got {keys_!r}")
    return out


def _make_buffer(max_size: int, storage_dir: str | os.PathLike | None) -> ReplayBuffer:
    if storage_dir is None:
        storage = LazyTensorStorage(max_size)
    else:
        storage_dir = Path(storage_dir)
        if storage_dir.exists() and any(storage_dir.iterdir()):
            raise ValueError(f"storage_dir must be empty or absent (it would be overwritten), got {str(storage_dir)!r}")
        storage_dir.mkdir(parents=True, exist_ok=True)
        storage = LazyMemmapStorage(max_size, scratch_dir=storage_dir)
    return ReplayBuffer(storage=storage)


class Demonstrations:
    """A demonstration set: per-step entries in a replay buffer plus episode index tensors.

    Episode ``e`` is the flat slice ``data[starts[e] : starts[e] + lengths[e]]``; entry
    ``t`` of it holds ``o_t`` (under each of ``obs_keys``), the executed ``a_t`` (under
    ``action_key``, ``[A]``), ``keys.EPISODE = e`` and ``keys.STEP = t``. The set is
    read-only once built. Build it with :func:`record_demonstrations`,
    :meth:`from_episodes` or :meth:`load`.

    Args:
        buffer: a replay buffer whose storage holds the ``sum(lengths)`` steps, episodes
            contiguous and in order.
        starts, lengths: ``[E]`` long tensors (``starts[0] = 0``,
            ``starts[e + 1] = starts[e] + lengths[e]``, ``lengths >= 1``).

    Keyword Args:
        obs_keys: recorded observation key(s): one (nested) key or a list of keys
            (default ``keys.OBSERVATION``).
        action_key: recorded action key (default ``keys.ACTION``).
        metadata: JSON-serialisable facts about the set (seed, source, ...).

    Example:
        >>> eps = [TensorDict({"observation": torch.randn(n, 3), "action": torch.randn(n, 2)}, [n])
        ...        for n in (4, 2)]
        >>> demos = Demonstrations.from_episodes(eps, metadata={"seed": 0})
        >>> demos.num_episodes, demos.num_steps, demos.lengths.tolist(), demos.starts.tolist()
        (2, 6, [4, 2], [0, 4])
        >>> demos.episode(1)["step"].tolist(), demos.episode(1)["episode"].tolist()
        ([0, 1], [1, 1])
    """

    def __init__(
        self,
        buffer: ReplayBuffer,
        starts: Tensor,
        lengths: Tensor,
        *,
        obs_keys: NestedKey | Sequence[NestedKey] = keys.OBSERVATION,
        action_key: NestedKey = keys.ACTION,
        metadata: dict[str, Any] | None = None,
    ):
        starts = torch.as_tensor(starts)
        lengths = torch.as_tensor(lengths)
        if starts.dim() != 1 or lengths.shape != starts.shape or starts.numel() < 1:
            raise ValueError(
                f"starts and lengths must be non-empty vectors of equal length, got shapes "
                f"{tuple(starts.shape)} and {tuple(lengths.shape)}"
            )
        if starts.is_floating_point() or lengths.is_floating_point():
            raise ValueError(f"starts and lengths must be integer tensors, got {starts.dtype} and {lengths.dtype}")
        starts, lengths = starts.long().cpu(), lengths.long().cpu()
        if (lengths < 1).any():
            raise ValueError(f"every episode needs at least one step, got lengths {lengths.tolist()}")
        expected = torch.cat([lengths.new_zeros(1), lengths.cumsum(0)[:-1]])
        if not torch.equal(starts, expected):
            raise ValueError(
                f"episodes must be stored contiguously in order: starts should be {expected.tolist()}, got {starts.tolist()}"
            )
        num_steps = int(lengths.sum())
        if len(buffer) != num_steps:
            raise ValueError(f"buffer holds {len(buffer)} steps but the episode lengths sum to {num_steps}")
        self.buffer = buffer
        self.starts = starts
        self.lengths = lengths
        self.obs_keys = _as_key_tuple(obs_keys, "obs_keys")
        self.action_key = _norm_key(action_key)
        self.metadata = dict(metadata or {})
        self._data = buffer.storage[:num_steps]
        present = set(self._data.keys(include_nested=True))
        for key in (*self.obs_keys, self.action_key, keys.EPISODE, keys.STEP):
            if key not in present:
                raise KeyError(f"the stored steps have no entry {key!r}; they hold {sorted(map(str, present))}")
        if self._data.get(self.action_key).dim() != 2:
            raise ValueError(
                f"actions must be stored as [num_steps, A], got shape {tuple(self._data.get(self.action_key).shape)}"
            )
        self._source_dir: Path | None = None

    # -- views ------------------------------------------------------------------------
    @property
    def data(self) -> TensorDictBase:
        """All stored steps ``[num_steps]`` (memmap-backed when the storage is on disk)."""
        return self._data

    @property
    def actions(self) -> Tensor:
        """The executed actions ``[num_steps, A]`` in storage order."""
        return self._data.get(self.action_key)

    @property
    def ends(self) -> Tensor:
        """One past the last flat index of each episode ``[E]`` (``starts + lengths``)."""
        return self.starts + self.lengths

    @property
    def num_episodes(self) -> int:
        """Number of episodes ``E``."""
        return self.starts.numel()

    @property
    def num_steps(self) -> int:
        """Total number of stored control steps."""
        return int(self.lengths.sum())

    @property
    def action_dim(self) -> int:
        """Action dimension ``A``."""
        return self.actions.shape[-1]

    @property
    def is_memmap(self) -> bool:
        """``True`` when the steps live in memory-mapped files (on disk)."""
        leaves = list(self._data.values(include_nested=True, leaves_only=True))
        return bool(leaves) and all(isinstance(v, MemoryMappedTensor) for v in leaves)

    def episode(self, e: int) -> TensorDictBase:
        """The steps of episode ``e`` ``[lengths[e]]`` (a view, not a copy)."""
        if not -self.num_episodes <= int(e) < self.num_episodes:
            raise IndexError(f"episode index {e!r} out of range for {self.num_episodes} episodes")
        e = int(e) % self.num_episodes
        start = int(self.starts[e])
        return self._data[start : start + int(self.lengths[e])]

    def __len__(self) -> int:
        return self.num_steps

    def __repr__(self) -> str:
        return (
            f"Demonstrations(episodes={self.num_episodes}, steps={self.num_steps}, action_dim={self.action_dim}, "
            f"obs_keys={list(self.obs_keys)}, memmap={self.is_memmap})"
        )

    # -- constructors -----------------------------------------------------------------
    @classmethod
    def from_episodes(
        cls,
        episodes: Sequence[TensorDictBase],
        *,
        storage_dir: str | os.PathLike | None = None,
        obs_keys: NestedKey | Sequence[NestedKey] = keys.OBSERVATION,
        action_key: NestedKey = keys.ACTION,
        metadata: dict[str, Any] | None = None,
    ) -> "Demonstrations":
        """Builds a set from a list of episodes, each a tensordict of batch ``[T_i]``.

        Every episode must hold the same entries, among them ``obs_keys`` and
        ``action_key`` (``[T_i, A]``); ``keys.EPISODE`` and ``keys.STEP`` are (re)written.
        With ``storage_dir`` the steps go to memmap files there (the directory must be
        empty or absent), otherwise to RAM.

        Example:
            >>> ep = TensorDict({"observation": torch.zeros(3, 1), "action": torch.ones(3, 2)}, [3])
            >>> Demonstrations.from_episodes([ep, ep]).actions.shape
            torch.Size([6, 2])
        """
        episodes = list(episodes)
        if not episodes:
            raise ValueError("need at least one episode, got an empty list")
        rows = []
        for e, ep in enumerate(episodes):
            if not isinstance(ep, TensorDictBase) or ep.batch_dims != 1 or ep.shape[0] < 1:
                raise ValueError(
                    f"episode {e} must be a tensordict with batch size [T >= 1], got "
                    f"{type(ep).__name__} with batch size {getattr(ep, 'batch_size', None)}"
                )
            n = ep.shape[0]
            ep = ep.clone(recurse=False)
            ep.set(keys.EPISODE, torch.full((n,), e, dtype=torch.long))
            ep.set(keys.STEP, torch.arange(n))
            rows.append(ep)
        try:
            flat = torch.cat(rows, 0)
        except Exception as err:  # keys or shapes differ between episodes
            raise ValueError(f"episodes must hold the same entries with the same per-step shapes: {err}") from err
        lengths = torch.tensor([ep.shape[0] for ep in rows])
        buffer = _make_buffer(flat.shape[0], storage_dir)
        buffer.extend(flat)
        starts = torch.cat([lengths.new_zeros(1), lengths.cumsum(0)[:-1]])
        return cls(buffer, starts, lengths, obs_keys=obs_keys, action_key=action_key, metadata=metadata)

    # -- persistence ------------------------------------------------------------------
    def save(self, path: str | os.PathLike, *, overwrite: bool = False) -> Path:
        """Writes the set to directory ``path`` atomically; returns ``path``.

        Layout: ``data/`` (the steps as a memmap tensordict), ``index.pt`` (``starts``,
        ``lengths``) and ``meta.json`` (keys and :attr:`metadata`). Everything is written
        into a temporary sibling directory that is renamed onto ``path`` at the end, so
        ``path`` holds either a complete set or nothing of this call.

        Example:
            >>> import tempfile, pathlib
            >>> ep = TensorDict({"observation": torch.zeros(3, 1), "action": torch.ones(3, 2)}, [3])
            >>> path = pathlib.Path(tempfile.mkdtemp()) / "demos"
            >>> _ = Demonstrations.from_episodes([ep], metadata={"seed": 7}).save(path)
            >>> back = Demonstrations.load(path)
            >>> back.metadata["seed"], back.is_memmap, back.lengths.tolist()
            (7, True, [3])
        """
        path = Path(path)
        if self._source_dir is not None and path.resolve() == self._source_dir.resolve():
            raise ValueError(f"cannot save a set onto the directory it is loaded from: {str(path)!r}")
        if path.exists() and not overwrite:
            raise FileExistsError(f"{str(path)!r} already exists; pass overwrite=True to replace it")
        meta = {
            "format": _FORMAT,
            "obs_keys": [_key_to_json(k) for k in self.obs_keys],
            "action_key": _key_to_json(self.action_key),
            "num_episodes": self.num_episodes,
            "num_steps": self.num_steps,
            "metadata": self.metadata,
        }
        json.dumps(meta)  # fail before writing anything if the metadata is not JSON
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp"))
        try:
            self._data.memmap(prefix=tmp / "data", copy_existing=True)
            atomic_save(tmp / "index.pt", {"starts": self.starts, "lengths": self.lengths})
            atomic_write_json(tmp / "meta.json", meta)
            old = None
            if path.exists():
                old = path.with_name(f".{path.name}.old-{uuid.uuid4().hex}")
                os.replace(path, old)
            os.replace(tmp, path)
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Demonstrations":
        """Opens a set written by :meth:`save`; the steps stay memory-mapped on disk."""
        path = Path(path)
        meta_path = path / "meta.json"
        if not meta_path.is_file():
            raise FileNotFoundError(f"no demonstration set at {str(path)!r} (missing meta.json)")
        meta = json.loads(meta_path.read_text())
        if meta.get("format") != _FORMAT:
            raise ValueError(f"unknown demonstration format {meta.get('format')!r} at {str(path)!r}; expected {_FORMAT!r}")
        index = torch.load(path / "index.pt")
        data = TensorDict.load_memmap(path / "data")
        buffer = ReplayBuffer(storage=TensorStorage(data))
        demos = cls(
            buffer,
            index["starts"],
            index["lengths"],
            obs_keys=[_key_from_json(k) for k in meta["obs_keys"]],
            action_key=_key_from_json(meta["action_key"]),
            metadata=meta["metadata"],
        )
        demos._source_dir = path
        return demos


# ------------------------------------------------------------------------------------
def _done_mask(env: EnvBase, next_td: TensorDictBase, n: int) -> Tensor:
    done = torch.zeros(n, dtype=torch.bool)
    for key in env.done_keys:
        value = next_td.get(key, None)
        if value is not None:
            done |= value.reshape(n, -1).any(-1).cpu()
    return done


def record_demonstrations(
    env: EnvBase,
    policy: Callable[[TensorDictBase], TensorDictBase],
    num_episodes: int,
    *,
    max_steps: int,
    storage_dir: str | os.PathLike | None = None,
    obs_keys: NestedKey | Sequence[NestedKey] = keys.OBSERVATION,
    action_key: NestedKey = keys.ACTION,
    extra_keys: Sequence[NestedKey] = (),
    seed: int | None = None,
    progress: bool = True,
) -> Demonstrations:
    """Runs a demonstrator in a batched env at control rate and stores whole episodes.

    Each call of ``env.step`` is one control step: for every env ``i`` the recorder
    stores ``o_t`` (each of ``obs_keys``, read before the step), the action ``a_t`` the
    policy wrote (``action_key``), and each of ``extra_keys`` (read from the step's
    ``"next"`` entries when present there, e.g. ``"success"``, else from the root).
    An env whose episode ends (any done key, or ``max_steps`` steps taken: a truncation)
    is reset on its own (partial reset through ``"_reset"``) while the others go on, so
    episodes of different lengths are collected without waste. Finished episodes are
    written to the buffer as whole contiguous blocks in the order they finish (ties by
    env index); the first ``num_episodes`` are kept.

    Args:
        env: a TorchRL env with ``batch_size [N]`` (root done keys).
        policy: a callable (e.g. ``TensorDictModule``) writing ``action_key`` into the
            tensordict it is given.
        num_episodes: number of episodes to keep (``>= 1``).

    Keyword Args:
        max_steps: episode length cap (``>= 1``); capped episodes are listed in
            ``metadata["truncated_episodes"]``.
        storage_dir: memmap storage directory (empty or absent); ``None`` keeps the
            steps in RAM.
        obs_keys, action_key, extra_keys: the per-step entries to store.
        seed: when given, ``env.set_seed(seed)`` and the torch RNG is seeded inside a
            forked RNG state (the caller's global state is untouched). Stored in
            ``metadata["seed"]``.
        progress: shows a progress bar over episodes.

    Example:
        >>> from torchrl.data import Composite, Unbounded
        >>> class Walk(EnvBase):  # env i's episodes last i + 2 steps; o_t = t
        ...     def __init__(self, n):
        ...         super().__init__(batch_size=[n])
        ...         self.observation_spec = Composite(observation=Unbounded((n, 1)), shape=(n,))
        ...         self.action_spec, self.reward_spec = Unbounded((n, 1)), Unbounded((n, 1))
        ...         self.t = torch.zeros(n, 1)
        ...     def _reset(self, td):
        ...         reset = td is None or "_reset" not in td.keys()
        ...         self.t = self.t * 0 if reset else torch.where(td.get("_reset"), 0.0, self.t)
        ...         return TensorDict({"observation": self.t.clone()}, self.batch_size)
        ...     def _step(self, td):
        ...         self.t = self.t + 1
        ...         done = self.t >= torch.arange(2, 2 + self.t.shape[0])[:, None]
        ...         return TensorDict({"observation": self.t.clone(), "reward": td["action"],
        ...                            "done": done, "terminated": done}, self.batch_size)
        ...     def _set_seed(self, seed):
        ...         return seed
        >>> policy = lambda td: td.set("action", td["observation"] + 0.5)
        >>> demos = record_demonstrations(Walk(2), policy, 3, max_steps=10, seed=0, progress=False)
        >>> demos.lengths.tolist(), demos.episode(1)["action"].flatten().tolist()
        ([2, 3, 2], [0.5, 1.5, 2.5])
        >>> demos.metadata["seed"], demos.episode(2)["step"].tolist()
        (0, [0, 1])
    """
    num_episodes, max_steps = check_int("num_episodes", num_episodes, 1), check_int("max_steps", max_steps, 1)
    if len(env.batch_size) != 1:
        raise ValueError(f"env must have a one-dimensional batch size [N], got {tuple(env.batch_size)}")
    if "_reset" not in env.reset_keys:
        raise ValueError(f"env must have root done keys (reset key '_reset'), got reset keys {env.reset_keys}")
    obs_keys = _as_key_tuple(obs_keys, "obs_keys")
    extra_keys = tuple(_norm_key(k) for k in extra_keys)
    n_env = env.batch_size[0]
    reset_shape = env.full_done_spec["done"].shape

    from tqdm.auto import tqdm

    buffer = _make_buffer(num_episodes * max_steps, storage_dir)
    lengths: list[int] = []
    truncated_eps: list[int] = []
    pending: list[list[TensorDictBase]] = [[] for _ in range(n_env)]
    with torch.random.fork_rng(devices=[]), torch.no_grad(), tqdm(
        total=num_episodes, disable=not progress, desc="demonstrations"
    ) as bar:
        if seed is not None:
            torch.manual_seed(seed)
            env.set_seed(seed)
        td = env.reset()
        while len(lengths) < num_episodes:
            td = policy(td)
            td = env.step(td)
            nxt = td.get("next")
            row = TensorDict({}, batch_size=[n_env])
            for key in (*obs_keys, action_key):
                row.set(key, td.get(key))
            for key in extra_keys:
                value = nxt.get(key, None)
                row.set(key, value if value is not None else td.get(key))
            row = row.clone().cpu()  # the env may update its tensors in place
            for i, r in enumerate(row.unbind(0)):
                pending[i].append(r)
            done = _done_mask(env, nxt, n_env)
            capped = torch.tensor([len(p) >= max_steps for p in pending]) & ~done
            ended = done | capped
            for i in torch.nonzero(ended).flatten().tolist():
                if len(lengths) < num_episodes:
                    ep = torch.stack(pending[i], 0)
                    e = len(lengths)
                    ep.set(keys.EPISODE, torch.full((ep.shape[0],), e, dtype=torch.long))
                    ep.set(keys.STEP, torch.arange(ep.shape[0]))
                    buffer.extend(ep)
                    lengths.append(ep.shape[0])
                    if bool(capped[i]):
                        truncated_eps.append(e)
                    bar.update(1)
                pending[i] = []
            td = step_mdp(td)
            if ended.any() and len(lengths) < num_episodes:
                td.set("_reset", ended.to(td.device).reshape(reset_shape))
                td = env.reset(td, select_reset_only=True)
                td.pop("_reset", None)
    lengths_t = torch.tensor(lengths)
    starts = torch.cat([lengths_t.new_zeros(1), lengths_t.cumsum(0)[:-1]])
    metadata = {
        "seed": seed,
        "num_envs": int(n_env),
        "max_steps": max_steps,
        "truncated_episodes": truncated_eps,
        "source": "record_demonstrations",
    }
    return Demonstrations(buffer, starts, lengths_t, obs_keys=list(obs_keys), action_key=action_key, metadata=metadata)
