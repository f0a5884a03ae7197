"""Analytic flow policies with known answers, shared by the tests (one copy of each).

* :class:`PointMassPolicy`: data is one chunk ``target(o)`` with certainty;
* :class:`GaussianPolicy`: ``B ~ N(mu(o), diag(std^2))``;
* :class:`MixturePolicy`: a chunk-level Gaussian mixture, exact with per-position times
  (so also the ideal prefix-conditioned network);
* :class:`ConstantFieldPolicy`: ``v = tau c(o)``, whose endpoint has a unit Jacobian;
* :func:`generic_mixer` / :func:`random_mixer`: seeded mixers with perturbed weights.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict

from rfd_torchrl.models import FlowPolicy


class PointMassPolicy(FlowPolicy):
    """The exact flow field of a point mass: data is the chunk ``target(obs)`` with certainty.

    On the path ``z = tau eps + (1 - tau) B`` the velocity is ``(z - B) / tau``, so
    Euler integration from any noise reaches ``B`` exactly (the standard check of
    flow-matching solvers). ``target(obs)`` is a fixed linear map of the observation
    in normalised action space. Counts ``encode`` and ``velocity`` calls.
    """

    def __init__(self, obs_dim: int = 3, action_dim: int = 2, horizon: int = 6):
        super().__init__(horizon=horizon, action_dim=action_dim)
        g = torch.Generator().manual_seed(123)
        self.register_buffer("weight", torch.randn(obs_dim, horizon * action_dim, generator=g))
        self.encode_calls = 0
        self.velocity_calls = 0

    @property
    def feature_dim(self) -> int:
        return self.horizon * self.action_dim

    def encode(self, observation):
        self.encode_calls += 1
        target = (observation @ self.weight).reshape(*observation.shape[:-1], self.horizon, self.action_dim)
        return TensorDict({"target": target}, batch_size=observation.shape[:-1])

    def velocity(self, z, tau, context):
        self.velocity_calls += 1
        return (z - context["target"]) / tau.unsqueeze(-1).clamp_min(1e-12)

    def features(self, context):
        return context["target"].flatten(-2)


class GaussianPolicy(FlowPolicy):
    """The exact flow field of a Gaussian chunk law ``B ~ N(mu(o), diag(s^2))`` (normalised units).

    With ``z = tau eps + (1 - tau) B`` the conditional mean velocity is
    ``E[eps - B | z] = -mu + (tau - (1 - tau) s^2) / (tau^2 + (1 - tau)^2 s^2) (z - (1 - tau) mu)``,
    per coordinate and per position's own ``tau``. ``mu(o)`` is linear in ``o``.
    """

    def __init__(self, obs_dim: int = 2, action_dim: int = 2, horizon: int = 6, std: float = 0.5):
        super().__init__(horizon=horizon, action_dim=action_dim)
        g = torch.Generator().manual_seed(7)
        self.register_buffer("weight", torch.randn(obs_dim, horizon * action_dim, generator=g))
        self.std = std

    @property
    def feature_dim(self) -> int:
        return self.horizon * self.action_dim

    def encode(self, observation):
        mu = (observation @ self.weight).reshape(*observation.shape[:-1], self.horizon, self.action_dim)
        return TensorDict({"mu": mu}, batch_size=observation.shape[:-1])

    def sample_exact(self, observation, generator=None):
        mu = self.encode(observation)["mu"]
        return mu + self.std * torch.randn(mu.shape, generator=generator)

    def velocity(self, z, tau, context):
        mu, s2 = context["mu"], self.std**2
        t = tau.unsqueeze(-1)
        gain = (t - (1 - t) * s2) / (t**2 + (1 - t) ** 2 * s2)
        return -mu + gain * (z - (1 - t) * mu)

    def features(self, context):
        return context["mu"].flatten(-2)


def generic_mixer(*, scale: float = 0.1, seed: int = 0, **kwargs):
    """A seeded ``MixerFlowPolicy`` with every weight perturbed by ``scale`` standard normals.

    adaLN-Zero makes a fresh network ignore its conditioning; the perturbation gives the
    tests a generic network whose output depends on every input.
    """
    from rfd_torchrl.models import MixerFlowPolicy

    torch.manual_seed(seed)
    policy = MixerFlowPolicy(**kwargs)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(scale * torch.randn_like(p))
    return policy


def random_mixer(horizon: int = 8, action_dim: int = 2, seed: int = 0):
    """A strongly perturbed ``MixerFlowPolicy`` (every block nonlinear) with non-trivial action statistics."""
    policy = generic_mixer(scale=0.3, seed=seed, obs_dim=3, action_dim=action_dim, horizon=horizon, width=16, depth=2,
                           obs_hidden=16)
    policy.set_action_stats(torch.tensor([0.5, -1.0])[:action_dim], torch.tensor([2.0, 0.5])[:action_dim])
    return policy


class MixturePolicy(FlowPolicy):
    """Exact flow of a chunk-level Gaussian mixture ``sum_m pi_m N(mu_m + o, sigma^2 I)``.

    Per-position times are handled exactly (a clean position at ``tau = 0`` conditions
    the mode posterior), so it is also the ideal prefix-conditioned network.
    """

    def __init__(self, means: torch.Tensor, sigma: float = 0.1, weights=None):
        super().__init__(horizon=means.shape[-2], action_dim=means.shape[-1])
        self.register_buffer("means", means)
        w = torch.full((means.shape[0],), 1.0 / means.shape[0]) if weights is None else torch.as_tensor(weights)
        self.register_buffer("log_pi", w.log())
        self.sigma = sigma

    def encode(self, observation):
        return TensorDict({"mu": self.means + observation[..., None, None, :1]}, batch_size=observation.shape[:-1])

    def velocity(self, z, tau, context):
        mu, t = context["mu"], tau[..., None, :, None]
        var = t**2 + (1 - t) ** 2 * self.sigma**2
        diff = z.unsqueeze(-3) - (1 - t) * mu
        logp = self.log_pi - 0.5 * (diff**2 / var + var.log()).sum((-1, -2))
        r = logp.softmax(-1)[..., None, None]
        return (r * (t * diff / var - (mu + (1 - t) * self.sigma**2 * diff / var))).sum(-3)

    def features(self, context):
        return context["mu"].flatten(-3)


class ConstantFieldPolicy(FlowPolicy):
    """``v = tau * c(o)``, independent of ``z``: the endpoint has unit Jacobian."""

    def __init__(self, horizon=6, action_dim=2):
        super().__init__(horizon=horizon, action_dim=action_dim)

    def encode(self, observation):
        scale = torch.arange(1.0, self.horizon + 1).unsqueeze(-1)
        c = observation[..., None, :1].expand(*observation.shape[:-1], self.horizon, self.action_dim) * scale
        return TensorDict({"c": c}, batch_size=observation.shape[:-1])

    def velocity(self, z, tau, context):
        return tau.unsqueeze(-1) * context["c"] + 0.0 * z

    def features(self, context):
        return context["c"].flatten(-2)
