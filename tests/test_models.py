"""The policy interface and the mixer backbone."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from conftest import generic_mixer
from rfd_torchrl.models import FlowPolicy, MixerFlowPolicy, expand_context


def _policy(**kw):
    return generic_mixer(**{**dict(obs_dim=4, action_dim=2, horizon=10, width=32, depth=2, time_dim=8), **kw})


def test_mixer_is_a_flow_policy_with_arbitrary_batch_dims():
    policy = _policy()
    assert isinstance(policy, FlowPolicy)
    ctx = policy.encode(torch.randn(3, 5, 4))
    assert ctx.batch_size == torch.Size([3, 5])
    v = policy.velocity(torch.randn(3, 5, 10, 2), torch.rand(3, 5, 10), ctx)
    assert v.shape == (3, 5, 10, 2)
    assert policy.features(ctx).shape == (3, 5, policy.feature_dim)


CONFIGS = [dict(patch=1), dict(patch=5), dict(patch=5, time_conditioning="token_adaln")]


@pytest.mark.parametrize("cfg", CONFIGS)
def test_shared_context_over_k_equals_per_sample_calls(cfg):
    # K samples that share one encoded context give the same velocities as K
    # separate calls with their own copy of the context.
    policy = _policy(**cfg)
    obs = torch.randn(3, 4)
    ctx = policy.encode(obs)
    K = 4
    z, tau = torch.randn(3, K, 10, 2), torch.rand(3, K, 10)
    batched = policy.velocity(z, tau, policy.expand_context(ctx, K))
    for k in range(K):
        torch.testing.assert_close(batched[:, k], policy.velocity(z[:, k], tau[:, k], ctx), atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("cfg", CONFIGS)
def test_every_position_time_matters(cfg):
    # Per-position time: changing the time of one position (also inside a patch)
    # changes the output; the network is not reading one time per chunk.
    policy = _policy(**cfg)
    ctx = policy.encode(torch.randn(1, 4))
    z = torch.randn(1, 10, 2)
    tau = torch.full((1, 10), 0.7)
    base = policy.velocity(z, tau, ctx)
    for i in (0, 2, 9):
        t2 = tau.clone()
        t2[0, i] = 0.0
        assert not torch.allclose(policy.velocity(z, t2, ctx), base, atol=1e-4)


def test_expand_context_is_a_view():
    ctx = TensorDict({"embedding": torch.randn(2, 8)}, batch_size=[2])
    ex = expand_context(ctx, 16)
    assert ex["embedding"].stride()[1] == 0
    assert ex["embedding"].data_ptr() == ctx["embedding"].data_ptr()
    with pytest.raises(ValueError, match="0"):
        expand_context(ctx, 0)


def test_action_normalisation_round_trip():
    policy = _policy()
    policy.set_action_stats(torch.tensor([1.0, -2.0]), torch.tensor([0.5, 3.0]))
    a = torch.randn(7, 2)
    torch.testing.assert_close(policy.unnormalize_action(policy.normalize_action(a)), a)
    torch.testing.assert_close(policy.normalize_action(torch.tensor([1.5, 1.0])), torch.tensor([1.0, 1.0]))
    with pytest.raises(ValueError, match="2 entries"):
        policy.set_action_stats(torch.zeros(3), torch.ones(3))


def test_validation_quotes_bad_values():
    with pytest.raises(ValueError, match="patch.*3"):
        MixerFlowPolicy(obs_dim=2, action_dim=2, horizon=10, patch=3)
    with pytest.raises(ValueError, match="'film'"):
        MixerFlowPolicy(obs_dim=2, action_dim=2, horizon=10, time_conditioning="film")
    with pytest.raises(ValueError, match="horizon H.*0"):
        MixerFlowPolicy(obs_dim=2, action_dim=2, horizon=0)
    policy = _policy()
    with pytest.raises(ValueError, match="5 features.*obs_dim=4"):
        policy.encode(torch.randn(2, 5))
    with pytest.raises(TypeError, match="TensorDict"):
        policy.encode(TensorDict({}, batch_size=[2]))
    ctx = policy.encode(torch.randn(2, 4))
    with pytest.raises(ValueError, match=r"\(2, 10\)"):
        policy.velocity(torch.randn(2, 10, 2), torch.rand(2), ctx)


def test_relative_features_are_the_robot_frame_geometry_and_feed_the_encoder():
    import math

    from rfd_torchrl.tasks.embedded.env import RelativeFeatures

    g = torch.Generator().manual_seed(0)
    obs = torch.rand(64, 7, generator=g) * 2 - 1
    obs[:, 6] = (torch.rand(64, generator=g) > 0.5).float()
    f = RelativeFeatures(0.15)(obs)
    p, goal, h, on = obs[:, :2], obs[:, 2:4], obs[:, 4:6], obs[:, 6:7]
    assert torch.equal(f[:, :7], obs)
    assert torch.allclose(f[:, 7:9], goal - p) and torch.allclose(f[:, 9], (goal - p).norm(dim=-1))
    assert torch.allclose(f[:, 10:12], (h - p) * on)
    assert torch.allclose(f[:, 12:13], ((h - p).norm(dim=-1, keepdim=True) - 0.15) * on)
    # the angle from the goal direction to the hazard direction, recovered from (cos, sin)
    angle = torch.atan2(f[:, 14], f[:, 13])
    expected = torch.atan2((h - p)[:, 1], (h - p)[:, 0]) - torch.atan2((goal - p)[:, 1], (goal - p)[:, 0])
    wrapped = torch.remainder(expected - angle + math.pi, 2 * math.pi) - math.pi
    assert torch.allclose(wrapped[on[:, 0] > 0], torch.zeros(int(on.sum())), atol=1e-4)
    assert (f[on[:, 0] == 0, 10:] == 0).all()

    policy = MixerFlowPolicy(obs_dim=7, action_dim=2, horizon=10, width=16, depth=1, patch=5,
                             obs_features=RelativeFeatures(0.15))
    policy.fit_observation_stats(obs)
    assert torch.allclose(policy.obs_encoder.loc, f.mean(0)) and torch.allclose(policy.obs_encoder.scale, f.std(0))
    assert policy.encode(obs)["embedding"].shape == (64, 16)
    copy = MixerFlowPolicy(obs_dim=7, action_dim=2, horizon=10, width=16, depth=1, patch=5,
                           obs_features=RelativeFeatures(0.15))
    copy.load_state_dict(policy.state_dict())
    assert torch.equal(copy.encode(obs)["embedding"], policy.encode(obs)["embedding"])
    with pytest.raises(TypeError, match="out_dim"):
        MixerFlowPolicy(obs_dim=7, action_dim=2, horizon=10, obs_features=torch.nn.Identity())
