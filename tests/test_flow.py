"""Flow core: path identities, time samplers, per-position times, Euler integration."""
from __future__ import annotations

import math

import pytest
import torch

from rfd_torchrl.flow import (
    BetaTime,
    UniformTime,
    align_prefix,
    as_delay,
    euler_integrate,
    euler_invert,
    interpolate,
    make_time_sampler,
    per_position_time,
    predicted_endpoint,
    prefix_mask,
    time_grid,
    velocity_target,
)


def test_path_endpoints_and_target():
    g = torch.Generator().manual_seed(0)
    B, eps = torch.randn(4, 6, 2, generator=g), torch.randn(4, 6, 2, generator=g)
    assert torch.equal(interpolate(B, eps, torch.zeros(4)), B)
    assert torch.equal(interpolate(B, eps, torch.ones(4)), eps)
    tau = torch.rand(4, 6, generator=g)
    z = interpolate(B, eps, tau)
    # Per-position time: each position is its own convex combination.
    torch.testing.assert_close(z[1, 3], tau[1, 3] * eps[1, 3] + (1 - tau[1, 3]) * B[1, 3])
    # dz/dtau along the path is the target, and the endpoint prediction recovers B.
    h = 1e-3
    dz = (interpolate(B, eps, tau + h) - interpolate(B, eps, tau - h)) / (2 * h)
    torch.testing.assert_close(dz, velocity_target(B, eps), atol=1e-3, rtol=1e-3)
    torch.testing.assert_close(predicted_endpoint(z, tau, velocity_target(B, eps)), B, atol=1e-6, rtol=0)


def test_bad_time_shape_is_rejected():
    with pytest.raises(ValueError, match=r"\(4, 7, 1, 1, 1\).*\(4, 6, 2\)"):
        interpolate(torch.zeros(4, 6, 2), torch.zeros(4, 6, 2), torch.zeros(4, 7, 1, 1, 1))


@pytest.mark.parametrize("num_steps", [1, 3, 10])
def test_euler_reaches_point_mass_exactly(num_steps):
    g = torch.Generator().manual_seed(1)
    B = torch.randn(5, 8, 3, generator=g, dtype=torch.float64)
    noise = torch.randn(5, 8, 3, generator=g, dtype=torch.float64)

    def v(z, tau):
        return (z - B) / tau.unsqueeze(-1)

    out = euler_integrate(v, noise, num_steps)
    torch.testing.assert_close(out, B, atol=1e-12, rtol=0)


def test_euler_constant_field_and_inversion_round_trip():
    g = torch.Generator().manual_seed(2)
    c = torch.randn(2, 5, 2, generator=g, dtype=torch.float64)
    x = torch.randn(2, 5, 2, generator=g, dtype=torch.float64)
    # Integrating 1 -> 0 subtracts the constant velocity; inverting 0 -> 1 adds it.
    torch.testing.assert_close(euler_integrate(lambda z, t: c, x, 4), x - c, atol=1e-12, rtol=0)
    torch.testing.assert_close(euler_invert(lambda z, t: c, x, 4), x + c, atol=1e-12, rtol=0)
    # The times the integrators evaluate at.
    seen = []
    euler_integrate(lambda z, t: seen.append(t[0, 0].item()) or c, x, 4)
    assert time_grid(4) == [1.0, 0.75, 0.5, 0.25]
    assert seen == pytest.approx(time_grid(4))
    seen.clear()
    euler_invert(lambda z, t: seen.append(t[0, 0].item()) or c, x, 4)
    assert seen == pytest.approx([0.0, 0.25, 0.5, 0.75])


def test_prefix_clamp_is_bit_exact_and_time_zero():
    g = torch.Generator().manual_seed(3)
    H, A = 10, 2
    d = torch.tensor([0, 3, 7, 10])
    prefix = torch.randn(4, 7, A, generator=g)  # width d_max = 7 < H for rows with d <= 7
    prefix_full = torch.randn(4, H, A, generator=g)
    prefix_full[:, :7] = prefix
    mask = prefix_mask(d, H)
    target = torch.randn(4, H, A, generator=g)
    seen_tau = []

    def v(z, tau):
        seen_tau.append(tau.clone())
        # A field that would move every position if the clamp did not hold it.
        return torch.sin(3 * z) + (z - target[: z.shape[0]]) / tau.clamp_min(0.05).unsqueeze(-1)

    out = euler_integrate(v, torch.randn(4, H, A, generator=g), 10, prefix=prefix_full, mask=mask)
    for i, di in enumerate(d.tolist()):
        assert torch.equal(out[i, :di], prefix_full[i, :di])
    for tau in seen_tau:
        assert torch.equal(tau[mask], torch.zeros(int(mask.sum())))
        assert bool((tau[~mask] > 0).all())
    # A short prefix [*, D, A] with D < H is aligned by padding; positions < d still exact.
    out2 = euler_integrate(v, torch.randn(3, H, A, generator=g), 5, prefix=prefix[:3], mask=mask[:3])
    for i, di in enumerate(d[:3].tolist()):
        assert torch.equal(out2[i, :di], prefix[i, :di])


