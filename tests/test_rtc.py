"""RTC: closed-form weights, per-sample reference VJP, Jacobian variants, prefix matching, and from reset."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from policies import ConstantFieldPolicy, MixturePolicy, generic_mixer, random_mixer
from rfd_torchrl import keys
from rfd_torchrl.envs.delay import DelayTransform
from rfd_torchrl.envs.delay_strategies import TraceDelay
from envs import IntegratorEnv
from rfd_torchrl.modules import ProposeResolveActor
from rfd_torchrl.flow import (
    align_prefix,
    predicted_endpoint,
    rtc_guidance_weight,
    rtc_guided_velocity,
    rtc_prefix_weights,
    rtc_sample,
    time_grid,
)
from rfd_torchrl.modules.proposers import NaiveAsyncProposer, RTCConfig, RTCProposer


def handoff(policy, batch=2, d=(1, 3), seed=1):
    g = torch.Generator().manual_seed(seed)
    H, A = policy.horizon, policy.action_dim
    obs_dim = getattr(policy, "obs_dim", 1)
    return TensorDict(
        {
            keys.OBS_MINUS: torch.randn(batch, obs_dim, generator=g),
            keys.OBS_PLUS: torch.randn(batch, obs_dim, generator=g),
            keys.PREFIX: torch.randn(batch, max(d), A, generator=g),
            keys.DELAY: torch.tensor(d),
            keys.PREV_CHUNK: torch.randn(batch, H, A, generator=g),
            keys.PREV_VALID: torch.ones(batch, H, dtype=torch.bool),
        },
        batch_size=[batch],
    )


# -- weights ----------------------------------------------------------------------------
def reference_weight(i, d, s, H, schedule):
    start, end = min(d, H - s), H - s
    if i >= end:
        return 0.0
    if schedule == "ones":
        return 1.0
    if schedule == "zeros":
        return 1.0 if i < start else 0.0
    w = min(max((start - 1 - i) / (end - start + 1) + 1, 0.0), 1.0)
    return w * (math.exp(w) - 1) / (math.e - 1) if schedule == "exp" else w


@pytest.mark.parametrize("schedule", ["exp", "linear", "ones", "zeros"])
@pytest.mark.parametrize("d,s,H", [(0, 10, 50), (5, 10, 50), (10, 25, 50), (3, 4, 8), (1, 1, 4), (4, 4, 8)])
def test_prefix_weights_closed_form(schedule, d, s, H):
    got = rtc_prefix_weights(d, H, s, schedule)
    want = torch.tensor([reference_weight(i, d, s, H, schedule) for i in range(H)])
    torch.testing.assert_close(got, want, rtol=1e-6, atol=1e-7)
    if schedule in ("exp", "linear"):
        assert bool((got[:d] == 1).all())  # w_i = 1 on the prefix
    assert bool((got[H - s :] == 0).all())


def test_prefix_weights_per_element_delay():
    d = torch.tensor([[0, 2], [5, 7]])
    got = rtc_prefix_weights(d, 20, 6, "exp")
    assert got.shape == (2, 2, 20)
    for idx in [(0, 0), (0, 1), (1, 0), (1, 1)]:
        torch.testing.assert_close(got[idx], rtc_prefix_weights(int(d[idx]), 20, 6, "exp"))


def test_guidance_weight_closed_form():
    beta = 10.0
    for tau in [1.0, 0.9, 0.7, 0.5, 0.3, 0.1, 0.05]:
        t = 1 - tau
        if t == 0:
            want = beta
        else:
            r2 = (1 - t) ** 2 / (t**2 + (1 - t) ** 2)
            want = min(beta, (1 - t) / (t * r2))
        assert float(rtc_guidance_weight(torch.tensor(tau), beta)) == pytest.approx(want, rel=1e-5)
    assert float(rtc_guidance_weight(0.5, 1.5)) == pytest.approx(1.5)  # clipped at beta


def test_validation_messages():
    with pytest.raises(ValueError, match="'cubic'"):
        rtc_prefix_weights(1, 8, 2, "cubic")
    with pytest.raises(ValueError, match="got 9"):
        rtc_prefix_weights(1, 8, 9)
    with pytest.raises(ValueError, match="-1"):
        RTCConfig(s=4, max_guidance_weight=-1)
    with pytest.raises(ValueError, match="s=9"):
        RTCProposer(random_mixer(), RTCConfig(s=9))
    td = handoff(random_mixer(), d=(1, 5))  # d = 5 > s = 3
    with pytest.raises(ValueError, match=r"\[0, 3\].*\[1, 5\]"):
        RTCProposer(random_mixer(), RTCConfig(s=3))(td)


# -- the guided step against a per-sample reference -------------------------------------
def reference_guided_velocity(policy, obs, z, tau, Y, w, beta, stop_gradient=False):
    """One sample at a time, with the explicit Jacobian matrix."""
    ctx = policy.encode(obs[None])
    tau_vec = torch.full((1, z.shape[0]), tau)

    def endpoint(zz):
        return predicted_endpoint(zz[None], tau_vec, policy.velocity(zz[None], tau_vec, ctx))[0]

    with torch.no_grad():
        v = policy.velocity(z[None], tau_vec, ctx)[0]
        b_hat = endpoint(z)
    c = w[:, None] * (Y - b_hat)
    if stop_gradient:
        g = c
    else:
        jac = torch.autograd.functional.jacobian(endpoint, z)  # [H, A, H, A]
        g = torch.einsum("ijkl,ij->kl", jac, c)
    t = 1 - tau
    gw = beta if t == 0 else min(beta, (1 - t) / (t * ((1 - t) ** 2 / (t**2 + (1 - t) ** 2))))
    return v - gw * g


@pytest.mark.parametrize("stop_gradient", [False, True])
def test_guided_velocity_matches_per_sample_loop(stop_gradient):
    policy = random_mixer()
    B, K, H, A = 2, 3, policy.horizon, policy.action_dim
    obs = torch.randn(B, 3)
    z = torch.randn(B, K, H, A)
    Y = torch.randn(B, K, H, A)
    w = rtc_prefix_weights(torch.tensor([1, 3]), H, 3).unsqueeze(1).expand(B, K, H)
    ctx = policy.expand_context(policy.encode(obs), K)
    for tau in [1.0, 0.6, 0.2]:
        tau_t = torch.full((B, K, H), tau)
        with torch.no_grad():  # gradients must be switched on inside
            got = rtc_guided_velocity(
                lambda zz, tt: policy.velocity(zz, tt, ctx), z, tau_t, Y, w, max_guidance_weight=10.0,
                stop_gradient=stop_gradient,
            )
        for b in range(B):
            for k in range(K):
                want = reference_guided_velocity(policy, obs[b], z[b, k], tau, Y[b, k], w[b, k], 10.0, stop_gradient)
                torch.testing.assert_close(got[b, k], want, rtol=1e-4, atol=1e-5)


def test_proposer_matches_per_sample_euler_loop():
    policy = random_mixer()
    cfg = RTCConfig(s=3, max_guidance_weight=10.0)
    K, N = 3, 4
    td = handoff(policy, d=(1, 3))
    out = RTCProposer(policy, cfg, num_samples=K, num_steps=N, generator=torch.Generator().manual_seed(7))(td.clone())
    noise = torch.randn(2, K, policy.horizon, policy.action_dim, generator=torch.Generator().manual_seed(7))
    H = policy.horizon
    for b in range(2):
        d = int(td[keys.DELAY][b])
        P = policy.normalize_action(td[keys.PREFIX][b, :d])
        Y = policy.normalize_action(td[keys.PREV_CHUNK][b]).clone()
        Y[:d] = P  # the proposer writes P into Y[0:d]
        w = torch.tensor([reference_weight(i, d, 3, H, "exp") for i in range(H)])
        for k in range(K):
            z = noise[b, k]
            for tau in time_grid(N):
                z = z - reference_guided_velocity(policy, td[keys.OBS_MINUS][b], z, tau, Y, w, 10.0) / N
            torch.testing.assert_close(out[keys.PROPOSALS][b, k], policy.unnormalize_action(z), rtol=1e-4, atol=1e-4)


# -- full Jacobian versus stop-gradient --------------------------------------------------
def _rtc_both(policy, td):
    outs = []
    for stop in (False, True):
        cfg = RTCConfig(s=3, stop_gradient=stop)
        prop = RTCProposer(policy, cfg, num_samples=2, num_steps=5, generator=torch.Generator().manual_seed(3))
        outs.append(prop(td.clone())[keys.PROPOSALS])
    return outs


def test_full_jacobian_differs_on_nonlinear_network():
    full, stop = _rtc_both(random_mixer(), handoff(random_mixer()))
    assert (full - stop).abs().max() > 1e-2


def test_full_jacobian_equals_stop_gradient_for_unit_jacobian():
    policy = ConstantFieldPolicy(horizon=8, action_dim=2)
    full, stop = _rtc_both(policy, handoff(policy))
    torch.testing.assert_close(full, stop, rtol=1e-6, atol=1e-6)


# -- grad modes --------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["grad", "no_grad", "inference_mode"])
def test_runs_under_any_grad_mode(mode):
    policy = random_mixer()
    td = handoff(policy)
    prop = RTCProposer(policy, RTCConfig(s=3), num_samples=2, num_steps=3,
                       generator=torch.Generator().manual_seed(0))
    ref = prop(td.clone())[keys.PROPOSALS]
    prop.generator.manual_seed(0)
    ctx = {"grad": torch.enable_grad, "no_grad": torch.no_grad, "inference_mode": torch.inference_mode}[mode]
    with ctx():
        out = prop(td.clone())[keys.PROPOSALS]
    assert not out.requires_grad
    torch.testing.assert_close(out, ref)
    assert all(p.grad is None for p in policy.parameters())


# -- behaviour: RTC matches the prefix far better than naive sampling --------------------
def test_rtc_reduces_prefix_mismatch_versus_naive():
    torch.manual_seed(0)
    H, A, s = 16, 2, 4
    frac = torch.linspace(0, 1, H)
    means = torch.stack([torch.stack([frac, -frac], -1), torch.stack([-frac, frac], -1)])  # two modes
    policy = MixturePolicy(means, sigma=0.2)
    B, K, d = 16, 8, 4
    obs = torch.rand(B, 1) * 0.4 - 0.2
    chunk = means[0] + obs[:, None, :1]  # the previous plan followed mode 0
    chunk = chunk + 0.2 * torch.randn(B, H, A)
    prev = torch.cat([chunk[:, s:], chunk[:, -1:].expand(B, s, A)], dim=1)  # aligned: Y[i] = old[i + s]
    td = TensorDict(
        {keys.OBS_MINUS: obs, keys.PREFIX: prev[:, :d], keys.DELAY: torch.full((B,), d), keys.PREV_CHUNK: prev,
         keys.PREV_VALID: torch.ones(B, H, dtype=torch.bool)},
        batch_size=[B],
    )
    rtc = RTCProposer(policy, RTCConfig(s=s), num_samples=K, generator=torch.Generator().manual_seed(1))
    naive = NaiveAsyncProposer(policy, num_samples=K, generator=torch.Generator().manual_seed(1))
    P = td[keys.PREFIX].unsqueeze(1)
    err_rtc = (rtc(td.clone())[keys.PROPOSALS][:, :, :d] - P).abs().mean()
    err_naive = (naive(td.clone())[keys.PROPOSALS][:, :, :d] - P).abs().mean()
    assert err_naive > 5 * err_rtc, (float(err_naive), float(err_rtc))  # measured: 0.43 vs 0.061


def test_rtc_ignores_obs_plus():
    policy = random_mixer()
    td = handoff(policy)
    prop = RTCProposer(policy, RTCConfig(s=3), num_samples=2, num_steps=3)
    assert keys.OBS_PLUS not in prop.in_keys
    prop.generator = torch.Generator().manual_seed(5)
    a = prop(td.clone())[keys.PROPOSALS]
    td2 = td.clone()
    td2[keys.OBS_PLUS] = td2[keys.OBS_PLUS] + 100.0
    prop.generator.manual_seed(5)
    torch.testing.assert_close(prop(td2)[keys.PROPOSALS], a, rtol=0, atol=0)


def test_zero_delay_and_zeros_schedule_is_unguided_for_untargeted_positions():
    # With w = 0 everywhere (zeros schedule, d = 0) RTC reduces to plain sampling.
    policy = random_mixer()
    td = handoff(policy, d=(0, 0))
    td[keys.PREFIX] = torch.zeros(2, 0, 2)
    rtc = RTCProposer(policy, RTCConfig(s=3, schedule="zeros"), num_samples=2, num_steps=4,
                      generator=torch.Generator().manual_seed(2))
    naive = NaiveAsyncProposer(policy, num_samples=2, num_steps=4, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(rtc(td.clone())[keys.PROPOSALS], naive(td.clone())[keys.PROPOSALS], rtol=1e-5, atol=1e-6)


# -- through the delay transform, from reset ---------------------------------------------


def _delayed_env(strategy, s=3, H=8, n=3, **kw):
    base = IntegratorEnv(n, 2, max_steps=40, init_scale=1.0, fail_bound=50.0, event_kick=0.0, seed=4, **kw)
    return TransformedEnv(base, DelayTransform(strategy, s=s, H=H, seed=0))


def _mixer2():
    policy = generic_mixer(scale=0.3, obs_dim=2, action_dim=2, horizon=8, width=16, depth=2, obs_hidden=16)
    policy.set_action_stats(torch.tensor([0.5, -1.0]), torch.tensor([2.0, 0.5]))
    return policy


def test_first_chunk_after_reset_is_unguided():
    """At reset Y is the neutral action with no previous plan: RTC must equal unguided sampling.

    Before ``PREV_VALID`` existed, the EXP weights of positions ``0 .. H-s`` were near 1 at
    reset and pulled the first chunk towards zero actions; forcing the mask on reproduces
    that bias, so the test would catch its return.
    """
    policy, env = _mixer2(), _delayed_env(2)
    td = env.reset()
    assert not td[keys.PREV_VALID].any()
    rtc = RTCProposer(policy, RTCConfig(s=3), num_samples=4, generator=torch.Generator().manual_seed(7))
    naive = NaiveAsyncProposer(policy, num_samples=4, generator=torch.Generator().manual_seed(7))
    got = rtc(td.clone())[keys.PROPOSALS]
    torch.testing.assert_close(got, naive(td.clone())[keys.PROPOSALS], rtol=1e-5, atol=1e-5)
    forced = td.clone().set(keys.PREV_VALID, torch.ones_like(td[keys.PREV_VALID]))
    rtc.generator.manual_seed(7)
    biased = rtc(forced)[keys.PROPOSALS]
    guided = slice(0, 8 - 3)  # positions with nonzero weights, guided towards the neutral Y = 0
    assert biased[..., guided, :].abs().mean() < 0.5 * got[..., guided, :].abs().mean()


def test_padded_positions_of_a_shrinking_delay_are_never_guided():
    """With ``d = 3`` then ``d' = 0``, ``Y[2:]`` lies past the previous chunk's end: padding.

    Changing ``Y`` there must not change RTC's proposals at all; changing it on a valid,
    guided position must.
    """
    policy, env = _mixer2(), _delayed_env(TraceDelay([3, 0]))
    td = env.reset()
    td[keys.ACTION_CHUNK] = torch.randn(3, 8, 2)
    td = env.step_mdp(env.step(td))  # d = 3 announced
    td[keys.ACTION_CHUNK] = torch.randn(3, 8, 2)
    td = env.step_mdp(env.step(td))  # executed with d = 3, d' = 0 announced
    valid = td[keys.PREV_VALID]
    assert td[keys.DELAY].tolist() == [0, 0, 0] and valid[:, :2].all() and not valid[:, 2:].any()
    rtc = RTCProposer(policy, RTCConfig(s=3), num_samples=2, generator=torch.Generator())

    def propose(prev):
        rtc.generator.manual_seed(3)
        return rtc(td.clone().set(keys.PREV_CHUNK, prev))[keys.PROPOSALS]

    ref = propose(td[keys.PREV_CHUNK])
    padded = td[keys.PREV_CHUNK].clone()
    padded[:, 2:] = 1e3
    torch.testing.assert_close(propose(padded), ref, rtol=0, atol=0)
    real = td[keys.PREV_CHUNK].clone()
    real[:, 1] += 5.0  # position 1 < H - s is valid and weighted
    assert (propose(real) - ref).abs().max() > 1e-2


def test_closed_loop_rtc_from_reset():
    """A user's loop: RTC (K = 1) through the delay transform for several handoffs from reset.

    The first chunk equals an unguided sample from the same noise; every later chunk
    continues the committed prefix far more closely than naive sampling does.
    """
    torch.manual_seed(0)
    H, s, d = 16, 4, 4
    frac = torch.linspace(0, 1, H)
    means = 0.3 * torch.stack([torch.stack([frac, -frac], -1), torch.stack([-frac, frac], -1)])
    policy = MixturePolicy(means, sigma=0.2)
    env = _delayed_env(d, s=s, H=H, n=8)
    rtc = RTCProposer(policy, RTCConfig(s=s), num_samples=1, generator=torch.Generator().manual_seed(1))
    naive = NaiveAsyncProposer(policy, num_samples=1, generator=torch.Generator().manual_seed(1))
    actor = ProposeResolveActor(rtc, None, s=s)
    inputs = []

    def recording_actor(td):
        inputs.append(td.clone())
        return actor(td)

    roll = env.rollout(5, recording_actor, break_when_any_done=False)
    first = naive(inputs[0].clone())[keys.PROPOSALS][:, 0]
    torch.testing.assert_close(roll[keys.ACTION_CHUNK][:, 0], first, rtol=1e-5, atol=1e-5)
    err_rtc, err_naive = [], []
    for m in range(1, 5):
        P = inputs[m][keys.PREFIX]
        err_rtc.append((roll[keys.ACTION_CHUNK][:, m, :d] - P).abs().mean())
        err_naive.append((naive(inputs[m].clone())[keys.PROPOSALS][:, 0, :d] - P).abs().mean())
    assert torch.stack(err_naive).mean() > 3 * torch.stack(err_rtc).mean(), (err_naive, err_rtc)


def test_rtc_after_partial_resets_with_a_varying_delay():
    """Envs that failed at different times are reset alone: their next chunk must ignore ``Y``.

    Through the transform with a delay trace (3, 1, 2, 0, ...), every handoff an actor sees
    right after a partial reset (``step_count == 0`` while other envs go on) gives the same
    RTC proposals whatever ``Y`` holds; handoffs with a real previous plan depend on it.
    """
    policy = _mixer2()
    base = IntegratorEnv(6, 2, max_steps=40, init_scale=1.5, fail_bound=2.0, event_kick=0.0, seed=1)
    env = TransformedEnv(base, DelayTransform(TraceDelay([3, 1, 2, 0]), s=3, H=8, seed=0))
    rtc = RTCProposer(policy, RTCConfig(s=3), num_samples=2, generator=torch.Generator())
    inputs = []

    def actor(td):
        inputs.append(td.clone())
        rtc.generator.manual_seed(len(inputs))
        return td.set(keys.ACTION_CHUNK, rtc(td.clone())[keys.PROPOSALS][:, 0])

    env.rollout(8, actor, break_when_any_done=False)
    fresh_seen = guided_seen = 0
    for m, td in enumerate(inputs[1:], start=1):
        fresh = td["step_count"].squeeze(-1) == 0
        other = td.clone().set(keys.PREV_CHUNK, td[keys.PREV_CHUNK] + 3.0)
        rtc.generator.manual_seed(100 + m)
        a = rtc(td.clone())[keys.PROPOSALS]
        rtc.generator.manual_seed(100 + m)
        b = rtc(other)[keys.PROPOSALS]
        if fresh.any() and not fresh.all():
            torch.testing.assert_close(a[fresh], b[fresh], rtol=0, atol=0)
            fresh_seen += int(fresh.sum())
        live = ~fresh & (td[keys.DELAY] > 0)
        if live.any():
            assert (a[live] - b[live]).abs().amax() > 1e-3
            guided_seen += 1
    assert fresh_seen > 0 and guided_seen > 0
