"""Closed-loop evaluation of an actor through the delay transform (paper Sec. 4.2).

:func:`evaluate` builds one batch of ``E`` control-rate envs seeded with ``seed``, wraps
it in a :class:`~rfd_torchrl.envs.delay.DelayTransform` at delay ``d`` (also seeded with
``seed``) and TorchRL's :class:`~torchrl.envs.transforms.RewardSum`, and collects
macro-steps with TorchRL's :class:`~torchrl.collectors.Collector` until every env has
finished exactly one episode (later episodes of an env are ignored). That collection
path is :class:`DelayedRollout`, shared with the rollout states of the distribution
alignment (:func:`rfd_torchrl.eval.alignment.rollout_states`). Because the envs draw
their initial states and event sequences from their own seeded generator at reset,
every method, every delay and the synchronous reference (``d = 0``, an actor reading
:data:`keys.OBS_PLUS`) face the same initial states and events.

Reported per run (:class:`EvalResult`): success rate (an episode succeeds if
``"success"`` fired at any executed step) with its 95% Wilson interval, mean return
(the episode's sum of rewards over the env's ``reward_keys``), mean episode length in
control steps, seam statistics per handoff (the ``("info", "seam")`` summed over a
macro-step, i.e. the jump at the switch: mean, max, violation rate from
``("info", "seam_violation")``; ``None``, "not measured", for an env without the entry,
never a 0.0 that would read as a perfectly smooth run) and counts of every other
``("info", *)`` entry, summed over the first episodes, plus the number of handoffs whose window between ``o-`` and
``o+`` saw a boolean info entry fire (``"handoff/window/<name>"``, e.g. hazards that
appeared after inference started: reactions no proposer could foresee).
"""
from __future__ import annotations

import inspect
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, RewardSum, TransformedEnv
from tqdm.auto import tqdm

from rfd_torchrl import keys
from rfd_torchrl.envs.delay import EXECUTED_STEPS, DelayTransform
from rfd_torchrl.envs.delay_strategies import DelayStrategy
from rfd_torchrl.eval.stats import wilson_interval
from rfd_torchrl.eval.waves import WaveSeeds, episode_waves, wave_seed
from rfd_torchrl.utils.checks import check_int
from rfd_torchrl.utils.distributed import World, gather_objects, world
from rfd_torchrl.utils.io import atomic_save

__all__ = ["EvalResult", "EpisodeTally", "DelayedRollout", "episode_waves", "evaluate", "live_only", "summarize_episodes", "wave_seed", "WaveSeeds"]

SEAM, SEAM_VIOLATION = ("info", "seam"), ("info", "seam_violation")


@dataclass
class EvalResult:
    """Summary of :func:`evaluate` (per-episode tensors in ``per_episode``).

    ``success_ci`` is the 95% Wilson interval of ``success_rate``; two methods evaluated
    with the same ``seed`` share their episodes, so compare their ``per_episode["success"]``
    pairwise (:func:`~rfd_torchrl.eval.stats.compare_success`). ``seam_mean`` and
    ``seam_max`` are ``None`` (not measured) when the env has no ``("info", "seam")``
    entry, ``seam_violation_rate`` when it has no ``("info", "seam_violation")``; their
    per-episode tensors are then absent from ``per_episode``.

    Example:
        >>> r = EvalResult(episodes=2, delay="3", success_rate=0.5, success_ci=(0.09, 0.91), mean_return=1.0,
        ...                mean_length=40.0, seam_mean=0.1, seam_max=0.2, seam_violation_rate=0.0, event_counts={},
        ...                unfinished=0, per_episode={"success": torch.tensor([True, False])})
        >>> r.as_dict()["per_episode"]
        {'success': [True, False]}
    """

    episodes: int
    delay: str
    success_rate: float
    success_ci: tuple[float, float]
    mean_return: float
    mean_length: float
    seam_mean: float | None
    seam_max: float | None
    seam_violation_rate: float | None
    event_counts: dict[str, float]
    unfinished: int
    per_episode: dict[str, torch.Tensor] = field(repr=False)

    def as_dict(self) -> dict:
        """A plain dict (per-episode tensors as lists)."""
        out = asdict(self)
        out["per_episode"] = {k: v.tolist() for k, v in self.per_episode.items()}
        return out


def _flat(value: torch.Tensor, n: int) -> torch.Tensor:
    return value.reshape(n, -1)


