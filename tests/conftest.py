"""Shared test fixtures; the analytic policies themselves live in :mod:`policies`."""
from __future__ import annotations

import pytest
import torch

from policies import (  # noqa: F401  (re-exported: tests import them from conftest or policies)
    ConstantFieldPolicy,
    GaussianPolicy,
    MixturePolicy,
    PointMassPolicy,
    generic_mixer,
    random_mixer,
)


@pytest.fixture
def point_mass_policy():
    return PointMassPolicy()


@pytest.fixture
def one_thread():
    """One intra-op thread for small models: on a shared 2-core machine a second thread only adds contention."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
