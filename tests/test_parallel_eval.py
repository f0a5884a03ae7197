"""Multi-process evaluation: a fixed policy's per-episode outcomes are the same with 1 and 2 env workers.

The closed-loop path of the job (:meth:`Task.eval_env` inside :func:`evaluate`, through
``DelayTransform`` from reset, partial resets and frozen finished rows) on the embedded
env and on robosuite Lift. The reference is the one-process env; every per-episode
tensor (success, return, length, handoffs, seam statistics) must be equal, which fails
as soon as one episode starts elsewhere (e.g. with TorchRL's own per-worker seeds).
"""
from __future__ import annotations

import dataclasses
import functools

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from rfd_torchrl.delays import DelayDistribution
from rfd_torchrl.envs.delay import EXECUTED_STEPS, DelayTransform
from rfd_torchrl import keys
from rfd_torchrl.tasks.embedded.env import EmbeddedEnv, EmbeddedEnvConfig
from rfd_torchrl.envs.delay_strategies import RandomDelay
from rfd_torchrl.envs.parallel import sharded_env, worker_count
from envs import assert_same_outcomes, lift_servo
from rfd_torchrl.eval.closed_loop import evaluate
from rfd_torchrl.pipeline.methods import make_actor
from rfd_torchrl.tasks.embedded import embedded_task
from rfd_torchrl.tasks.robomimic import robosuite_task


def _outcomes(task, actor_factory, *, workers: int, inside: bool = False, **kwargs) -> dict[str, torch.Tensor]:
    """``inside``: the factory takes ``slice_transform``, so the delay transform runs in the workers."""
    task = dataclasses.replace(task, eval_workers=workers)
    seed = kwargs["seed"]
    factory = functools.partial(task.eval_env, seed=seed) if inside else (lambda n: task.eval_env(n, seed))
    with torch.no_grad():
        result = evaluate(factory, actor_factory(), progress=False, **kwargs)
    return result.per_episode


def _assert_same(a: dict, b: dict) -> None:
    assert_same_outcomes(a, b)  # seam sums to rounding (tests/envs.py says why), the rest exactly


def test_embedded_outcomes_do_not_depend_on_the_workers():
    task = embedded_task({"events": True}, {"width": 16, "depth": 1, "patch": 5}, horizon=10)
    torch.manual_seed(0)
    vla = task.make_policy().eval()  # a fixed (untrained) flow policy: varied lengths, some successes

    def actor():
        return make_actor("naive", {"vla": vla}, num_samples=1, s=5, resolver=None,
                          generator=torch.Generator().manual_seed(1))

    kw = dict(episodes=12, delay=RandomDelay(DelayDistribution.uniform(3)), s=5, H=10, seed=3, batch_size=8)
    one = _outcomes(task, actor, workers=1, **kw)
    for workers, inside in ((2, False), (1, True), (2, True)):  # delay transform in this process / in the slices
        _assert_same(one, _outcomes(task, actor, workers=workers, inside=inside, **kw))
    assert len(set(one["length"].tolist())) > 3  # the episodes differ from each other


def test_robosuite_lift_outcomes_do_not_depend_on_the_workers():
    task = robosuite_task("Lift", {"events": True}, {"width": 8, "depth": 1, "patch": 5}, horizon=10, max_steps=80,
                          miss_width=0.03)
    kw = dict(episodes=8, delay=RandomDelay(DelayDistribution.uniform(3)), s=5, H=10, seed=5)
    one = _outcomes(task, lambda: lift_servo, workers=1, **kw)
    for inside in (False, True):  # the delay transform in this process, then in the workers
        _assert_same(one, _outcomes(task, lambda: lift_servo, workers=2, inside=inside, **kw))
    assert 0 < int(one["success"].sum()) < 8 and len(set(one["length"].tolist())) > 1