class DelayedRollout:
    """``E`` control-rate envs behind the delay transform, collected one macro-step at a time.

    The one collection path of the package (closed-loop evaluation, :func:`evaluate`,
    and the rollout states of the distribution alignment): the base env (``E`` envs,
    seeded with ``seed``) is wrapped in a :class:`~rfd_torchrl.envs.delay.DelayTransform`
    at delay ``d`` (seeded with ``seed``) and a TorchRL
    :class:`~torchrl.envs.transforms.RewardSum` over the env's ``reward_keys``; the
    actor runs through TorchRL's :class:`~torchrl.collectors.Collector`, which resets
    finished envs on its own. One collected batch is one macro-step (a handoff followed
    by the ``s`` executed actions, the paper's execution timeline, Sec. 2).

    Args:
        env: a control-rate env with ``batch_size [num_envs]``, or a factory
            ``num_envs -> env``. A factory that takes a ``slice_transform`` keyword
            (:meth:`~rfd_torchrl.tasks.Task.eval_env`, e.g.
            ``functools.partial(task.eval_env, seed=seed)``) gets the delay transform
            that way and returns the env with it inside: with
            :func:`~rfd_torchrl.envs.parallel.sharded_env` each worker then runs the ``s``
            control steps of a macro-step on its own, one exchange per handoff instead of
            ``s``, with the same delays per env as in one process
            (``DelayTransform(shard=...)``).

    Keyword Args:
        num_envs: ``E``.
        delay, s, H: passed to the :class:`DelayTransform` (a constant ``d`` or a
            :class:`~rfd_torchrl.envs.delay_strategies.DelayStrategy`).
        seed: seeds the env and the transform's delay generator.
        transform_kwargs: extra :class:`DelayTransform` keyword arguments.
        reset_finished: ``True`` (default): the collector resets an env whose episode
            ended, as TorchRL's collectors do. ``False``: every env plays one episode;
            an ended env is not reset again, and the actor must stop stepping it
            (:func:`live_only` with ``freeze=True``, as :func:`evaluate` does). A reset
            of a robosuite simulator costs about 0.23 s and LIBERO's about 3 s, for an
            episode that would never be scored.

    Example:
        >>> from rfd_torchrl.tasks.embedded import EmbeddedEnv, EmbeddedEnvConfig
        >>> make = lambda n: EmbeddedEnv(EmbeddedEnvConfig(max_steps=4), num_envs=n)  # truncated after 4 steps
        >>> rollout = DelayedRollout(make, num_envs=2, delay=1, s=2, H=4)
        >>> still = lambda td: td.set(keys.ACTION_CHUNK, torch.zeros(2, 4, 2))
        >>> [rollout.done(nxt).tolist() for nxt in rollout.steps(still, max_macro_steps=2)]
        [[False, False], [True, True]]
    """

    def __init__(
        self,
        env: EnvBase | Callable[[int], EnvBase],
        *,
        num_envs: int,
        delay: int | DelayStrategy,
        s: int,
        H: int,
        seed: int = 0,
        transform_kwargs: dict | None = None,
        reset_finished: bool = True,
    ):
        check_int("num_envs", num_envs)
        delay_slice = _DelaySlice(delay, s=s, H=H, seed=seed, kwargs=dict(transform_kwargs or {}))
        self._owns_env = not isinstance(env, EnvBase)
        inside = self._owns_env and _takes_slice_transform(env)
        if not self._owns_env:
            base = env
        else:
            base = env(num_envs, slice_transform=delay_slice) if inside else env(num_envs)
        if not isinstance(base, EnvBase):
            raise TypeError(f"env must be an EnvBase or a factory returning one, got {base!r}")
        if tuple(base.batch_size) != (num_envs,):
            raise ValueError(f"the env batch must be [num_envs]=[{num_envs}], got {tuple(base.batch_size)}")
        base.set_seed(seed)
        self.num_envs = num_envs
        wrapper = TransformedEnv if reset_finished else _OneEpisodePerEnv
        returns = RewardSum(in_keys=list(base.reward_keys))
        if inside:  # the factory put the delay transform into its env (into every worker's slice)
            self.env = wrapper(base, returns)
        else:
            self.env = wrapper(base, delay_slice(0, num_envs))  # shard (0, E): the whole batch's draws
            self.env.append_transform(returns)
        #: Where the episode returns accumulate (one per reward key).
        self.return_keys = list(returns.out_keys)
        #: The env's done entries (an episode ends when any of them is set).
        self.done_keys = list(self.env.done_keys)

    def steps(self, actor: Callable[[TensorDictBase], TensorDictBase], *, max_macro_steps: int
              ) -> Iterator[TensorDictBase]:
        """The ``"next"`` entries ``[E]`` of each macro-step, for at most ``max_macro_steps`` macro-steps.

        ``actor`` writes :data:`keys.ACTION_CHUNK` ``[E, H, A]`` from the handoff entries; it
        is called once per macro-step (an actor without ``out_keys`` also once on the reset
        state, for TorchRL to find its outputs). The collector is shut down when the
        iterator ends or is closed.
        """
        return self._collect(actor, check_int("max_macro_steps", max_macro_steps))

    def _collect(self, actor, max_macro_steps: int) -> Iterator[TensorDictBase]:
        # The actor is used as given (it maps handoff tensordicts to chunks; the delay transform keeps the
        # state between handoffs): no auto-wrapping, no policy transforms. Without preallocated buffers
        # the collector takes an actor's out_keys as they are instead of calling it once on the reset
        # state to find them, so the actor's first call (and first noise draw) is the first handoff.
        collector = Collector(self.env, actor, frames_per_batch=self.num_envs, total_frames=-1, trust_policy=True,
                              auto_register_policy_transforms=False, use_buffers=False)
        try:
            for step, batch in enumerate(collector):
                yield batch.get("next").reshape(self.num_envs)
                if step + 1 >= max_macro_steps:
                    return
        finally:
            collector.shutdown()

    def close(self) -> None:
        """Closes the env if this rollout built it from a factory (frees its simulators or worker processes).

        An env given as an instance is left open: it is the caller's. (A plain TorchRL
        ``EnvBase`` reports ``is_closed=True`` from the start, so the flag cannot tell.)
        """
        if self._owns_env:
            self.env.close(raise_if_closed=False)

    def done(self, nxt: TensorDictBase) -> torch.Tensor:
        """``[E]`` bool: the episode ended in this macro-step (any of :attr:`done_keys`)."""
        E = self.num_envs
        return torch.stack([_flat(nxt.get(k), E).any(-1) for k in self.done_keys]).any(0)

    def episode_return(self, nxt: TensorDictBase) -> torch.Tensor:
        """``[E]``: the current episode's return so far (:class:`RewardSum`, summed over the reward keys)."""
        E = self.num_envs
        return torch.stack([_flat(nxt.get(k), E).sum(-1) for k in self.return_keys]).sum(0)


