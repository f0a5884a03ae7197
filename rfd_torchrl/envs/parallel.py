"""One batch of ``N`` envs simulated by several processes: TorchRL's ``ParallelEnv`` over slices of the batch.

Closed-loop evaluation and rollout states batch the policy over ``N`` envs in the main
process; with simulators whose step is Python-bound (MuJoCo through Python) the simulation
is the bottleneck. :func:`sharded_env` spreads the ``N`` envs over ``W`` TorchRL
:class:`~torchrl.envs.ParallelEnv` workers, worker ``w`` holding the slice
``make_slice(N / W, first_index=w * N / W)``, and presents them as one env of
``batch_size [N]`` (TorchRL's :class:`~torchrl.envs.transforms.BatchSizeTransform`
flattens the workers' ``[W, N / W]``), so :class:`~rfd_torchrl.envs.delay.DelayTransform`,
:func:`~rfd_torchrl.eval.closed_loop.evaluate` and the collectors see the same env
as with one process.

Pairing: the tiers' envs (:mod:`rfd_torchrl.tasks`) draw each episode from ``(seed,
global env index, episode number)``, the global index starting at the slice's
``first_index``, and every worker is seeded with the *same* seed (TorchRL's ``ParallelEnv.set_seed`` would give each worker
its own seed: :class:`SameSeedParallelEnv` does not), so the episodes, and the outcomes
of a policy, are the same with 1, 2 or 4 workers.

Example:
    >>> from rfd_torchrl.tasks.embedded.env import EmbeddedEnv
    >>> env = sharded_env(lambda n, first_index: EmbeddedEnv(num_envs=n, seed=0, first_index=first_index), 4,
    ...                   workers=2)
    >>> tuple(env.batch_size), env.reset()["observation"].shape
    ((4,), torch.Size([4, 7]))
    >>> env.close()
"""
from __future__ import annotations

import time
from typing import Callable

import torch
from tensordict import TensorDict
from torchrl.data import Categorical
from torchrl.envs import EnvBase, ParallelEnv, TransformedEnv
from torchrl.envs.transforms import BatchSizeTransform, Transform

from rfd_torchrl.utils.checks import check_int

__all__ = ["SameSeedParallelEnv", "FlattenWorkers", "EntryStepMask", "sharded_env", "worker_count"]


class SameSeedParallelEnv(ParallelEnv):
    """TorchRL's :class:`~torchrl.envs.ParallelEnv` whose workers are slices of one batch.

    Three differences, all because a worker is a slice, not an independent copy:

    * ``set_seed(s)`` seeds every worker with ``s`` itself (``ParallelEnv`` gives worker
      ``w`` the ``w``-th successor of ``s``); the slices tell their envs apart by their
      global indices (``first_index``). It returns what one env returns.
    * Reset and step inputs (``"_reset"`` / ``"_step"`` masks, actions, carried entries)
      may arrive flat, ``[W * n]`` (:class:`FlattenWorkers`): they are split by worker here.
    * A partial step (``"_step"`` ``[W, n]``) steps the workers with at least one live
      entry and sends them their rows of the mask, which the slice's env honours entry by
      entry (``ParallelEnv`` accepts whole-worker masks only). Without buffers
      (``use_buffers=False``, the default) the mask travels with the step's data; with
      shared-memory buffers it is a state entry of the slices (:class:`EntryStepMask`),
      written at every step (all ``True`` when the step has no mask).
    * With buffers this process waits for the workers by polling their done flags with
      growing sleeps (10 us to 0.5 ms), not in the busy loop of ``ParallelEnv``, which
      takes a whole core from the workers when there are no more cores than workers.
    """

    def __init__(self, *args, use_buffers: bool = False, **kwargs):
        super().__init__(*args, use_buffers=use_buffers, **kwargs)

    def _reset(self, tensordict=None, **kwargs):
        if tensordict is not None and tensordict.batch_size != self.batch_size:
            tensordict = tensordict.reshape(self.batch_size)
        return super()._reset(tensordict, **kwargs)

    def _step(self, tensordict):
        if tensordict.batch_size != self.batch_size:
            tensordict = tensordict.reshape(self.batch_size)
        # only what the workers' envs read travels through the pipes (the transforms above keep the rest)
        inputs = [*self.full_action_spec.keys(True, True), *self.full_state_spec.keys(True, True), "_step"]
        sent = tensordict.select(*inputs, strict=False)
        mask = sent.get("_step", None)
        if self._use_buffers and mask is None:
            # the mask is a state entry of the slices (EntryStepMask): its shared buffer keeps the last
            # step's value unless every step writes it
            sent.set("_step", torch.ones(self.batch_size, dtype=torch.bool, device=sent.device))
        out = super()._step(sent)
        if mask is not None:
            # a worker without a live entry was not stepped: its rows keep their current values (as a
            # batch-locked env's frozen entries do), not the zeros ParallelEnv fills in from the inputs sent
            idle = ~self._step_worker_mask(mask)
            if idle.any():
                for key in out.keys(True, True):
                    value = tensordict.get(key, None)
                    if value is not None and value.shape == out.get(key).shape:
                        out.get(key)[idle] = value[idle]
        return out

    def _wait_for_workers(self, workers_range):
        if not self._use_buffers:
            return super()._wait_for_workers(workers_range)
        flags, index = self._shm_done_flags, self._worker_indices
        pending = list(workers_range)
        deadline = time.monotonic() + self.BATCHED_PIPE_TIMEOUT
        pause, polls = 1e-5, 0
        while True:
            pending = [i for i in pending if not flags[index[i]]]
            if not pending:
                break
            polls += 1
            if polls % 256 == 0:
                if time.monotonic() > deadline:
                    raise RuntimeError(f"workers {pending} did not finish within {self.BATCHED_PIPE_TIMEOUT} s "
                                       "(BATCHED_PIPE_TIMEOUT)")
                dead = [i for i in pending if not self._workers[i].is_alive()]
                if dead:
                    self._shutdown_workers()
                    raise RuntimeError(f"env workers {dead} died")
            time.sleep(pause)
            pause = min(2 * pause, 5e-4)
        for i in workers_range:
            flags[index[i]] = 0

    def _step_worker_mask(self, mask: torch.Tensor) -> torch.Tensor:
        return mask.reshape(self.num_workers, -1).any(-1)

    def set_seed(self, seed: int | None = None, static_seed: bool = False) -> int | None:
        super().set_seed(seed, static_seed=True)
        if seed is None or static_seed:
            return seed
        from torchrl._utils import seed_generator

        return seed_generator(seed)