def test_prefix_clamp_leaves_independent_positions_untouched():
    # With a field acting on each position independently, clamping the prefix must
    # not change the free positions at all.
    g = torch.Generator().manual_seed(4)
    B = torch.randn(3, 6, 2, generator=g, dtype=torch.float64)
    noise = torch.randn(3, 6, 2, generator=g, dtype=torch.float64)

    def v(z, tau):
        return (z - B) / tau.clamp_min(1e-3).unsqueeze(-1)

    mask = prefix_mask(torch.tensor([1, 2, 4]), 6)
    free = euler_integrate(v, noise, 6)
    clamped = euler_integrate(v, noise, 6, prefix=torch.zeros(3, 6, 2, dtype=torch.float64), mask=mask)
    assert torch.equal(clamped[~mask], free[~mask])


def test_prefix_requires_mask_and_valid_steps():
    with pytest.raises(ValueError, match="together"):
        euler_integrate(lambda z, t: z, torch.zeros(1, 4, 2), 3, prefix=torch.zeros(1, 4, 2))
    with pytest.raises(ValueError, match="0"):
        euler_integrate(lambda z, t: z, torch.zeros(1, 4, 2), 0)
    with pytest.raises(ValueError, match="longer"):
        align_prefix(torch.zeros(5, 2), 4)


def _ks(samples: torch.Tensor, cdf) -> float:
    """Kolmogorov-Smirnov distance of ``samples`` to an analytic CDF."""
    x = samples.double().sort().values
    n = x.numel()
    upper = torch.arange(1, n + 1, dtype=torch.float64) / n
    F = cdf(x)
    return float(torch.maximum(upper - F, F - (upper - 1.0 / n)).abs().max())


@pytest.mark.parametrize(
    "alpha, beta, cdf",
    [
        (1.5, 1.0, lambda x: x.pow(1.5)),  # SmolVLA's law: inverse CDF u^(1/1.5)
        (1.0, 3.0, lambda x: 1 - (1 - x).pow(3)),  # inverse CDF 1 - u^(1/3)
        (2.0, 3.0, lambda x: 6 * x**2 - 8 * x**3 + 3 * x**4),  # Gamma-quantile ratio
        (0.5, 0.5, lambda x: 2 / math.pi * torch.asin(x.sqrt())),  # arcsine law, shapes < 1
    ],
)
def test_beta_time_matches_the_analytic_cdf_with_and_without_a_generator(alpha, beta, cdf, monkeypatch):
    # Only public API: the private Gamma sampler must not be reached.
    monkeypatch.setattr(torch, "_standard_gamma", lambda *a, **k: pytest.fail("torch._standard_gamma called"))
    n, bound = 20000, 1.63 / math.sqrt(20000)  # KS critical value at the 1% level
    sampler = BetaTime(alpha=alpha, beta=beta)
    t = sampler((n,), generator=torch.Generator().manual_seed(5))
    assert float(t.min()) >= 0.001 and float(t.max()) <= 1.0
    b = (t - 0.001) / 0.999
    assert _ks(b, cdf) < bound
    assert abs(float(b.double().mean()) - alpha / (alpha + beta)) < 4 * 0.5 / math.sqrt(n)
    # The same generator state gives the same draws; the global RNG path has the same law.
    torch.testing.assert_close(sampler((n,), generator=torch.Generator().manual_seed(5)), t, rtol=0, atol=0)
    torch.manual_seed(0)
    assert _ks((sampler((n,)) - 0.001) / 0.999, cdf) < bound


def test_uniform_time_and_factory():
    t = UniformTime(0.2, 0.4)((1000,), generator=torch.Generator().manual_seed(0))
    assert float(t.min()) >= 0.2 and float(t.max()) <= 0.4
    assert isinstance(make_time_sampler("uniform"), UniformTime)
    with pytest.raises(ValueError, match="'gauss'"):
        make_time_sampler("gauss")
    with pytest.raises(ValueError, match="low=0.5"):
        UniformTime(0.5, 0.1)
    with pytest.raises(ValueError, match="alpha=-1"):
        BetaTime(alpha=-1)


def test_prefix_mask_and_per_position_time_closed_form():
    d = torch.tensor([0, 2, 5])
    mask = prefix_mask(d, 5)
    expected = torch.tensor([[i < dd for i in range(5)] for dd in d.tolist()])
    assert torch.equal(mask, expected)
    tau = torch.tensor([0.3, 0.6, 0.9])
    t = per_position_time(tau, mask)
    for row, dd in enumerate(d.tolist()):
        assert t[row, :dd].eq(0).all() and t[row, dd:].eq(tau[row]).all()
    assert torch.equal(prefix_mask(2, 4, (3,)), torch.tensor([[True, True, False, False]] * 3))
    with pytest.raises(ValueError, match="-1"):
        as_delay(-1, (2,))
    with pytest.raises(TypeError, match="float"):
        as_delay(torch.tensor([1.0]), (1,))