class _DelaySlice:
    """Builds the :class:`DelayTransform` of a :class:`DelayedRollout` for the batch rows ``first ..`` of ``total``.

    A picklable callable (``sharded_env``'s ``slice_transform``, also for spawned workers).
    """

    def __init__(self, delay, *, s: int, H: int, seed: int, kwargs: dict):
        self.delay, self.s, self.H, self.seed, self.kwargs = delay, s, H, seed, kwargs

    def __call__(self, first: int, total: int) -> DelayTransform:
        return DelayTransform(self.delay, s=self.s, H=self.H, seed=self.seed, shard=(first, total), **self.kwargs)


def _takes_slice_transform(factory: Callable) -> bool:
    """Whether ``factory`` accepts a ``slice_transform`` keyword (named, not only through ``**kwargs``)."""
    try:
        return "slice_transform" in inspect.signature(factory).parameters
    except (TypeError, ValueError):  # no signature (some builtins)
        return False


class _OneEpisodePerEnv(TransformedEnv):
    """A ``TransformedEnv`` that does not reset an env whose episode ended (``DelayedRollout(reset_finished=False)``).

    TorchRL's collectors reset ended envs through ``maybe_reset``; here it leaves them as
    they are (still done), and the actor freezes them.
    """

    def maybe_reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict


