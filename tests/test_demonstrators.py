"""The tiers' one scripted-demonstrator base and one late-reaction recorder (``rfd_torchrl.tasks.demonstrator``)."""
from __future__ import annotations

import ast
import inspect

import pytest
import torch

from rfd_torchrl import keys
from rfd_torchrl.tasks import demonstrator as base
from rfd_torchrl.tasks.demonstrator import LateReactionRecorder, ScriptedDemonstrator


def _spy(demo):
    """Records, per recorder step, the envs' episode index, the fresh events and the ``late`` mask it asked for."""
    log = {"episode": [], "fresh": [], "late": []}
    episode_index, events, stale_act = demo.episode_index, demo.events, demo.stale_act

    def spy_episode():
        out = episode_index()
        log["episode"].append(out.clone())
        return out

    def spy_events(td):
        out = events(td)
        log["fresh"].append(out.clone())
        return out

    def spy_stale(td, late):
        log["late"].append(late.clone())
        return stale_act(td, late)

    demo.episode_index, demo.events, demo.stale_act = spy_episode, spy_events, spy_stale
    return log


def _predicted_late(log, *, seed, prob, max_lag):
    """The ``late`` masks of the one RNG rule: per step ``u ~ U[0,1)`` then ``k ~ U{1..max_lag}``, ``[N, 1]`` each."""
    g = torch.Generator().manual_seed(seed)
    remaining, seen, out = None, None, []
    for episode, fresh in zip(log["episode"], log["fresh"]):
        if remaining is None:
            remaining, seen = torch.zeros_like(episode), torch.full_like(episode, -2)
        remaining = torch.where(episode != seen, torch.zeros_like(remaining), remaining)
        seen = episode
        u = torch.rand(remaining.shape, generator=g)
        k = torch.randint(1, max_lag + 1, remaining.shape, generator=g)
        remaining = torch.where(fresh & (u < prob), k, remaining)
        out.append(remaining > 0)
        remaining = (remaining - 1).clamp_min(0)
    return out


def _record(env, rec, steps):
    td = env.reset()
    for _ in range(steps):
        td = env.step(rec(td))["next"]


@pytest.mark.parametrize("prob", [1.0, 0.5])
def test_one_rng_rule_on_the_embedded_demonstrator(prob):
    from rfd_torchrl.tasks.embedded import EmbeddedDemonstrator, EmbeddedEnv

    env = EmbeddedEnv(num_envs=6, seed=2)
    demo = EmbeddedDemonstrator(env, seed=0)
    log = _spy(demo)
    _record(env, LateReactionRecorder(demo, max_lag=4, prob=prob, seed=7), 120)
    assert sum(int(f.sum()) for f in log["fresh"]) >= 6  # events happened
    predicted = _predicted_late(log, seed=7, prob=prob, max_lag=4)
    assert any(bool(p.any()) for p in predicted)
    assert all(torch.equal(p, got) for p, got in zip(predicted, log["late"]))


def test_one_rng_rule_on_the_robosuite_demonstrator():
    """The same rule (the same seed gives the same draws) on the robosuite tier, whose events come from the sim."""
    from rfd_torchrl.tasks.robomimic.demonstrators import DisplaceObject, LiftDemonstrator
    from rfd_torchrl.tasks.robomimic.env import RobosuiteEnv

    env = RobosuiteEnv("Lift", 2, seed=2, horizon=200, miss_fails=True,
                       events=lambda: DisplaceObject(body="cube_main", joint="cube_joint0", prob=1.0))
    demo = LiftDemonstrator(env, noise_std=0.0)
    log = _spy(demo)
    _record(env, LateReactionRecorder(demo, max_lag=4, prob=1.0, seed=7), 70)
    env.close()
    assert sum(int(f.sum()) for f in log["fresh"]) == 2  # one displacement per episode
    predicted = _predicted_late(log, seed=7, prob=1.0, max_lag=4)
    assert all(torch.equal(p, got) for p, got in zip(predicted, log["late"]))
    assert sum(int(p.sum()) for p in predicted) >= 2


