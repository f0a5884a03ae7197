"""ChunkSampler and sample_chunks: one encode for K samples, exact analytic answers."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from rfd_torchrl import keys
from rfd_torchrl.flow import prefix_mask
from rfd_torchrl.modules import ChunkSampler, sample_chunks


def test_k_samples_share_one_encode(point_mass_policy):
    policy = point_mass_policy
    td = TensorDict({keys.OBSERVATION: torch.randn(4, 3)}, batch_size=[4])
    out = ChunkSampler(policy, num_samples=32, num_steps=10)(td)
    assert out[keys.ACTION_CHUNK].shape == (4, 32, 6, 2)
    assert policy.encode_calls == 1
    assert policy.velocity_calls == 10  # one batched call per Euler step, not K per step


def test_sampler_reaches_the_analytic_target_in_physical_units(point_mass_policy):
    # The point-mass field integrates exactly to its target in normalised space; the
    # sampler must return it in physical units for any action normalisation.
    policy = point_mass_policy
    policy.set_action_stats(torch.tensor([2.0, -1.0]), torch.tensor([0.5, 4.0]))
    obs = torch.randn(3, 3)
    td = TensorDict({keys.OBSERVATION: obs}, batch_size=[3])
    out = ChunkSampler(policy, num_samples=5, num_steps=7)(td)[keys.ACTION_CHUNK]
    target = policy.unnormalize_action(policy.encode(obs)["target"])
    torch.testing.assert_close(out, target.unsqueeze(1).expand_as(out), atol=1e-4, rtol=1e-4)
    single = ChunkSampler(policy, num_steps=3)(td.clone())[keys.ACTION_CHUNK]
    torch.testing.assert_close(single, target, atol=1e-4, rtol=1e-4)


def test_prefix_clamped_sampling(point_mass_policy):
    policy = point_mass_policy
    ctx = policy.expand_context(policy.encode(torch.randn(2, 3)), 3)
    prefix = torch.randn(2, 3, 6, 2)
    mask = prefix_mask(torch.tensor([[2], [4]]), 6, (2, 3))
    out = sample_chunks(policy, ctx, num_steps=5, prefix=prefix, mask=mask)
    assert torch.equal(out[0, :, :2], prefix[0, :, :2])
    assert torch.equal(out[1, :, :4], prefix[1, :, :4])


def test_seeded_sampling_is_reproducible_and_validated(point_mass_policy):
    from rfd_torchrl.models import MixerFlowPolicy

    torch.manual_seed(0)
    policy = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=6, width=16, depth=1)
    td = TensorDict({keys.OBSERVATION: torch.randn(2, 3)}, batch_size=[2])
    a = ChunkSampler(policy, num_samples=4, generator=torch.Generator().manual_seed(3))(td.clone())
    b = ChunkSampler(policy, num_samples=4, generator=torch.Generator().manual_seed(3))(td.clone())
    assert torch.equal(a[keys.ACTION_CHUNK], b[keys.ACTION_CHUNK])
    with pytest.raises(ValueError, match="0"):
        ChunkSampler(policy, num_samples=0)
    with pytest.raises(ValueError, match=r"\(2, 6, 2\)"):
        sample_chunks(policy, policy.encode(torch.randn(2, 3)), noise=torch.zeros(2, 5, 2))