def live_only(actor: Callable[[TensorDictBase], TensorDictBase], live: Callable[[], torch.Tensor], *,
              freeze: bool = False) -> Callable[[TensorDictBase], TensorDictBase]:
    """Wraps ``actor`` so that it runs on the rows ``live()`` marks (``[E]`` bool) only.

    The wrapped actor gives the other rows zeros in each of the actor's ``out_keys``
    (:data:`keys.ACTION_CHUNK` for an actor without ``out_keys``). While every row is
    live it calls ``actor`` unchanged.

    ``freeze=True`` also writes the mask as TorchRL's partial-step entry ``"_step"``, so
    the next ``env.step`` leaves the other rows alone: the
    :class:`~rfd_torchrl.envs.delay.DelayTransform` executes no action there, and envs that
    honour ``"_step"`` (:class:`~rfd_torchrl.tasks.robomimic.env.RobosuiteEnv`) do not simulate
    them, which is where a simulator's time goes once most episodes of a batch have ended.

    Example:
        >>> from tensordict import TensorDict
        >>> def actor(td):
        ...     return td.set(keys.ACTION_CHUNK, td["observation"][:, None, :].expand(-1, 2, -1) + 1)
        >>> td = TensorDict({"observation": torch.zeros(3, 1)}, [3])
        >>> live_only(actor, lambda: torch.tensor([True, False, True]))(td)[keys.ACTION_CHUNK][:, 0, 0].tolist()
        [1.0, 0.0, 1.0]
    """
    out_keys = list(getattr(actor, "out_keys", None) or [keys.ACTION_CHUNK])

    def run(tensordict: TensorDictBase) -> TensorDictBase:
        mask = live()
        if bool(mask.all()):
            return actor(tensordict)
        if freeze:
            tensordict.set("_step", mask.reshape(tensordict.shape).clone())
        index = mask.nonzero().squeeze(-1)
        if index.numel() == 0:
            out = actor(tensordict[:1].clone())
            for key in out_keys:
                value = out.get(key)
                tensordict.set(key, value.new_zeros((tensordict.shape[0], *value.shape[1:])))
            return tensordict
        sub = actor(tensordict[index].clone())
        for key in out_keys:
            value = sub.get(key)
            full = value.new_zeros((tensordict.shape[0], *value.shape[1:]))
            full[index] = value
            tensordict.set(key, full)
        return tensordict

    run.out_keys = out_keys
    return run


