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
