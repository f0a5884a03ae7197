"""FlowMatchingLoss: the paper's objective, keys, padding, and a statistical check."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from conftest import generic_mixer
from rfd_torchrl import keys
from rfd_torchrl.data.toy import mode_of, two_mode_chunks
from rfd_torchrl.models import MixerFlowPolicy
from rfd_torchrl.modules import ChunkSampler
from rfd_torchrl.objectives import FlowMatchingLoss
from rfd_torchrl.training import OptimConfig
from loop import train


def _policy(**kw):
    return generic_mixer(**{**dict(obs_dim=3, action_dim=2, horizon=6, width=16, depth=1, time_dim=8), **kw})


def _batch(n=8, H=6, pad_from=None):
    g = torch.Generator().manual_seed(1)
    td = TensorDict(
        {
            keys.OBSERVATION: torch.randn(n, 3, generator=g),
            keys.ACTION_CHUNK: 3 * torch.randn(n, H, 2, generator=g) + 1,
            keys.FLOW_NOISE: torch.randn(n, H, 2, generator=g),
            keys.FLOW_TIME: torch.rand(n, generator=g),
        },
        batch_size=[n],
    )
    pad = torch.zeros(n, H, dtype=torch.bool)
    if pad_from is not None:
        for i, start in enumerate(pad_from):
            pad[i, start:] = True
    td[keys.ACTION_IS_PAD] = pad
    return td


def test_loss_equals_hand_written_objective_with_padding():
    policy = _policy()
    policy.set_action_stats(torch.tensor([1.0, 0.5]), torch.tensor([3.0, 2.0]))
    td = _batch(pad_from=[6, 6, 4, 2, 6, 5, 6, 1])
    out = FlowMatchingLoss(policy)(td)
    assert out.batch_size == torch.Size([])

    # Reference: loop over examples and valid positions, in normalised action space.
    total, count = 0.0, 0
    ctx = policy.encode(td[keys.OBSERVATION])
    for i in range(8):
        B = (td[keys.ACTION_CHUNK][i] - policy.action_loc) / policy.action_scale
        eps, tau = td[keys.FLOW_NOISE][i], td[keys.FLOW_TIME][i]
        z = tau * eps + (1 - tau) * B
        v = policy.velocity(z[None], tau.expand(1, 6), ctx[i : i + 1])[0]
        for h in range(6):
            if not td[keys.ACTION_IS_PAD][i, h]:
                total = total + ((v[h] - (eps[h] - B[h])) ** 2).mean()
                count += 1
    torch.testing.assert_close(out["loss_flow"], total / count, atol=1e-6, rtol=1e-5)


def test_padded_positions_do_not_count_and_all_padded_is_zero():
    policy = _policy()
    td = _batch()
    loss_fn = FlowMatchingLoss(policy)
    td_all = td.clone()
    td_all[keys.ACTION_IS_PAD] = torch.ones(8, 6, dtype=torch.bool)
    assert float(loss_fn(td_all)["loss_flow"].detach()) == 0.0
    # Without a mask entry every position counts.
    no_mask = td.exclude(keys.ACTION_IS_PAD)
    torch.testing.assert_close(loss_fn(no_mask)["loss_flow"], loss_fn(td)["loss_flow"])


def test_loss_draws_noise_and_time_when_absent_and_backpropagates():
    policy = _policy()
    td = _batch().exclude(keys.FLOW_NOISE, keys.FLOW_TIME)
    loss = FlowMatchingLoss(policy, time_sampler="uniform")(td)["loss_flow"]
    loss.backward()
    assert all(p.grad is not None for p in policy.parameters() if p.requires_grad)


def test_set_keys_renames_and_unknown_raises():
    policy = _policy()
    loss_fn = FlowMatchingLoss(policy)
    td = _batch()
    renamed = TensorDict(
        {"obs": td[keys.OBSERVATION], "acts": td[keys.ACTION_CHUNK], "pad": td[keys.ACTION_IS_PAD],
         "n": td[keys.FLOW_NOISE], "t": td[keys.FLOW_TIME]},
        batch_size=[8],
    )
    expected = loss_fn(td)["loss_flow"]
    loss_fn.set_keys(observation="obs", action_chunk="acts", action_is_pad="pad", noise="n", flow_time="t")
    assert loss_fn.in_keys == ["obs", "acts", "pad", "n", "t"]
    torch.testing.assert_close(loss_fn(renamed)["loss_flow"], expected)
    with pytest.raises(ValueError, match="not_a_key"):
        loss_fn.set_keys(not_a_key="x")
    with pytest.raises(TypeError, match="Linear"):
        FlowMatchingLoss(torch.nn.Linear(2, 2))


def test_trained_policy_reproduces_both_modes_in_proportion():
    """A flow policy trained on a 70/30 two-mode dataset samples both modes ~70/30.

    Honest statistical check with a fixed seed: 2,000 samples give a binomial
    standard error of 0.01; we allow 0.06 for model error. Samples must also sit on
    the modes (no averaged chunks between them).
    """
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    H = 8
    data = two_mode_chunks(4096, H, weight=0.7, sigma=0.05, generator=gen)
    policy = MixerFlowPolicy(obs_dim=1, action_dim=2, horizon=H, width=32, depth=2, time_dim=16)
    flat = data[keys.ACTION_CHUNK].flatten(0, 1)
    policy.set_action_stats(flat.mean(0), flat.std(0))
    loss_fn = FlowMatchingLoss(policy)

    def batch(step):
        return data[torch.randint(0, 4096, (256,), generator=gen)]

    train(loss_fn, batch, steps=600, config=OptimConfig(lr=2e-3, warmup_steps=50), progress=False)
    obs = torch.rand(40, 1, generator=gen) * 1.6 - 0.8
    sampler = ChunkSampler(policy, num_samples=50, num_steps=10, generator=gen)
    samples = sampler(TensorDict({keys.OBSERVATION: obs}, batch_size=[40]))[keys.ACTION_CHUNK]
    right = float(mode_of(samples).float().mean())
    print(f"right-mode fraction {right:.3f}")
    assert abs(right - 0.7) < 0.06, right
    # On-mode: |mean x| near 0.75 (the modes' mean x), not near 0.
    mean_x = samples[..., 0].mean(-1).abs()
    assert float((mean_x - 0.75).abs().median()) < 0.1
    assert float((mean_x < 0.3).float().mean()) < 0.03
    # The second coordinate follows the observation at the first position.
    assert float((samples[..., 0, 1] - obs).abs().median()) < 0.15


def test_handoff_batch_is_refused_with_the_key_and_the_loss_to_use():
    from rfd_torchrl.data.demos import Demonstrations
    from rfd_torchrl.data.replay import make_training_buffer
    from rfd_torchrl.delays import DelayDistribution

    eps = [TensorDict({"observation": torch.randn(n, 3), "action": torch.randn(n, 2)}, [n]) for n in (8, 9)]
    handoff = make_training_buffer(Demonstrations.from_episodes(eps), horizon=6, delays=DelayDistribution.uniform(3),
                                   batch_size=4, seed=0).sample()
    loss_fn = FlowMatchingLoss(_policy())
    # Even with the root keys filled in, the handoff entries mark a batch whose chunk starts at t - d.
    handoff[keys.OBSERVATION] = handoff[keys.OBS_PLUS]
    handoff[keys.ACTION_CHUNK] = handoff[keys.DEMO_CHUNK]
    with pytest.raises(ValueError, match=r"\('handoff', '\w+'\).*TTRTCLoss.*make_training_buffer"):
        loss_fn(handoff)
    with pytest.raises(ValueError, match="'delay'"):
        loss_fn(_batch().update({keys.DELAY: torch.zeros(8, dtype=torch.long)}))


def test_every_loss_declares_its_in_and_out_keys():
    import copy

    from rfd_torchrl.modules.resolver import Resolver
    from rfd_torchrl.objectives import ResolverLoss, RFDLoss, TeacherSampleLoss, TTRTCLoss

    policy = _policy()
    g = torch.Generator().manual_seed(0)
    handoff = TensorDict({keys.OBS_MINUS: torch.randn(4, 3, generator=g), keys.OBS_PLUS: torch.randn(4, 3, generator=g),
                          keys.PREFIX: torch.randn(4, 2, 2, generator=g), keys.DELAY: torch.tensor([0, 1, 2, 2]),
                          keys.DEMO_CHUNK: torch.randn(4, 6, 2, generator=g),
                          keys.TEACHER_CHUNK: torch.randn(4, 6, 2, generator=g)}, [4])
    resolver_td = TensorDict({keys.OBS_PLUS: torch.randn(4, 3), keys.RESOLVER_TARGET_LOC: torch.zeros(4, 3, 2),
                              keys.RESOLVER_TARGET_SCALE: torch.ones(4, 3, 2)}, [4])
    cases = [
        (FlowMatchingLoss(policy), _batch(), ["loss_flow"]),
        (TTRTCLoss(policy), handoff, ["loss_ttrtc", "delay_mean"]),
        (TeacherSampleLoss(policy), handoff, ["loss_tss", "delay_mean"]),
        (RFDLoss(policy, copy.deepcopy(policy)), handoff, ["loss_rfd", "teacher_target_norm"]),
        (ResolverLoss(Resolver(policy, s=3, hidden=(8,))), resolver_td, ["loss_loc", "loss_log_scale"]),
    ]
    for loss_fn, td, out in cases:
        assert loss_fn.out_keys == out, type(loss_fn).__name__
        result = loss_fn(td)
        assert list(result.keys()) == out and result.batch_size == torch.Size([])
        # in_keys: exactly the renamable keys; the entries the loss needs are among them.
        assert loss_fn.in_keys == [getattr(loss_fn.tensor_keys, f) for f in loss_fn.tensor_keys.__dataclass_fields__]
        assert set(loss_fn.in_keys) & set(td.keys(True, True))
        loss_fn.set_keys(**{next(iter(loss_fn.tensor_keys.__dataclass_fields__)): "renamed"})
        assert "renamed" in loss_fn.in_keys
    # TT-RTC reads the demonstrated chunk of a handoff tuple, TSS / RFD do not.
    assert keys.DEMO_CHUNK in TTRTCLoss(policy).in_keys
    assert keys.DEMO_CHUNK not in TeacherSampleLoss(policy).in_keys
    assert keys.DEMO_CHUNK not in RFDLoss(policy, copy.deepcopy(policy)).in_keys