def evaluate(
    env: EnvBase | Callable[[int], EnvBase],
    actor: Callable[[TensorDictBase], TensorDictBase],
    *,
    episodes: int,
    delay: int | DelayStrategy,
    s: int,
    H: int,
    seed: int = 0,
    max_macro_steps: int = 1000,
    progress: bool = True,
    transform_kwargs: dict | None = None,
    skip_finished: bool = True,
    batch_size: int | None = None,
    index_waves: bool = False,
    generators: Sequence[torch.Generator] = (),
    distributed: bool = False,
    wave_dir: str | Path | None = None,
) -> EvalResult:
    """Runs ``actor`` for ``episodes`` episodes at delay ``delay`` and summarises them.

    Args:
        env: a control-rate env with ``batch_size [episodes]`` (or ``[batch_size]``), or a
            factory ``num_envs -> env``; it is seeded here, and an env the factory built is
            closed after its wave. A factory with a ``slice_transform`` parameter
            (``functools.partial(task.eval_env, seed=seed)``) runs the delay transform
            inside its env workers (:class:`DelayedRollout`).
        actor: writes :data:`keys.ACTION_CHUNK` ``[E, H, A]`` from the handoff entries.

    Keyword Args:
        episodes: ``E``, one episode per env of the batch.
        delay, s, H: passed to :class:`~rfd_torchrl.envs.delay.DelayTransform`.
        seed: seeds the env and the transform's delay generator (shared by methods).
        max_macro_steps: stop after this many handoffs; unfinished episodes are
            counted in ``unfinished`` and scored as they stand.
        progress: show a tqdm bar over finished episodes.
        transform_kwargs: extra :class:`DelayTransform` keyword arguments.
        skip_finished: once an env's first episode has ended, the actor skips its row,
            the env does not step it (:func:`live_only` with ``freeze=True``) and the
            collector does not reset it (``DelayedRollout(reset_finished=False)``); the
            scored episodes are the same either way, only faster.
        batch_size: at most this many envs at once (simulators that hold a lot of memory
            each, e.g. robosuite's ~140 MB): the episodes run in consecutive waves of
            ``batch_size`` (the last one smaller), wave ``w`` built from ``env`` (a factory)
            and seeded with :func:`wave_seed` ``(seed, w)``. Waves depend only on
            ``episodes``, ``batch_size`` and ``seed``, so methods stay paired episode by
            episode. ``None`` (default): one wave of ``E`` envs seeded with ``seed``.
        index_waves: wave ``w`` starting at episode ``i`` is built as ``env(n, first_index=i)``
            (the factory takes ``first_index=``), so the waves together are the envs
            ``0 .. E - 1`` of one batch: for envs whose episodes are a fixed list indexed
            by the env (LIBERO's tasks x initial states). ``False``: ``env(n)``.
        generators: the actor's generators (its proposals' noise). Wave 0 draws from
            them as given; every later wave ``w`` first reseeds each with
            :func:`wave_seed` ``(g.initial_seed(), w)`` (:class:`WaveSeeds`). The global torch
            RNG is reseeded likewise at every later wave, with or without ``generators``
            (``wave_seed(torch.initial_seed(), w)``, read when ``evaluate`` is called). A
            wave's outcomes then depend on ``(seed, w)`` and the seeds alone, not on the
            waves run before it: waves may run on other ranks (``distributed``) or be
            reloaded (``wave_dir``) with the same outcomes. A single wave draws exactly as
            without this argument.
        distributed: every rank of the ``torch.distributed`` process group calls
            ``evaluate`` with the same arguments (e.g. under ``torchrun``); wave ``w`` runs on
            rank ``w mod world_size`` (each rank with its own envs, devices and
            ``eval_workers``) and every rank returns the whole result, the waves gathered
            in order. With ``generators`` given, the per-episode outcomes equal one
            process's (the seam statistics, float sums, to rounding). Outside a process group (or with one rank) nothing changes.
        wave_dir: a folder where each finished wave's per-episode outcomes are written
            atomically (``wave-00003.pt``) by the rank that ran it; a wave whose file is
            there is loaded instead of run, so an interrupted evaluation resumes wave by
            wave (the folder must belong to these arguments: a stage's folder).

    The episodes are collected by :class:`DelayedRollout` (TorchRL's ``Collector``);
    the return is the env's own :class:`~torchrl.envs.transforms.RewardSum` at the
    episode's last macro-step and the end of an episode is read from the env's
    ``done_keys``.

    Example:
        >>> from rfd_torchrl import keys
        >>> from rfd_torchrl.tasks.embedded import EmbeddedEnv, EmbeddedEnvConfig
        >>> def still(td):  # zero actions: every episode is truncated at max_steps
        ...     return td.set(keys.ACTION_CHUNK, torch.zeros(*td.batch_size, 4, 2))
        >>> res = evaluate(lambda n: EmbeddedEnv(EmbeddedEnvConfig(max_steps=5), num_envs=n), still,
        ...                episodes=3, delay=1, s=2, H=4, progress=False)
        >>> res.mean_length, res.success_rate, res.seam_max  # the env has seam entries: measured, no jumps
        (5.0, 0.0, 0.0)
    """
    check_int("episodes", episodes)
    check_int("max_macro_steps", max_macro_steps)
    waves = episode_waves(env, episodes, batch_size=batch_size, index_waves=index_waves)
    where = world() if distributed else World()
    seeds = WaveSeeds(generators)
    folder = None if wave_dir is None else Path(wave_dir)
    done: dict[int, tuple[dict[str, torch.Tensor], dict[str, float]]] = {}
    mine = [(w, make, n) for w, make, n in waves if w % where.size == where.rank]
    with tqdm(total=sum(n for _, _, n in mine), disable=not progress or not where.main,
              desc=f"eval d={delay}" + (f" (rank 0 of {where.size})" if where.distributed else "")) as bar:
        for w, make, n in mine:
            file = None if folder is None else folder / f"wave-{w:05d}.pt"
            if file is not None and file.exists():
                done[w] = torch.load(file, weights_only=True)
                bar.update(n)
                continue
            seeds.enter(w)
            done[w] = _run_wave(make, actor, num_envs=n, delay=delay, s=s, H=H, seed=wave_seed(seed, w),
                                max_macro_steps=max_macro_steps, transform_kwargs=transform_kwargs,
                                skip_finished=skip_finished, bar=bar)
            if file is not None:
                atomic_save(file, done[w])
    if where.distributed:
        for part in gather_objects(done):
            done.update(part)
    runs = [done[w] for w, _, _ in waves]
    per_episode = {k: torch.cat([r[0][k] for r in runs]) for k in runs[0][0]}
    events = {k: sum(float(r[1].get(k, 0.0)) for r in runs) for k in dict.fromkeys(k for r in runs for k in r[1])}
    return summarize_episodes(per_episode, events, delay=repr(delay))


