"""Resolver scoring, the appendix's multimodal example, training, and the PR actor's safety."""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from rfd_torchrl import keys
from rfd_torchrl.models import MixerFlowPolicy
from rfd_torchrl.modules.propose_resolve import ProposeResolveActor, select_proposals
from rfd_torchrl.modules.resolver import Resolver, gaussian_log_density, standardized_distance
from rfd_torchrl.objectives.resolver import ResolverLoss, resolver_nll, segment_moments
from rfd_torchrl.training import OptimConfig
from loop import train


def _vla(horizon=4, action_dim=2, obs_dim=3):
    torch.manual_seed(0)
    return MixerFlowPolicy(obs_dim=obs_dim, action_dim=action_dim, horizon=horizon, width=16, depth=1)


def _fixed_resolver(vla, loc, scale, s=1):
    """A resolver whose Gaussian is the given constant (zeroed trunk, biases set)."""
    resolver = Resolver(vla, s=s, hidden=(8,))
    with torch.no_grad():
        for p in resolver.head.parameters():
            p.zero_()
        resolver.head.loc_head.bias.copy_(torch.as_tensor(loc, dtype=torch.float32).flatten())
        resolver.head.log_scale_head.bias.copy_(torch.as_tensor(scale, dtype=torch.float32).log().flatten())
    return resolver


def _fixed_proposer(candidates):
    """Writes the same candidate chunks [K, H, A] for every example, reading only o-."""
    return TensorDictModule(
        lambda o: candidates.expand(o.shape[0], *candidates.shape).clone(),
        in_keys=[keys.OBS_MINUS],
        out_keys=[keys.PROPOSALS],
    )


def _handoff(n=1, d=0, obs_dim=3):
    return TensorDict(
        {keys.OBS_MINUS: torch.randn(n, obs_dim), keys.OBS_PLUS: torch.randn(n, obs_dim),
         keys.DELAY: torch.full((n,), d, dtype=torch.long)},
        batch_size=[n],
    )


def test_log_density_ranks_exactly_as_standardized_distance():
    g = torch.Generator().manual_seed(0)
    loc, log_scale = torch.randn(6, 5, 3, generator=g), torch.randn(6, 5, 3, generator=g) * 0.5
    cands = torch.randn(6, 20, 5, 3, generator=g) * 2
    lp = gaussian_log_density(cands, loc, log_scale)
    dist = standardized_distance(cands, loc, log_scale.exp())
    assert torch.equal(lp.argsort(-1, descending=True), dist.argsort(-1))
    # Closed form: log N = -dist/2 - sum log sigma - n/2 log(2 pi).
    n = 15
    expected = -0.5 * dist - log_scale.sum((-2, -1)).unsqueeze(-1) - 0.5 * n * math.log(2 * math.pi)
    torch.testing.assert_close(lp, expected, atol=1e-4, rtol=1e-5)


def test_appendix_multimodal_example():
    """Appendix C: teacher 1/2 N((-1,1), eta^2 I) + 1/2 N((1,1), eta^2 I)."""
    eta = 0.05
    # The moments the resolver fits, estimated from teacher samples, match the closed form.
    g = torch.Generator().manual_seed(1)
    m = 200_000
    comp = torch.where(torch.rand(m, generator=g) < 0.5, -1.0, 1.0)
    samples = torch.stack([comp, torch.ones(m)], -1) + eta * torch.randn(m, 2, generator=g)
    mu, sigma = segment_moments(samples.view(1, m, 1, 2), 1)
    torch.testing.assert_close(mu.flatten(), torch.tensor([0.0, 1.0]), atol=0.01, rtol=0)
    torch.testing.assert_close(sigma.flatten(), torch.tensor([math.sqrt(1 + eta**2), eta]), atol=0.01, rtol=0.01)

    vla = _vla(horizon=1)
    resolver = _fixed_resolver(vla, [0.0, 1.0], [math.sqrt(1 + eta**2), eta])
    cands = torch.tensor([[-1.0, 1.0], [1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]]).view(4, 1, 2)
    td = ProposeResolveActor(_fixed_proposer(cands), resolver, s=1)(_handoff())
    scores = td[keys.RESOLVER_SCORES][0]
    assert int(td[keys.RESOLVER_INDEX][0]) in (0, 1)
    assert min(scores[0], scores[1]) > max(scores[2], scores[3])
    # The penalty of the wrong second coordinate is 4 / eta^2 in distance (2 / eta^2 in log density).
    torch.testing.assert_close(scores[0] - scores[2], torch.tensor(2 / eta**2), rtol=1e-4, atol=0)
    # Adding the mean (0, 1) as a candidate: it ranks first (the limitation the paper states).
    cands5 = torch.cat([cands, torch.tensor([0.0, 1.0]).view(1, 1, 2)])
    td5 = ProposeResolveActor(_fixed_proposer(cands5), resolver, s=1)(_handoff())
    assert int(td5[keys.RESOLVER_INDEX][0]) == 4