def worker_count(num_envs: int, workers: int) -> int:
    """The most workers ``<= workers`` that split ``num_envs`` evenly (``ParallelEnv`` stacks equal slices).

    Example:
        >>> worker_count(16, 2), worker_count(9, 2), worker_count(12, 4)
        (2, 1, 4)
    """
    check_int("num_envs", num_envs, 1)
    check_int("workers", workers, 1)
    return max(w for w in range(1, workers + 1) if num_envs % w == 0)


def sharded_env(make_slice: Callable[..., EnvBase], num_envs: int, *, workers: int,
                mp_start_method: str | None = None, use_buffers: bool = True,
                slice_transform: Callable[[int, int], Transform] | None = None) -> EnvBase:
    """An env of ``batch_size [num_envs]`` whose envs run in up to ``workers`` processes.

    ``make_slice(n, first_index=i)`` builds the envs ``i .. i + n - 1`` of the batch (an
    env of ``batch_size [n]``). With one worker (or when ``num_envs`` has no divisor
    ``<= workers`` above 1, :func:`worker_count`) it is ``make_slice(num_envs,
    first_index=0)`` in this process. ``mp_start_method``: ``"fork"`` (default on CPU:
    the factories may be closures) or ``"spawn"`` (default once CUDA is initialised;
    ``make_slice`` must then be picklable). ``use_buffers``: steps go through TorchRL's
    shared-memory buffers (each message is then a few bytes; :class:`EntryStepMask`)
    rather than pickled tensordicts through the pipes (``docs/scale.md`` measures both).
    ``slice_transform(first, num_envs)``: a transform for the slice starting at batch row
    ``first``, appended to it inside its worker (in this process with one worker), e.g.
    the :class:`~rfd_torchrl.envs.delay.DelayTransform` of an evaluation
    (``DelayTransform(..., shard=(first, num_envs))``): its ``s`` control steps per
    handoff then cost one exchange with the workers instead of ``s``
    (:class:`~rfd_torchrl.eval.closed_loop.DelayedRollout` does this for factories that
    take ``slice_transform``).

    Example:
        >>> from rfd_torchrl.envs.delay import DelayTransform
        >>> from rfd_torchrl.tasks.embedded.env import EmbeddedEnv
        >>> env = sharded_env(lambda n, first_index: EmbeddedEnv(num_envs=n, seed=0, first_index=first_index), 4,
        ...                   workers=2, slice_transform=lambda first, total: DelayTransform(
        ...                       1, s=2, H=4, shard=(first, total)))
        >>> env.reset()["handoff", "delay"].tolist()
        [0, 0, 0, 0]
        >>> env.close()
    """
    check_int("num_envs", num_envs, 1)
    w = worker_count(num_envs, check_int("workers", workers, 1))
    if w == 1:
        env = make_slice(num_envs, first_index=0)
        return env if slice_transform is None else _append(env, slice_transform(0, num_envs))
    n = num_envs // w
    if mp_start_method is None:
        mp_start_method = "spawn" if torch.cuda.is_initialized() else "fork"
    factories = [_Slice(make_slice, n, k * n, mask_entry=use_buffers, transform=slice_transform, total=num_envs)
                 for k in range(w)]
    # one thread per worker; this process keeps its own thread count (ParallelEnv would set it to W + 1)
    workers_env = SameSeedParallelEnv(w, factories, mp_start_method=mp_start_method, num_sub_threads=1,
                                      num_threads=torch.get_num_threads(), metadata_from_workers=True,
                                      use_buffers=use_buffers)
    return TransformedEnv(workers_env, FlattenWorkers(num_envs))