def summarize_episodes(per_episode: dict[str, torch.Tensor], events: dict[str, float], *, delay: str) -> EvalResult:
    """The :class:`EvalResult` of per-episode tensors (:meth:`EpisodeTally.per_episode`) and summed event counts.

    Shared by :func:`evaluate` and the real-time runtime
    (:func:`rfd_torchrl.runtime.realtime_evaluate`), so both report the same quantities.

    Example:
        >>> tally = EpisodeTally(2, keys_present=set(), reward_keys=[])
        >>> r = summarize_episodes(tally.per_episode(), {}, delay="2")
        >>> r.episodes, r.success_rate, r.seam_mean
        (2, 0.0, None)
    """
    per_episode = dict(per_episode)
    episodes = int(per_episode["success"].shape[0])
    handoffs, finished = per_episode["handoffs"], per_episode["finished"]
    seam_sum = per_episode.pop("seam_sum", None)  # absent: the env has no seam entry (not measured)
    seam_mean = None if seam_sum is None else float(seam_sum.sum() / handoffs.sum().clamp_min(1))
    seam_max = None if seam_sum is None else float(per_episode["seam_max"].max())
    violation_rate = None
    if "violation_rate" in per_episode:
        violations = per_episode["violation_rate"] * handoffs.clamp_min(1)
        violation_rate = float(violations.sum() / handoffs.sum().clamp_min(1))
    k = int(per_episode["success"].sum())
    return EvalResult(
        episodes=episodes,
        delay=delay,
        success_rate=k / episodes,
        success_ci=wilson_interval(k, episodes),
        mean_return=float(per_episode["ret"].mean()),
        mean_length=float(per_episode["length"].float().mean()),
        seam_mean=seam_mean,
        seam_max=seam_max,
        seam_violation_rate=violation_rate,
        event_counts=events,
        unfinished=int((~finished).sum()),
        per_episode=per_episode,
    )


def _run_wave(env, actor, *, num_envs: int, delay, s: int, H: int, seed: int, max_macro_steps: int,
              transform_kwargs, skip_finished: bool, bar) -> tuple[dict[str, torch.Tensor], dict[str, float]]:
    """One batch of ``num_envs`` episodes: their per-episode tensors and the summed ``("info", *)`` counts."""
    # one scored episode per env: with the finished ones frozen, resetting them would only cost time
    rollout = DelayedRollout(env, num_envs=num_envs, delay=delay, s=s, H=H, seed=seed,
                             transform_kwargs=transform_kwargs, reset_finished=not skip_finished)
    tally = EpisodeTally(num_envs, keys_present=set(rollout.env.full_observation_spec.keys(True, True)),
                         reward_keys=list(rollout.env.reward_keys))
    if skip_finished:  # ended episodes: no more actions, no simulation
        actor = live_only(actor, lambda: ~tally.finished, freeze=True)
    try:
        for nxt in rollout.steps(actor, max_macro_steps=max_macro_steps):
            newly = tally.update(nxt, done=rollout.done(nxt))
            bar.update(int(newly.sum()))
            if bool(tally.finished.all()):
                break
    finally:
        rollout.close()
    return tally.per_episode(), tally.events()


