"""Shared test fixtures: analytic flow policies with known answers."""
from __future__ import annotations

import pytest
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


@pytest.fixture
def point_mass_policy():
    return PointMassPolicy()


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


def generic_mixer(**kwargs):
    """A seeded ``MixerFlowPolicy`` with every weight perturbed.

    adaLN-Zero makes a fresh network ignore its conditioning; the perturbation gives the
    tests a generic network whose output depends on every input.
    """
    from rfd_torchrl.models import MixerFlowPolicy

    torch.manual_seed(0)
    policy = MixerFlowPolicy(**kwargs)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return policy
