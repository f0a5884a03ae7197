"""The RoboMimic tier's faster episodes change no simulation: exact controller fast paths, shared compiled
models and reused simulators give the same observations bit for bit, and the same per-episode outcomes
through the closed-loop evaluation a user runs (docs/robomimic.md, "Where the time goes")."""
from __future__ import annotations

import functools

import pytest
import torch

from rfd_torchrl import keys

from rfd_torchrl.eval import evaluate
from rfd_torchrl.tasks.robomimic import robosuite_task
from rfd_torchrl.tasks.robomimic import env as env_module
from rfd_torchrl.tasks.robomimic.demonstrators import DEMONSTRATORS
from rfd_torchrl.tasks.robomimic.env import RobosuiteEnv, release_simulators
from rfd_torchrl.tasks.robomimic.fast_control import accelerate, is_accelerated
from envs import lift_servo

CONTROL = {"Lift": "delta", "NutAssemblySquare": "absolute"}


def _trace(task: str, steps: int, *, episodes: int = 2, **kwargs) -> torch.Tensor:
    """Observations of the scripted demonstrator with events, ``episodes`` episodes of ``steps`` steps on 2 envs."""
    demo_cls, event = DEMONSTRATORS[task]
    env = RobosuiteEnv(task, 2, seed=3, horizon=steps, control=CONTROL[task], events=event, miss_fails=True,
                       **kwargs)
    out = []
    for _ in range(episodes):
        demo = demo_cls(env, seed=0)
        td = env.reset()
        out.append(td["observation"])
        for _ in range(steps):
            td = env.step(demo(td))["next"]
            out.append(td["observation"])
    env.close()
    return torch.stack(out)


@pytest.mark.parametrize("task", ["Lift", "NutAssemblySquare"])
def test_fast_control_and_shared_models_simulate_the_same_bits(task):
    slow = _trace(task, 25, fast_control=False)
    fast = _trace(task, 25, fast_control=True)
    assert torch.equal(slow, fast)
    assert slow[1:].diff(dim=0).abs().sum() > 0  # the arm moved: a trace that can differ


def test_fast_paths_are_swapped_in_after_every_reset_and_only_once():
    env = RobosuiteEnv("Lift", 1, seed=0)
    env.reset()
    robot = env.sims[0].robots[0]
    assert is_accelerated(robot) and is_accelerated(robot.composite_controller)
    assert not accelerate(env.sims[0])  # already applied
    env.reset()  # a hard reset builds new robots: swapped in again
    assert env.sims[0].robots[0] is not robot and is_accelerated(env.sims[0].robots[0])
    assert not is_accelerated(RobosuiteEnv("Lift", 1, seed=0, fast_control=False).sims[0].robots[0])


def test_square_resets_copy_one_compile_of_its_model(monkeypatch):
    from rfd_torchrl.tasks.robomimic import fast_control

    compiles = []
    real = fast_control._compile
    monkeypatch.setattr(fast_control, "_compile", lambda xml: compiles.append(len(xml)) or real(xml))
    env = RobosuiteEnv("NutAssemblySquare", 1, seed=0, control="absolute")
    for _ in range(3):
        env.reset()
    assert len(compiles) <= 1  # NutAssemblySquare's model draws nothing: one compile at most, then copies
    lift = RobosuiteEnv("Lift", 1, seed=0)
    compiles.clear()
    for _ in range(2):
        lift.reset()
    assert len(compiles) == 2  # Lift draws its cube's size into the model: every reset compiles


@pytest.mark.parametrize("task", ["Lift", "NutAssemblySquare"])
def test_fixed_model_says_whether_the_model_xml_depends_on_the_episode(task):
    """``TaskSpec.fixed_model`` (soft resets after the first) holds exactly when every seed builds the same XML."""
    from rfd_torchrl.tasks.robomimic.env import TASKS, make_robosuite, reseed

    env = make_robosuite(task, control=CONTROL[task])
    xmls = set()
    for seed in range(3):
        reseed(env, seed)
        env.reset()
        xmls.add(env.model.get_xml())
    assert (len(xmls) == 1) == TASKS[task].fixed_model


def test_reused_simulators_replay_the_episodes_of_new_ones():
    release_simulators()
    fresh = _trace("Lift", 15, episodes=1)
    first = _trace("Lift", 15, episodes=1, reuse_simulators=True)  # builds, then pools at close
    assert sum(len(v) for v in env_module._POOL.values()) == 2
    again = _trace("Lift", 15, episodes=1, reuse_simulators=True)  # the same simulators, after an episode
    assert sum(len(v) for v in env_module._POOL.values()) == 2
    assert torch.equal(fresh, first) and torch.equal(fresh, again)
    RobosuiteEnv("Lift", 1, seed=0, horizon=7, reuse_simulators=True).close()  # another setting frees the others
    assert [len(v) for v in env_module._POOL.values()] == [1]
    assert release_simulators() == 1 and not env_module._POOL


def test_closed_loop_outcomes_are_identical_on_the_fast_path():
    """From reset through evaluate's waves (the second wave reuses the first's simulators)."""
    release_simulators()
    outcomes = {}
    for fast in (False, True):
        run = robosuite_task("Lift", {"events": True}, {"width": 8, "depth": 1, "patch": 5}, horizon=10,
                             max_steps=60, miss_width=0.03, max_envs=3, fast=fast)
        result = evaluate(functools.partial(run.eval_env, seed=0), lift_servo, episodes=5, delay=2, s=5, H=10,
                          seed=0, progress=False, batch_size=3)
        outcomes[fast] = result.per_episode
    assert outcomes[False].keys() == outcomes[True].keys()
    for key, value in outcomes[False].items():
        assert torch.equal(value, outcomes[True][key]), key
    assert outcomes[True]["length"].float().std() > 0  # episodes that differ from one another
    release_simulators()


def test_fast_path_is_exact_through_the_delay_transform_with_partial_resets_and_varying_delays():
    """From reset, a varying delay per env and handoff, and the collector resetting each ended env on its own
    (Square: its later episodes start with soft resets on the fast path)."""
    from rfd_torchrl.envs.delay_strategies import RandomDelay
    from rfd_torchrl.eval.closed_loop import DelayedRollout
    from rfd_torchrl.delays import DelayDistribution

    def lunge(td):  # a fixed chunk that closes the gripper early: episodes end (missed grasps) and reset
        chunk = torch.zeros(td.shape[0], 10, 10)
        chunk[..., 2], chunk[..., 3], chunk[..., 7], chunk[..., 9] = 0.9, 1.0, 1.0, 1.0  # absolute: z, x-axis, y-axis, close
        return td.set(keys.ACTION_CHUNK, chunk)

    traces = {}
    for fast in (False, True):
        task = robosuite_task("NutAssemblySquare", {"events": True}, {"width": 8, "depth": 1, "patch": 5}, horizon=10,
                              max_steps=12, control="absolute", fast=fast)
        rollout = DelayedRollout(functools.partial(task.eval_env, seed=1), num_envs=2,
                                 delay=RandomDelay(DelayDistribution.uniform(3)), s=5, H=10, seed=1)
        steps = list(rollout.steps(lunge, max_macro_steps=6))
        rollout.close()
        traces[fast] = (torch.stack([n["observation"] for n in steps]), torch.stack([rollout.done(n) for n in steps]))
    assert torch.equal(traces[False][0], traces[True][0]) and torch.equal(traces[False][1], traces[True][1])
    assert traces[True][1].any()  # some episode ended and its env was reset by the collector
    release_simulators()
