"""Shared test fixtures; the analytic policies themselves live in :mod:`policies`."""
from __future__ import annotations

import pytest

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