@pytest.mark.parametrize("use_buffers", [True, False])
def test_partial_steps_through_the_workers_match_one_process(use_buffers):
    """A per-entry ``"_step"`` mask reaches the slices' envs; a later step without one steps every entry.

    (With shared buffers the mask is a state entry whose buffer would otherwise keep the last mask.)
    """
    env = sharded_env(lambda n, first_index: EmbeddedEnv(num_envs=n, seed=4, first_index=first_index), 4, workers=2,
                      use_buffers=use_buffers)
    ref = EmbeddedEnv(num_envs=4, seed=4)
    try:
        env.set_seed(4)
        ref.set_seed(4)
        td, td_ref = env.reset(), ref.reset()
        gen = torch.Generator().manual_seed(0)
        for mask in ([True, False, False, True], None, [False, True, False, False], None):
            action = torch.rand(4, 2, generator=gen) * 2 - 1
            inputs, inputs_ref = td.set("action", action), td_ref.set("action", action.clone())
            if mask is not None:
                inputs.set("_step", torch.tensor(mask))
                inputs_ref.set("_step", torch.tensor(mask))
            td, td_ref = env.step(inputs)["next"], ref.step(inputs_ref)["next"]
            torch.testing.assert_close(td["observation"], td_ref["observation"])
            torch.testing.assert_close(td["step_count"], td_ref["step_count"])
        assert td["step_count"].reshape(-1).tolist() == [3, 3, 2, 3]
        assert "_step" not in env.full_state_spec.keys()
    finally:
        env.close()


@pytest.mark.parametrize("use_buffers, inside", [(True, False), (False, False), (True, True)])
def test_delayed_rollout_with_resets_through_the_workers_matches_one_process(use_buffers, inside):
    """The alignment's collection path (``DelayedRollout``, which resets ended envs) under a random delay, from
    reset through the first handoff and the partial resets: every macro-step's outputs equal one process's.

    ``inside``: the factory takes ``slice_transform``, so each worker runs its own delay transform (its rows of
    the whole batch's delay draws, ``DelayTransform(shard=...)``)."""
    from rfd_torchrl.eval.closed_loop import DelayedRollout

    def make(n, first_index=0):
        return EmbeddedEnv(EmbeddedEnvConfig(max_steps=12), num_envs=n, seed=2, first_index=first_index)

    def actor(td):  # deterministic: a chunk read from the handoff observation
        obs = td[keys.OBS_MINUS]
        return td.set(keys.ACTION_CHUNK, obs[:, None, :2].expand(-1, 6, -1).clamp(-1, 1) * -0.5)

    delay = RandomDelay(DelayDistribution.uniform(2))
    one = DelayedRollout(make, num_envs=4, delay=delay, s=3, H=6, seed=1)
    if inside:
        def sharded(n, slice_transform=None):
            return sharded_env(make, n, workers=2, use_buffers=use_buffers, slice_transform=slice_transform)
    else:
        def sharded(n):
            return sharded_env(make, n, workers=2, use_buffers=use_buffers)
    two = DelayedRollout(sharded, num_envs=4, delay=RandomDelay(DelayDistribution.uniform(2)), s=3, H=6, seed=1)
    ref, got = list(one.steps(actor, max_macro_steps=10)), list(two.steps(actor, max_macro_steps=10))
    one.close(), two.close()
    assert len(ref) == len(got) == 10
    for a, b in zip(ref, got):
        for key in ("observation", "step_count", "done", EXECUTED_STEPS, keys.DELAY, keys.OBS_MINUS, keys.PREFIX):
            torch.testing.assert_close(a[key], b[key])
    assert len({int(d) for a in ref for d in a[keys.DELAY]}) == 3  # the delays were random: 0, 1 and 2
    assert sum(int(one.done(a).sum()) for a in ref[:-1]) > 0  # episodes ended and were reset on the way


def test_sharded_env_specs_and_slices():
    env = sharded_env(lambda n, first_index: EmbeddedEnv(num_envs=n, seed=4, first_index=first_index), 4, workers=2)
    try:
        check_env_specs(TransformedEnv(env, DelayTransform(2, s=3, H=6)))
        env.set_seed(4)
        torch.testing.assert_close(env.reset()["observation"], EmbeddedEnv(num_envs=4, seed=4).reset()["observation"])
    finally:
        env.close()
    assert [worker_count(n, 4) for n in (8, 6, 7)] == [4, 3, 1]
    with pytest.raises(ValueError, match="first_index must be an integer >= 0, got -1"):
        EmbeddedEnv(num_envs=2, seed=0, first_index=-1)
