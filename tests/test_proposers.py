"""Proposer interface, synchronous / naive / TT-RTC / PAINT against per-sample references."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from rfd_torchrl import keys
from rfd_torchrl.flow import time_grid
from policies import MixturePolicy, random_mixer
from rfd_torchrl.models import MixerFlowPolicy
from rfd_torchrl.modules import TakeProposal
from rfd_torchrl.modules.proposers import (
    NaiveAsyncProposer,
    PAINTProposer,
    ProposerKeys,
    RTCConfig,
    RTCProposer,
    SynchronousProposer,
    TTRTCProposer,
)

N = 4


def handoff(policy, d=(1, 3), d_max=4, seed=1):
    g = torch.Generator().manual_seed(seed)
    B, H, A = len(d), policy.horizon, policy.action_dim
    obs_dim = getattr(policy, "obs_dim", 1)
    return TensorDict(
        {
            keys.OBS_MINUS: torch.randn(B, obs_dim, generator=g),
            keys.OBS_PLUS: torch.randn(B, obs_dim, generator=g),
            keys.PREFIX: torch.randn(B, d_max, A, generator=g),
            keys.DELAY: torch.tensor(d),
            keys.PREV_CHUNK: torch.randn(B, H, A, generator=g),
            keys.PREV_VALID: torch.ones(B, H, dtype=torch.bool),
        },
        batch_size=[B],
    )


def seeded(cls, policy, *args, K=3, seed=7, **kw):
    return cls(policy, *args, num_samples=K, num_steps=N, generator=torch.Generator().manual_seed(seed), **kw)


def same_noise(policy, B, K=3, seed=7):
    return torch.randn(B, K, policy.horizon, policy.action_dim, generator=torch.Generator().manual_seed(seed))


def ref_integrate(policy, obs, z, prefix=None, d=0):
    """One sample, Python slicing: clamp ``z[:d] = P`` with ``tau = 0`` before every step."""
    ctx = policy.encode(obs[None])
    H = policy.horizon
    for tau in time_grid(N):
        if d:
            z = torch.cat([prefix[:d], z[d:]])
        tau_vec = torch.tensor([[0.0] * d + [tau] * (H - d)])
        z = z - policy.velocity(z[None], tau_vec, ctx)[0] / N
    return torch.cat([prefix[:d], z[d:]]) if d else z


def ref_invert(policy, obs, x):
    ctx = policy.encode(obs[None])
    for k in range(N):
        x = x + policy.velocity(x[None], torch.full((1, policy.horizon), k / N), ctx)[0] / N
    return x


ASYNC = [
    lambda p: seeded(NaiveAsyncProposer, p),
    lambda p: seeded(TTRTCProposer, p),
    lambda p: seeded(PAINTProposer, p),
    lambda p: seeded(RTCProposer, p, RTCConfig(s=3)),
]


# -- interface -----------------------------------------------------------------------------
@pytest.mark.parametrize("make", ASYNC)
def test_async_proposers_never_read_obs_plus(make):
    policy = random_mixer()
    td = handoff(policy)
    prop = make(policy)
    assert keys.OBS_PLUS not in prop.in_keys and prop.out_keys == [keys.PROPOSALS]
    out = prop(td.clone())[keys.PROPOSALS]
    assert out.shape == (2, 3, policy.horizon, policy.action_dim)
    prop.generator.manual_seed(7)
    td2 = td.clone()
    td2[keys.OBS_PLUS] = td2[keys.OBS_PLUS] * -3 + 10
    torch.testing.assert_close(prop(td2)[keys.PROPOSALS], out, rtol=0, atol=0)
    prop.generator.manual_seed(7)
    td3 = td.clone()
    td3[keys.OBS_MINUS] = td3[keys.OBS_MINUS] + 1.0  # but o- matters
    assert (prop(td3)[keys.PROPOSALS] - out).abs().max() > 1e-3


@pytest.mark.parametrize("make", ASYNC[1:])
def test_padding_is_never_read(make):
    policy = random_mixer()
    td = handoff(policy, d=(1, 3), d_max=4)
    out = make(policy)(td.clone())[keys.PROPOSALS]
    td[keys.PREFIX][0, 1:] = float("nan")
    td[keys.PREFIX][1, 3:] = float("nan")
    td[keys.PREV_CHUNK][:, 5:] = float("nan")  # RTC's Y past H - s (s = 3) is unused
    torch.testing.assert_close(make(policy)(td)[keys.PROPOSALS], out, rtol=0, atol=0)


@pytest.mark.parametrize("cls,obs_key", [(SynchronousProposer, keys.OBS_PLUS), (NaiveAsyncProposer, keys.OBS_MINUS)])
def test_unconditioned_proposers_read_one_observation_and_match_reference(cls, obs_key):
    # The synchronous actor reads only o+; naive async only o- (and ignores P).
    policy = random_mixer()
    td = handoff(policy)
    prop = seeded(cls, policy)
    assert prop.in_keys == [obs_key]
    out = prop(td.clone())[keys.PROPOSALS]
    noise = same_noise(policy, 2)
    for b in range(2):
        for k in range(3):
            want = policy.unnormalize_action(ref_integrate(policy, td[obs_key][b], noise[b, k]))
            torch.testing.assert_close(out[b, k], want, rtol=1e-5, atol=1e-5)


def test_keys_and_validation():
    policy = random_mixer()
    td = handoff(policy).rename_key_(keys.OBS_MINUS, "obs")
    prop = seeded(TTRTCProposer, policy, tensor_keys=ProposerKeys(observation="obs", proposals="props"))
    assert prop(td)["props"].shape == (2, 3, 8, 2)
    with pytest.raises(ValueError, match="colour"):
        prop.set_keys(colour="x")
    with pytest.raises(ValueError, match="got 0"):
        NaiveAsyncProposer(policy, num_samples=0)
    with pytest.raises(TypeError, match="Linear"):
        NaiveAsyncProposer(torch.nn.Linear(2, 2))
    bad = handoff(policy, d=(1, 5), d_max=4)
    with pytest.raises(ValueError, match=r"\[0, 4\].*\[1, 5\]"):
        seeded(PAINTProposer, policy)(bad)
    bad[keys.DELAY] = torch.tensor([1.0, 2.0])
    with pytest.raises(TypeError, match="float32"):
        seeded(TTRTCProposer, policy)(bad)
    bad = handoff(policy)
    bad[keys.PREFIX] = torch.zeros(2, 4, 3)
    with pytest.raises(ValueError, match=r"\(2, 4, 3\)"):
        seeded(TTRTCProposer, policy)(bad)


def test_take_proposal():
    td = TensorDict({keys.PROPOSALS: torch.randn(3, 2, 5, 4)}, batch_size=[3])
    torch.testing.assert_close(TakeProposal(1)(td)[keys.ACTION_CHUNK], td[keys.PROPOSALS][:, 1])
    with pytest.raises(ValueError, match="proposal 2"):
        TakeProposal(2)(td)
    with pytest.raises(ValueError, match="-1"):
        TakeProposal(-1)


# -- TT-RTC ----------------------------------------------------------------------------------
def test_ttrtc_matches_reference_and_prefix_is_exact():
    policy = random_mixer()
    td = handoff(policy, d=(0, 1, 3, 4), d_max=4)
    out = seeded(TTRTCProposer, policy)(td.clone())[keys.PROPOSALS]
    noise = same_noise(policy, 4)
    for b in range(4):
        d = int(td[keys.DELAY][b])
        P = td[keys.PREFIX][b]
        assert bool((out[b, :, :d] == P[:d]).all())  # bit for bit, physical units
        for k in range(3):
            want = ref_integrate(policy, td[keys.OBS_MINUS][b], noise[b, k], policy.normalize_action(P), d)
            torch.testing.assert_close(out[b, k, d:], policy.unnormalize_action(want)[d:], rtol=1e-5, atol=1e-5)


def two_mode_policy(H=12):
    frac = torch.linspace(0, 1, H)
    means = torch.stack([torch.stack([frac, -frac], -1), torch.stack([-frac, frac], -1)])
    return MixturePolicy(means, sigma=0.1), means


def test_ttrtc_continuation_follows_the_prefix_mode():
    policy, means = two_mode_policy()
    B, d = 8, 3
    td = TensorDict(
        {keys.OBS_MINUS: torch.zeros(B, 1), keys.PREFIX: means[1, :d].expand(B, d, 2).clone(),
         keys.DELAY: torch.full((B,), d)},
        batch_size=[B],
    )
    out = TTRTCProposer(policy, num_samples=16, num_steps=10, generator=torch.Generator().manual_seed(0))(td)
    mode1 = (out[keys.PROPOSALS][..., d:, 0].mean(-1) < 0)  # mode 1 has negative x
    assert bool(mode1.all())


# -- PAINT -------------------------------------------------------------------------------------
def test_paint_makes_exactly_3n_velocity_calls():
    policy = random_mixer()
    calls = []
    inner = policy.velocity
    policy.velocity = lambda z, tau, ctx: (calls.append(z.shape), inner(z, tau, ctx))[1]
    seeded(PAINTProposer, policy, K=5)(handoff(policy))
    assert len(calls) == 3 * N and all(s == (2, 5, 8, 2) for s in calls)  # K batched in every call


def test_paint_matches_per_sample_reference():
    policy = random_mixer()
    td = handoff(policy, d=(0, 2, 4), d_max=4)
    out = seeded(PAINTProposer, policy)(td.clone())[keys.PROPOSALS]
    noise = same_noise(policy, 3)
    for b in range(3):
        d = int(td[keys.DELAY][b])
        obs, P = td[keys.OBS_MINUS][b], policy.normalize_action(td[keys.PREFIX][b])
        for k in range(3):
            first = ref_integrate(policy, obs, noise[b, k])
            if d == 0:
                want = first
            else:
                eps_star = ref_invert(policy, obs, torch.cat([P[:d], first[d:]]))
                want = ref_integrate(policy, obs, torch.cat([eps_star[:d], noise[b, k, d:]]))
            torch.testing.assert_close(out[b, k], policy.unnormalize_action(want), rtol=1e-4, atol=1e-4)


def test_paint_zero_delay_returns_first_pass():
    policy = random_mixer()
    td = handoff(policy, d=(0, 0))
    paint = seeded(PAINTProposer, policy)(td.clone())[keys.PROPOSALS]
    naive = seeded(NaiveAsyncProposer, policy)(td.clone())[keys.PROPOSALS]
    torch.testing.assert_close(paint, naive, rtol=0, atol=0)


def test_paint_prefix_matches_up_to_inversion_error():
    # Per-position independent flow (one Gaussian mode): PAINT's prefix is an
    # invert-then-integrate round trip of P, exact as N grows.
    H, d, B, K = 12, 3, 8, 8
    mean = torch.stack([torch.linspace(0.5, 1.0, H), -torch.linspace(0, 1, H)], -1)
    policy = MixturePolicy(mean[None], sigma=0.3)
    policy.set_action_stats(torch.tensor([0.2, 0.0]), torch.tensor([1.5, 0.8]))
    torch.manual_seed(0)
    P = policy.unnormalize_action(mean[:d] + 0.3 * torch.randn(B, d, 2))
    td = TensorDict({keys.OBS_MINUS: torch.zeros(B, 1), keys.PREFIX: P, keys.DELAY: torch.full((B,), d)}, [B])
    errors = {}
    for name, cls in [("paint", PAINTProposer), ("naive", NaiveAsyncProposer)]:
        for steps in (10, 50):
            prop = cls(policy, num_samples=K, num_steps=steps, generator=torch.Generator().manual_seed(1))
            out = prop(td.clone())[keys.PROPOSALS]
            errors[name, steps] = float((out[:, :, :d] - P.unsqueeze(1)).abs().mean())
    assert errors["naive", 50] > 10 * errors["paint", 50], errors
    assert errors["paint", 50] < 0.4 * errors["paint", 10], errors  # O(1/N) inversion error