class FlattenWorkers(BatchSizeTransform):
    """TorchRL's :class:`~torchrl.envs.transforms.BatchSizeTransform` flattening ``[W, n]`` workers to ``[W * n]``.

    Inputs stay flat (:class:`SameSeedParallelEnv` splits them by worker itself): TorchRL
    merges the transforms of nested ``TransformedEnv`` into one ``Compose``, whose later
    transforms (``DelayTransform``, ``RewardSum``) would otherwise see step inputs
    reshaped to ``[W, n]``; likewise a reset without input gets an empty flat one.
    (TorchRL's ``Bounded`` specs cannot be reshaped to ``-1``: the size is explicit.)
    """

    def __init__(self, num_envs: int):
        self.num_envs = check_int("num_envs", num_envs, 1)
        super().__init__(reshape_fn=self._flatten)

    def transform_input_spec(self, input_spec):
        input_spec = super().transform_input_spec(input_spec)
        state = input_spec["full_state_spec"]
        if "_step" in state.keys():  # the slices' mask (EntryStepMask): SameSeedParallelEnv writes it itself
            del state["_step"]
        return input_spec

    def _flatten(self, td):
        return td.reshape(self.num_envs)

    def _inv_call(self, tensordict):
        return tensordict

    def _reset_env_preprocess(self, tensordict):
        if tensordict is None:
            return TensorDict({}, batch_size=[self.num_envs])
        return tensordict


class EntryStepMask(Transform):
    """Declares TorchRL's partial-step mask ``"_step"`` ``[n]`` as a state entry of a slice env.

    With shared-memory buffers (``ParallelEnv(use_buffers=True)``) only the entries of the
    workers' specs travel: as a state entry, the per-entry mask has a buffer of its own, and
    the worker's ``env.step`` finds it in its input (a batch-locked env keeps it for
    ``_step``, which simulates the masked entries only). :class:`FlattenWorkers` hides it
    from the env's users again.

    Example:
        >>> from rfd_torchrl.tasks.embedded.env import EmbeddedEnv
        >>> env = TransformedEnv(EmbeddedEnv(num_envs=3, seed=0), EntryStepMask())
        >>> env.full_state_spec["_step"].shape, env.full_state_spec["_step"].dtype
        (torch.Size([3]), torch.bool)
    """

    def transform_input_spec(self, input_spec):
        batch = self.parent.batch_size
        input_spec["full_state_spec"]["_step"] = Categorical(2, shape=batch, dtype=torch.bool,
                                                             device=input_spec.device)
        return input_spec

    def _reset(self, tensordict, tensordict_reset):
        return tensordict_reset


class _Slice:
    """``make_slice(n, first_index=first)`` as a zero-argument env factory (one worker's).

    ``transform(first, total)``: a transform appended to the slice inside the worker
    (``sharded_env(slice_transform=...)``); ``mask_entry``: then :class:`EntryStepMask`.
    """

    def __init__(self, make_slice, n: int, first: int, mask_entry: bool = False, transform=None, total: int = 0):
        self.make_slice, self.n, self.first, self.mask_entry = make_slice, n, first, mask_entry
        self.transform, self.total = transform, total

    def __call__(self) -> EnvBase:
        from threadpoolctl import threadpool_limits

        # one BLAS thread in the worker (a simulator's controllers may call numpy's linear algebra):
        # W workers with one multi-threaded OpenBLAS each oversubscribe the cores
        threadpool_limits(1)
        env = self.make_slice(self.n, first_index=self.first)
        if self.transform is not None:
            env = _append(env, self.transform(self.first, self.total))
        return _append(env, EntryStepMask()) if self.mask_entry else env


def _append(env: EnvBase, transform: Transform) -> EnvBase:
    if isinstance(env, TransformedEnv):
        env.append_transform(transform)
        return env
    return TransformedEnv(env, transform)