class EpisodeTally:
    """Per-episode outcomes of ``E`` envs (one scored episode each), accumulated one handoff at a time.

    :meth:`update` takes one macro-step's entries as the
    :class:`~rfd_torchrl.envs.delay.DelayTransform` aggregates them (``"success"`` any,
    ``("info", "seam")`` summed, boolean ``("info", *)`` any, numbers summed,
    :data:`~rfd_torchrl.envs.delay.EXECUTED_STEPS`, ``("handoff", "window", *)``, the
    rewards summed over the macro-step) and where the episodes ended. Rows whose episode
    has ended are not updated again. The return is the sum of the macro-steps' rewards
    (not TorchRL's ``RewardSum``, which a macro-step whose envs all ended before its
    last control step skips). Used by :func:`evaluate` and by the real-time runtime.

    Args:
        num_envs: ``E``.
        keys_present: the env's observation keys (which statistics are measured).
        reward_keys: the env's reward keys (summed into the return).

    Example:
        >>> from tensordict import TensorDict
        >>> tally = EpisodeTally(2, keys_present={"success"}, reward_keys=["reward"])
        >>> nxt = TensorDict({"success": torch.tensor([[True], [False]]), EXECUTED_STEPS: torch.tensor([3, 3]),
        ...                   "reward": torch.tensor([[1.0], [0.5]])}, [2])
        >>> tally.update(nxt, done=torch.tensor([True, False])).tolist()
        [True, False]
        >>> tally.update(nxt, done=torch.tensor([False, True])).tolist()  # the first episode is over
        [False, True]
        >>> tally.per_episode()["ret"].tolist(), tally.per_episode()["length"].tolist()
        ([1.0, 1.0], [3, 6])
    """

    def __init__(self, num_envs: int, *, keys_present: set, reward_keys: list = ()):
        E = self.num_envs = check_int("num_envs", num_envs)
        self.reward_keys = list(reward_keys)
        self.keys_present = set(keys_present)
        info_keys = [k for k in self.keys_present
                     if isinstance(k, tuple) and k[0] == "info" and k not in (SEAM, SEAM_VIOLATION)]
        # ("handoff", "window", name): the entry fired between o- and o+ (unforeseeable by a generator)
        info_keys += sorted(k for k in self.keys_present if isinstance(k, tuple) and k[:2] == (keys.HANDOFF, "window"))
        self.info_keys = info_keys
        self.finished = torch.zeros(E, dtype=torch.bool)
        self.ret, self.length = torch.zeros(E), torch.zeros(E, dtype=torch.long)
        self.handoffs = torch.zeros(E, dtype=torch.long)
        self.success = torch.zeros(E, dtype=torch.bool)
        self.seam_sum, self.seam_max, self.violations = torch.zeros(E), torch.zeros(E), torch.zeros(E)
        self._events = {k: torch.zeros(E) for k in info_keys}

    def update(self, nxt: TensorDictBase, *, done: torch.Tensor) -> torch.Tensor:
        """Adds one macro-step for the rows still running; returns the rows whose episode ended in it."""
        E, present = self.num_envs, self.keys_present
        live = ~self.finished
        if self.reward_keys:
            reward = torch.stack([_flat(nxt.get(k), E).sum(-1) for k in self.reward_keys]).sum(0)
            self.ret = torch.where(live, self.ret + reward.to(self.ret.dtype), self.ret)
        self.length += torch.where(live, nxt[EXECUTED_STEPS].reshape(E), 0)
        self.handoffs += live.long()
        if "success" in present:
            self.success |= live & _flat(nxt["success"], E).any(-1)
        if SEAM in present:
            seam = _flat(nxt[SEAM], E).float().sum(-1)
            self.seam_sum += torch.where(live, seam, 0.0)
            self.seam_max = torch.where(live, torch.maximum(self.seam_max, seam), self.seam_max)
        if SEAM_VIOLATION in present:
            self.violations += (live & _flat(nxt[SEAM_VIOLATION], E).any(-1)).float()
        for k in self.info_keys:
            self._events[k] += torch.where(live, _flat(nxt[k], E).float().sum(-1), 0.0)
        newly = live & done.reshape(E)
        self.finished = self.finished | newly
        return newly

    def per_episode(self) -> dict[str, torch.Tensor]:
        """The per-episode tensors (:attr:`EvalResult.per_episode`, plus ``seam_sum`` for the summary)."""
        present = self.keys_present
        n_handoffs = self.handoffs.clamp_min(1).float()
        per_episode = dict(success=self.success.clone(), ret=self.ret.clone(), length=self.length.clone(),
                           handoffs=self.handoffs.clone(), seam_mean=self.seam_sum / n_handoffs,
                           seam_max=self.seam_max.clone(), violation_rate=self.violations / n_handoffs,
                           finished=self.finished.clone(), seam_sum=self.seam_sum.clone())
        # seam statistics of an env without the entries are not measured: absent, not zeros
        unmeasured = ({"seam_mean", "seam_max", "seam_sum"} if SEAM not in present else set()) | (
            {"violation_rate"} if SEAM_VIOLATION not in present else set())
        return {k: v for k, v in per_episode.items() if k not in unmeasured}

    def events(self) -> dict[str, float]:
        """Summed counts of every other ``("info", *)`` and window entry, by ``"/"``-joined name."""
        return {"/".join(k): float(v.sum()) for k, v in self._events.items()}