class _Toy(ScriptedDemonstrator):
    """A demonstrator made of the public hooks only: ``+1`` normally, ``-1`` on the stale route; events at steps 2, 5."""

    def __init__(self, num_envs=3):
        super().__init__()
        self.env = type("Env", (), {"num_envs": num_envs, "device": torch.device("cpu")})()
        self.t = 0

    def episode_index(self):
        return torch.zeros(self.env.num_envs, 1, dtype=torch.long)

    def refresh(self):
        self.t += 1

    def act(self, tensordict, *, noise=True):
        return torch.ones(self.env.num_envs, 1)

    def events(self, tensordict):
        return torch.full((self.env.num_envs, 1), self.t in (2, 5))

    def stale_act(self, tensordict, late):
        return -torch.ones(self.env.num_envs, 1)


def test_the_recorder_uses_the_public_hooks_only():
    """A demonstrator with nothing but the base's public hooks is recorded; the recorder's source touches no
    private attribute of the demonstrator; the two tiers keep no recorder of their own."""
    from tensordict import TensorDict

    rec = LateReactionRecorder(_Toy(), max_lag=2, prob=1.0, seed=0)
    executed = []
    for _ in range(8):
        td = rec(TensorDict({}, batch_size=[3]))
        executed.append(td["action"][:, 0].tolist())
        assert torch.equal(td[keys.LABEL], torch.ones(3, 1))
    g = torch.Generator().manual_seed(0)
    lags = []
    for _ in range(8):
        torch.rand(3, 1, generator=g)
        lags.append(torch.randint(1, 3, (3, 1), generator=g)[:, 0].tolist())
    for i in range(3):
        want = [1.0] * 8
        for t in (1, 4):  # the steps whose refresh() made t = 2 and t = 5
            for j in range(lags[t][i]):
                want[t + j] = -1.0
        assert [row[i] for row in executed] == want
    tree = ast.parse(inspect.getsource(base.LateReactionRecorder))
    touched = {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)
               and isinstance(n.value, ast.Name) and n.value.id == "demo"}
    touched |= {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Attribute)
                and n.value.attr == "demo"}
    assert touched and not [a for a in touched if a.startswith("_")], touched
    from rfd_torchrl.tasks.embedded import demonstrator as embedded
    from rfd_torchrl.tasks.robomimic import demonstrators as robosuite

    assert not hasattr(embedded, "LateReactionRecorder") and not hasattr(robosuite, "LateReactionRecorder")
    assert issubclass(embedded.EmbeddedDemonstrator, ScriptedDemonstrator)
    assert issubclass(robosuite.RobosuiteDemonstrator, ScriptedDemonstrator)


def test_the_recorder_refuses_what_it_cannot_record():
    with pytest.raises(TypeError, match="demo must be a ScriptedDemonstrator .* got str"):
        LateReactionRecorder("demo", max_lag=3)
    with pytest.raises(ValueError, match="max_lag must be an integer >= 1, got 0"):
        LateReactionRecorder(_Toy(), max_lag=0)
    with pytest.raises(ValueError, match=r"prob must be in \[0, 1\], got 1.5"):
        LateReactionRecorder(_Toy(), max_lag=3, prob=1.5)

    class NoEvents(_Toy):
        events = ScriptedDemonstrator.events

    from tensordict import TensorDict

    with pytest.raises(NotImplementedError, match="NoEvents cannot tell events apart"):
        LateReactionRecorder(NoEvents(), max_lag=3)(TensorDict({}, batch_size=[3]))


def test_a_robosuite_demonstrator_without_an_object_pose_is_refused():
    from types import SimpleNamespace

    from rfd_torchrl.tasks.robomimic.demonstrators import LiftDemonstrator, RobosuiteDemonstrator

    with pytest.raises(ValueError, match="SimpleNamespace does not say where its object's pose is"):
        RobosuiteDemonstrator.check_late_reactions(SimpleNamespace(object_pose=None))
    LiftDemonstrator.check_late_reactions(SimpleNamespace(object_pose=LiftDemonstrator.object_pose))
