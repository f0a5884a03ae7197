"""One batch of ``N`` envs simulated by several processes: TorchRL's ``ParallelEnv`` over slices of the batch.

Closed-loop evaluation and rollout states batch the policy over ``N`` envs in the main
process; with simulators whose step is Python-bound (robosuite, LIBERO) the simulation
is the bottleneck. :func:`sharded_env` spreads the ``N`` envs over ``W`` TorchRL
:class:`~torchrl.envs.ParallelEnv` workers, worker ``w`` holding the slice
``make_slice(N / W, first_index=w * N / W)``, and presents them as one env of
``batch_size [N]`` (TorchRL's :class:`~torchrl.envs.transforms.BatchSizeTransform`
flattens the workers' ``[W, N / W]``), so :class:`~rfd_torchrl.envs.delay.DelayTransform`,
:func:`~rfd_torchrl.eval.closed_loop.evaluate` and the collectors see the same env
as with one process.

Pairing: the library's envs draw each episode from ``(seed, global env index, episode
number)`` (:class:`~rfd_torchrl.envs.embedded.EmbeddedEnv`,
:meth:`~rfd_torchrl.envs.robosuite.RobosuiteEnv.episode_seed`), and every worker is
seeded with the *same* seed (TorchRL's ``ParallelEnv.set_seed`` would give each worker
its own seed: :class:`SameSeedParallelEnv` does not), so the episodes, and the outcomes
of a policy, are the same with 1, 2 or 4 workers.

Example:
    >>> from rfd_torchrl.envs.embedded import EmbeddedEnv
    >>> env = sharded_env(lambda n, first_index: EmbeddedEnv(num_envs=n, seed=0, first_index=first_index), 4,
    ...                   workers=2)
    >>> tuple(env.batch_size), env.reset()["observation"].shape
    ((4,), torch.Size([4, 7]))
    >>> env.close()
"""
from __future__ import annotations

from typing import Callable

import torch
from tensordict import TensorDict
from torchrl.envs import EnvBase, ParallelEnv, TransformedEnv
from torchrl.envs.transforms import BatchSizeTransform

from ..utils.checks import check_int

__all__ = ["SameSeedParallelEnv", "FlattenWorkers", "sharded_env", "worker_count"]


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
      entry (``ParallelEnv`` accepts whole-worker masks only). Needs ``use_buffers=False``
      (the default here): the mask travels with the step's data.
    """

    def __init__(self, *args, use_buffers: bool = False, **kwargs):
        if use_buffers:
            raise ValueError("SameSeedParallelEnv sends per-entry step masks with the data: use_buffers must be False")
        super().__init__(*args, use_buffers=False, **kwargs)

    def _reset(self, tensordict=None, **kwargs):
        if tensordict is not None and tensordict.batch_size != self.batch_size:
            tensordict = tensordict.reshape(self.batch_size)
        return super()._reset(tensordict, **kwargs)

    def _step(self, tensordict):
        # only what the workers' envs read travels through the pipes (the transforms above keep the rest)
        inputs = [*self.full_action_spec.keys(True, True), *self.full_state_spec.keys(True, True), "_step"]
        tensordict = tensordict.select(*inputs, strict=False)
        if tensordict.batch_size != self.batch_size:
            tensordict = tensordict.reshape(self.batch_size)
        return super()._step(tensordict)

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
                mp_start_method: str | None = None) -> EnvBase:
    """An env of ``batch_size [num_envs]`` whose envs run in up to ``workers`` processes.

    ``make_slice(n, first_index=i)`` builds the envs ``i .. i + n - 1`` of the batch (an
    env of ``batch_size [n]``). With one worker (or when ``num_envs`` has no divisor
    ``<= workers`` above 1, :func:`worker_count`) it is ``make_slice(num_envs,
    first_index=0)`` in this process. ``mp_start_method``: ``"fork"`` (default on CPU:
    the factories may be closures) or ``"spawn"`` (default once CUDA is initialised;
    ``make_slice`` must then be picklable).
    """
    check_int("num_envs", num_envs, 1)
    w = worker_count(num_envs, check_int("workers", workers, 1))
    if w == 1:
        return make_slice(num_envs, first_index=0)
    n = num_envs // w
    if mp_start_method is None:
        mp_start_method = "spawn" if torch.cuda.is_initialized() else "fork"
    factories = [_Slice(make_slice, n, k * n) for k in range(w)]
    # one thread per worker; this process keeps its own thread count (ParallelEnv would set it to W + 1)
    workers_env = SameSeedParallelEnv(w, factories, mp_start_method=mp_start_method, num_sub_threads=1,
                                      num_threads=torch.get_num_threads(), metadata_from_workers=True)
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

    def _flatten(self, td):
        return td.reshape(self.num_envs)

    def _inv_call(self, tensordict):
        return tensordict

    def _reset_env_preprocess(self, tensordict):
        if tensordict is None:
            return TensorDict({}, batch_size=[self.num_envs])
        return tensordict


class _Slice:
    """``make_slice(n, first_index=first)`` as a zero-argument env factory (one worker's)."""

    def __init__(self, make_slice, n: int, first: int):
        self.make_slice, self.n, self.first = make_slice, n, first

    def __call__(self) -> EnvBase:
        from threadpoolctl import threadpool_limits

        # one BLAS thread in the worker (robosuite's controllers call numpy's linear algebra):
        # W workers with one multi-threaded OpenBLAS each oversubscribe the cores
        threadpool_limits(1)
        return self.make_slice(self.n, first_index=self.first)
