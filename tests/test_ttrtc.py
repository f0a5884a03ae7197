"""TTRTCLoss against a per-sample reference; conditioning inputs; a brief end-to-end fit."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from rfd_torchrl import keys
from rfd_torchrl.data.toy import mode_of, two_mode_chunks
from rfd_torchrl.delays import DelayDistribution
from rfd_torchrl.models import MixerFlowPolicy
from rfd_torchrl.modules.proposers import TTRTCProposer
from rfd_torchrl.objectives import FlowMatchingLoss
from rfd_torchrl.objectives.ttrtc import TTRTCLoss
from rfd_torchrl.training import OptimConfig
from loop import train

H, A = 6, 2


def make_policy(seed=0):
    torch.manual_seed(seed)
    policy = MixerFlowPolicy(obs_dim=3, action_dim=A, horizon=H, width=16, depth=1, obs_hidden=16)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.2 * torch.randn_like(p))
    policy.set_action_stats(torch.tensor([1.0, -0.5]), torch.tensor([2.0, 0.5]))
    return policy


def batch(B=5, d=(0, 1, 3, 5, 2), pad=True, seed=1):
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        {
            keys.OBS_MINUS: torch.randn(B, 3, generator=g),
            keys.DELAY: torch.tensor(d),
            keys.DEMO_CHUNK: torch.randn(B, H, A, generator=g),
            keys.FLOW_NOISE: torch.randn(B, H, A, generator=g),
            keys.FLOW_TIME: torch.rand(B, generator=g),
        },
        batch_size=[B],
    )
    if pad:
        is_pad = torch.zeros(B, H, dtype=torch.bool)
        is_pad[1, 4:] = True
        is_pad[3, 5:] = True  # overlaps nothing of row 3 (d = 5 covers 0:5)
        td[keys.DEMO_IS_PAD] = is_pad
    return td


def reference_loss(policy, td):
    """Per example, Python slicing: clean prefix at tau = 0, regress eps - B on d:H."""
    total, count = 0.0, 0
    for b in range(td.shape[0]):
        d = int(td[keys.DELAY][b])
        chunk = policy.normalize_action(td[keys.DEMO_CHUNK][b])
        eps, tau = td[keys.FLOW_NOISE][b], float(td[keys.FLOW_TIME][b])
        z = torch.cat([chunk[:d], tau * eps[d:] + (1 - tau) * chunk[d:]])
        times = torch.tensor([[0.0] * d + [tau] * (H - d)])
        v = policy.velocity(z[None], times, policy.encode(td[keys.OBS_MINUS][b : b + 1]))[0]
        err = (v - (eps - chunk)).pow(2).mean(-1)
        pad = td.get(keys.DEMO_IS_PAD, torch.zeros(td.shape[0], H, dtype=torch.bool))[b]
        for i in range(d, H):
            if not pad[i]:
                total, count = total + err[i], count + 1
    return total / count


@pytest.mark.parametrize("pad", [True, False])
def test_loss_matches_per_sample_reference(pad):
    policy = make_policy()
    td = batch(pad=pad)
    out = TTRTCLoss(policy)(td)
    torch.testing.assert_close(out["loss_ttrtc"], reference_loss(policy, td), rtol=1e-5, atol=1e-6)
    assert float(out["delay_mean"]) == pytest.approx(11 / 5)
    assert out.batch_size == torch.Size([])


def test_network_sees_clean_prefix_at_time_zero():
    policy = make_policy()
    seen = {}
    inner = policy.velocity

    def spy(z, tau, ctx):
        seen.update(z=z.detach(), tau=tau.detach())
        return inner(z, tau, ctx)

    policy.velocity = spy
    td = batch()
    TTRTCLoss(policy)(td)
    chunk = policy.normalize_action(td[keys.DEMO_CHUNK])
    for b, d in enumerate(td[keys.DELAY].tolist()):
        assert bool((seen["z"][b, :d] == chunk[b, :d]).all())
        assert bool((seen["tau"][b, :d] == 0).all()) and bool((seen["tau"][b, d:] == td[keys.FLOW_TIME][b]).all())


def test_prefix_noise_and_prefix_outputs_do_not_matter():
    policy = make_policy()
    td = batch()
    loss = TTRTCLoss(policy)(td)["loss_ttrtc"]
    td2 = td.clone()
    mask = torch.arange(H) < td[keys.DELAY].unsqueeze(-1)
    td2[keys.FLOW_NOISE] = torch.where(mask.unsqueeze(-1), torch.full_like(td2[keys.FLOW_NOISE], 1e3), td2[keys.FLOW_NOISE])
    torch.testing.assert_close(TTRTCLoss(policy)(td2)["loss_ttrtc"], loss, rtol=0, atol=0)


def test_zero_delay_is_flow_matching():
    policy = make_policy()
    td = batch(d=(0, 0, 0, 0, 0))
    fm = FlowMatchingLoss(policy)
    # At d = 0, o- = o+ and B_D starts at o+'s time: the base loss, pointed at these keys, agrees.
    fm.set_keys(observation=keys.OBS_MINUS, action_chunk=keys.DEMO_CHUNK, action_is_pad=keys.DEMO_IS_PAD)
    torch.testing.assert_close(TTRTCLoss(policy)(td)["loss_ttrtc"], fm(td.exclude(keys.DELAY))["loss_flow"],
                               rtol=1e-6, atol=1e-7)
    with pytest.raises(ValueError, match="delay"):  # a batch with delays stays a handoff batch
        fm(td)


def test_delay_distribution_is_used_only_without_delay_key():
    policy = make_policy()
    seen = {}
    inner = policy.velocity
    policy.velocity = lambda z, tau, ctx: (seen.update(tau=tau.detach()), inner(z, tau, ctx))[1]
    td = batch().exclude(keys.DELAY)
    TTRTCLoss(policy, delay_distribution=DelayDistribution.fixed(2))(td)
    assert bool((seen["tau"][:, :2] == 0).all()) and bool((seen["tau"][:, 2:] > 0).all())
    TTRTCLoss(policy, delay_distribution=DelayDistribution.fixed(2))(batch(d=(4, 4, 4, 4, 4)))
    assert bool((seen["tau"][:, :4] == 0).all())  # the given d wins
    with pytest.raises(KeyError, match="delay"):
        TTRTCLoss(policy)(td)


def test_validation_and_keys():
    policy = make_policy()
    with pytest.raises(ValueError, match="d_max=6"):
        TTRTCLoss(policy, delay_distribution=DelayDistribution.uniform(6))
    with pytest.raises(TypeError, match="int"):
        TTRTCLoss(policy, delay_distribution=3)
    td = batch()
    td[keys.DELAY] = td[keys.DELAY].float()
    with pytest.raises(TypeError, match="float32"):
        TTRTCLoss(policy)(td)
    loss = TTRTCLoss(policy)
    loss.set_keys(delay="d", observation="o")
    td = batch().rename_key_(keys.DELAY, "d").rename_key_(keys.OBS_MINUS, "o")
    torch.testing.assert_close(loss(td)["loss_ttrtc"], TTRTCLoss(policy)(batch())["loss_ttrtc"])
    assert "d" in loss.in_keys
    with pytest.raises(ValueError):
        loss.set_keys(colour="x")




def test_brief_fit_learns_prefix_conditioned_modes(one_thread):
    # Toy two-mode data: the prefix reveals the mode, so a TT-RTC network must continue it.
    torch.manual_seed(0)
    horizon = 8
    data = two_mode_chunks(4096, horizon, weight=0.5, generator=torch.Generator().manual_seed(0))
    policy = MixerFlowPolicy(obs_dim=1, action_dim=2, horizon=horizon, width=32, depth=2, obs_hidden=32)
    delays = DelayDistribution.uniform(3, d_min=1)
    g = torch.Generator().manual_seed(1)

    def batches(step):
        idx = torch.randint(0, 4096, (256,), generator=g)
        ex = data[idx]
        return TensorDict({keys.OBS_MINUS: ex[keys.OBSERVATION], keys.DEMO_CHUNK: ex[keys.ACTION_CHUNK],
                           keys.DELAY: delays.sample((256,), generator=g)}, [256])

    hist = train(TTRTCLoss(policy, time_sampler="uniform"), batches, steps=400,
                 config=OptimConfig(lr=3e-3, warmup_steps=20), log_every=100, progress=False)
    assert hist[-1]["loss_ttrtc"] < 0.5 * hist[0]["loss_ttrtc"]
    test = two_mode_chunks(64, horizon, weight=0.5, generator=torch.Generator().manual_seed(2))
    d = 2
    td = TensorDict({keys.OBS_MINUS: test[keys.OBSERVATION], keys.PREFIX: test[keys.ACTION_CHUNK][:, :d],
                     keys.DELAY: torch.full((64,), d)}, [64])
    out = TTRTCProposer(policy, num_samples=4, generator=torch.Generator().manual_seed(3))(td)[keys.PROPOSALS]
    agree = (mode_of(out[..., d:, :]) == test["mode"].unsqueeze(-1)).float().mean()
    assert agree > 0.9, (float(agree), hist)


def test_reads_demonstrated_chunk_of_a_sampled_handoff_batch():
    """On a sampled handoff batch the loss reads B_D = a_{t-d:t-d+H} at DEMO_CHUNK with o- (the reference's inputs)."""
    from rfd_torchrl.data.demos import Demonstrations
    from rfd_torchrl.data.replay import make_training_buffer

    g = torch.Generator().manual_seed(0)
    eps = [TensorDict({"observation": torch.randn(n, 3, generator=g), "action": torch.randn(n, A, generator=g)}, [n])
           for n in (5, 7)]
    td = make_training_buffer(Demonstrations.from_episodes(eps), horizon=H, delays=DelayDistribution.uniform(4),
                              batch_size=32, seed=0).sample()
    td[keys.FLOW_NOISE] = torch.randn(32, H, A, generator=g)
    td[keys.FLOW_TIME] = torch.rand(32, generator=g)
    assert td[keys.DEMO_IS_PAD].any()  # some chunks run past their episode's end
    policy = make_policy()
    torch.testing.assert_close(TTRTCLoss(policy)(td)["loss_ttrtc"], reference_loss(policy, td), rtol=1e-5, atol=1e-6)


def test_seeded_generator_draws_noise_time_and_delay_whatever_the_global_seed():
    policy = make_policy()
    td = batch().exclude(keys.DELAY)  # the delay is drawn too
    values = []
    for global_seed in (0, 1):
        torch.manual_seed(global_seed)
        before = torch.get_rng_state()
        loss = TTRTCLoss(policy, delay_distribution=DelayDistribution.uniform(3),
                         generator=torch.Generator().manual_seed(5))
        values.append(loss(td)["loss_ttrtc"].detach())
        assert torch.equal(torch.get_rng_state(), before)
    assert torch.equal(values[0], values[1])