def test_segments_start_at_the_delay():
    # The executed continuation is B~[d:d+s]; a candidate that fits the Gaussian only
    # at positions d:d+s must win, per example delay.
    vla = _vla(horizon=6, action_dim=1)
    resolver = _fixed_resolver(vla, torch.zeros(2), torch.full((2,), 0.1), s=2)
    good_at_2 = torch.tensor([5.0, 5.0, 0.0, 0.0, 5.0, 5.0]).view(1, 6, 1)
    good_at_0 = torch.tensor([0.0, 0.0, 5.0, 5.0, 5.0, 5.0]).view(1, 6, 1)
    cands = torch.cat([good_at_0, good_at_2])
    td = _handoff(2)
    td[keys.DELAY] = torch.tensor([0, 2])
    ProposeResolveActor(_fixed_proposer(cands), resolver, s=2)(td)
    assert td[keys.RESOLVER_INDEX].tolist() == [0, 1]
    assert torch.equal(td[keys.ACTION_CHUNK][1], good_at_2[0])


def test_non_finite_proposals_are_never_selected_and_all_bad_raises():
    vla = _vla(horizon=1, action_dim=2)
    resolver = _fixed_resolver(vla, [0.0, 0.0], [1.0, 1.0])
    cands = torch.tensor([[0.0, float("nan")], [3.0, 3.0], [0.0, float("inf")]]).view(3, 1, 2)
    td = ProposeResolveActor(_fixed_proposer(cands), resolver, s=1)(_handoff())
    assert int(td[keys.RESOLVER_INDEX][0]) == 1
    assert torch.isfinite(td[keys.ACTION_CHUNK]).all()
    bad = torch.full((2, 1, 2), float("nan"))
    with pytest.raises(RuntimeError, match="non-finite"):
        ProposeResolveActor(_fixed_proposer(bad), resolver, s=1)(_handoff())
    with pytest.raises(RuntimeError, match="non-finite"):
        select_proposals(torch.full((1, 1, 2, 1), float("nan")), torch.zeros(1, 1))


def test_k1_bypasses_the_resolver_and_features_are_computed_once():
    vla = _vla(horizon=4)
    resolver = Resolver(vla, s=2, hidden=(8,))
    calls = []
    original = vla.encode
    vla.encode = lambda o: calls.append(o.shape) or original(o)
    one = torch.randn(1, 4, 2)
    td = ProposeResolveActor(_fixed_proposer(one), resolver, s=2)(_handoff(3))
    assert calls == [] and torch.equal(td[keys.ACTION_CHUNK][0], one[0])
    many = torch.randn(8, 4, 2)
    ProposeResolveActor(_fixed_proposer(many), resolver, s=2)(_handoff(3))
    assert calls == [torch.Size([3, 3])]  # one encode of o+ for all 8 candidates
    with pytest.raises(ValueError, match="no resolver"):
        ProposeResolveActor(_fixed_proposer(many), None, s=2)(_handoff(3))
    with pytest.raises(ValueError, match="s=3"):
        ProposeResolveActor(_fixed_proposer(many), resolver, s=3)


def test_resolver_learns_observation_dependent_moments():
    # Targets: mu = o[0] * ones, sigma = exp(o[1]) for every coordinate. After training
    # the validation NLL approaches the exact-moment NLL of Gaussian samples.
    torch.manual_seed(0)
    vla = _vla(horizon=4, obs_dim=2)
    resolver = Resolver.with_observation_encoder(vla, 2, s=2, width=32, hidden=(64, 64))
    g = torch.Generator().manual_seed(0)

    def targets(obs):
        loc = obs[:, :1, None].expand(len(obs), 2, 2)
        return loc, obs[:, 1:2, None].exp().expand(len(obs), 2, 2)

    def batch(step):
        obs = torch.rand(128, 2, generator=g) * 2 - 1
        loc, scale = targets(obs)
        return TensorDict({keys.OBS_PLUS: obs, keys.RESOLVER_TARGET_LOC: loc, keys.RESOLVER_TARGET_SCALE: scale}, [128])

    loss = ResolverLoss(resolver)
    train(loss, batch, steps=400, config=OptimConfig(lr=3e-3, warmup_steps=20), progress=False)
    obs = torch.rand(256, 2, generator=g) * 2 - 1
    loc_t, scale_t = targets(obs)
    samples = loc_t.unsqueeze(1) + scale_t.unsqueeze(1) * torch.randn(256, 16, 2, 2, generator=g)
    with torch.no_grad():
        loc, log_scale = resolver.head(resolver.features(obs))
        nll = float(resolver_nll(loc, log_scale, samples))
        exact = float(resolver_nll(loc_t, scale_t.log(), samples))
    assert exact == pytest.approx(0.5 * math.log(2 * math.pi) + 0.5 + float(obs[:, 1].mean()), abs=0.05)
    assert nll < exact + 0.05, (nll, exact)
