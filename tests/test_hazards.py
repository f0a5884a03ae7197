"""Tests of the event diagnostics (rfd_torchrl/tasks/embedded/diagnostics.py) against hand-built scenarios."""
from __future__ import annotations

import math

import pytest
import torch

from rfd_torchrl.tasks.embedded.env import EmbeddedEnv, EmbeddedEnvConfig
from rfd_torchrl.tasks.embedded.diagnostics import (
    chunked_rollout,
    event_table,
    probe_r2,
    ray_misses,
    signed_angle,
    summarize_events,
)


def test_ray_misses_and_signed_angle_analytic():
    p, h = torch.zeros(4, 2), torch.tensor([[1.0, 0.0]]).expand(4, 2)
    # straight at it, 10 degrees off (perpendicular distance sin 10 deg = 0.17 > 0.15), away, inside
    a = torch.tensor([[1.0, 0.0], [math.cos(0.1745), math.sin(0.1745)], [-1.0, 0.0], [1.0, 0.0]])
    p2 = p.clone()
    p2[3] = torch.tensor([0.95, 0.0])
    assert ray_misses(p2, a, h, 0.15).tolist() == [False, True, True, False]
    assert ray_misses(p[:1], a[1:2] * 0.5, h[:1], 0.18).tolist() == [False]  # sin 10 deg < 0.18
    ang = signed_angle(torch.tensor([[0.0, -2.0], [-1.0, 1e-6]]), torch.tensor([[1.0, 0.0], [1.0, 0.0]]))
    assert torch.allclose(ang, torch.tensor([-90.0, 180.0]), atol=1e-3)


def _straight_then_turn(turn: bool, s: int):
    """Chunks that head along +x; after a hazard is visible, chunks (if ``turn``) head along +y."""
    def fn(obs):
        n = obs.shape[0]
        a = torch.tensor([0.6, 0.0]).expand(n, 2).clone()
        if turn:
            a = torch.where(obs[:, 6:7] > 0.5, torch.tensor([0.0, 0.6]), a)
        return a[:, None].expand(n, s, 2).clone()
    return fn


@pytest.mark.parametrize("s", [1, 10])
def test_event_table_lags_blind_steps_and_hits(s):
    # one event in the 12th transition (row 11), 0.4 ahead on the +x route; goal far away on -x so nothing else ends the episode
    cfg = EmbeddedEnvConfig(spawn=0.3, first_event=(12, 12), num_events=1, hazard_ahead=(0.4, 0.4), hazard_lateral=0.0,
                            goal_distance=(1.0, 1.0))
    n = 32
    env = EmbeddedEnv(cfg, num_envs=n, seed=3)
    straight = chunked_rollout(env, _straight_then_turn(False, s), s=s, max_steps=60)
    table = event_table(straight, hazard_radius=cfg.hazard_radius, s=s)
    fired = table["env"]
    assert len(fired) > 0
    # never turning: every visible hazard is hit, no command ever misses it
    assert table["failed"].all() and (table["lag"] == -1).all()
    # the hazard is visible from row 12 on; the first chunk boundary at or after it
    blind = (-12) % s
    assert (table["blind"] == blind).all()
    # edge at 0.4 - 0.15 = 0.25 ahead at 0.024 per step: inside after 11 more transitions (row 22), 10 after row 12
    assert (table["to_failure"] == 10).all()
    assert table["before_replan"].tolist() == [blind > 10] * len(fired)

    env = EmbeddedEnv(cfg, num_envs=n, seed=3)
    turning = chunked_rollout(env, _straight_then_turn(True, s), s=s, max_steps=60)
    table = event_table(turning, hazard_radius=cfg.hazard_radius, s=s)
    # turning by 90 degrees as soon as a chunk sees it: the first avoiding command is the first replanned one
    assert torch.equal(table["lag"], table["blind"]) and not table["failed"].any()
    summary = summarize_events(table, turning)
    assert summary["hit_rate"] == 0.0 and summary["mean_lag"] == blind and summary["mean_lag_after_replan"] == 0.0


def test_probe_r2_tells_linear_from_hidden_targets():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2000, 6, generator=g)
    assert probe_r2(x, x[:, :2] - 3 * x[:, 2:4]) > 0.999
    assert probe_r2(x, x[:, :1] * x[:, 1:2]) < 0.05  # a product is invisible to a linear probe
    assert probe_r2(x[:, 2:], x[:, :2]) < 0.05  # independent of the features
