"""Pooled comparisons over a delay grid (``rfd_torchrl.eval.pooled``, exported by ``rfd_torchrl.eval``) against references.

References: Agresti's (2002, Table 10.1) presidential-approval pairs with the exact binomial tail computed
here; brute-force enumeration of every sign pattern and of every bootstrap resample; the Mantel-Haenszel
statistic for matched pairs built pair by pair; an integer convolution of the sign-flip distribution; a
Monte Carlo power check of Connor's sample size with an exact McNemar test written here.
"""
from __future__ import annotations

import itertools
import math
from fractions import Fraction

import numpy as np
import pytest
import torch

from rfd_torchrl.eval.stats import mcnemar_exact
from rfd_torchrl.eval.pooled import (
    PooledComparison,
    episode_differences,
    mcnemar_sample_size,
    pooled_contrast,
    pooled_difference,
    pooled_retention,
    sign_flip_power,
)


def _binomial_two_sided(b: int, c: int) -> float:
    """Exact two-sided McNemar p: ``min(1, 2 P(X <= min(b, c)))``, ``X ~ Bin(b + c, 1/2)``, as a fraction."""
    m = b + c
    if m == 0:
        return 1.0
    return float(min(Fraction(1), Fraction(2 * sum(math.comb(m, j) for j in range(min(b, c) + 1)), 2**m)))


def _sign_flip_by_enumeration(values) -> float:
    """``P(|sum s_u v_u| >= |sum v_u|)`` over all ``2^m`` sign patterns of every unit (zeros included)."""
    v = [float(x) for x in values]
    t = abs(sum(v))
    patterns = itertools.product((1, -1), repeat=len(v))
    hits = sum(abs(sum(s * x for s, x in zip(signs, v))) >= t - 1e-9 for signs in patterns)
    return hits / 2 ** len(v)


def _quantile(sorted_values, q):
    """Inverse empirical CDF ``F^{-1}(q)`` of an exact, equally weighted distribution."""
    return sorted_values[max(math.ceil(q * len(sorted_values) - 1e-12), 1) - 1]


def _random_grid(gen, shape, p):
    return (torch.rand(shape, generator=gen) < p).int()


# ----------------------------------------------------------------------------- published example
def test_agresti_presidential_approval_mcnemar():
    """Agresti (2002) Table 10.1: 794 approve twice, 150 approve then not, 86 not then approve, 570 never."""
    a = [1] * 794 + [1] * 150 + [0] * 86 + [0] * 570
    b = [1] * 794 + [0] * 150 + [1] * 86 + [0] * 570
    r = pooled_difference([a], [b], clusters="none", resamples=200)
    assert r.strata == 1 and r.episodes == 1600 and r.discordant == (150, 86)
    assert r.estimate == pytest.approx((150 - 86) / 1600, abs=1e-15)
    assert r.per_stratum == pytest.approx(((150 - 86) / 1600,))
    exact = _binomial_two_sided(150, 86)
    assert r.p_value == pytest.approx(exact, rel=1e-12)
    chi2 = (150 - 86) ** 2 / (150 + 86)
    assert chi2 == pytest.approx(17.36, abs=0.01)
    p_chi2 = math.erfc(math.sqrt(chi2 / 2))  # chi-square, 1 df: ~3.1e-5
    assert 1e-5 < r.p_value < 1e-4 and 0.3 < r.p_value / p_chi2 < 3
    assert "McNemar" in r.test
    # One stratum clustered by episode: D_i in {-1, 0, 1}, the sign-flip test is the same binomial.
    e = pooled_difference([a], [b], resamples=200)
    assert e.p_value == pytest.approx(exact, rel=1e-12) and "sign-flip" in e.test
    assert e.interval.low < e.estimate < e.interval.high


# ----------------------------------------------------------------------------- brute force
def test_sign_flip_exact_matches_enumeration():
    a = [[1, 1, 1, 0, 1], [1, 1, 0, 0, 1]]
    b = [[0, 0, 1, 1, 0], [0, 1, 0, 1, 1]]
    d = [sum(a[k][i] - b[k][i] for k in range(2)) for i in range(5)]
    assert d == [2, 1, 0, -2, 1]
    r = pooled_difference(a, b, resamples=200)
    assert r.p_value == _sign_flip_by_enumeration(d)
    assert "exact" in r.test and r.estimate == pytest.approx(sum(d) / 10)
    # Per-(delay, episode) contrasts with unequal magnitudes (clusters="none"): all 2^8 patterns.
    x = [[[1, 0, 1, 1], [0, 1, 1, 0]], [[0, 0, 1, 0], [1, 1, 0, 0]], [[1, 1, 0, 0], [0, 0, 0, 1]]]
    coef = (2.0, -1.0, 0.5)
    units = [sum(c * x[k][dd][i] for k, c in enumerate(coef)) for dd in range(2) for i in range(4)]
    rc = pooled_contrast(x, coef, clusters="none", resamples=200)
    assert rc.p_value == pytest.approx(_sign_flip_by_enumeration(units), abs=1e-15)


def test_sign_flip_monte_carlo_against_exact_convolution():
    """Over 20 nonzero unequal D_i: Monte Carlo p within 4 SE of the exact distribution (integer convolution)."""
    gen = torch.Generator().manual_seed(3)
    a, b = _random_grid(gen, (3, 60), 0.6), _random_grid(gen, (3, 60), 0.45)
    d = [int(v) for v in (a - b).sum(0)]
    assert sum(v != 0 for v in d) > 20 and len({abs(v) for v in d if v}) > 1
    counts = {0: 1}
    for v in d:  # distribution of sum s_i d_i over all sign patterns, exact integer counts
        nxt: dict[int, int] = {}
        for s, w in counts.items():
            for t in (s + v, s - v):
                nxt[t] = nxt.get(t, 0) + w
        counts = nxt
    exact = sum(w for s, w in counts.items() if abs(s) >= abs(sum(d))) / 2 ** len(d)
    B = 20_000
    r = pooled_difference(a, b, resamples=B, seed=1)
    assert "Monte Carlo" in r.test
    assert abs(r.p_value - exact) < 4 * math.sqrt(exact * (1 - exact) / B) + 2 / B
    assert np.array_equal(episode_differences(a, b).numpy(), np.array(d, dtype=float))


def test_episode_bootstrap_matches_all_resamples():
    """n = 4: all 4^4 column resamples give the exact bootstrap distribution of the pooled difference."""
    a = np.array([[1, 1, 0, 1], [1, 0, 1, 1]])
    b = np.array([[0, 1, 0, 0], [0, 0, 0, 1]])
    exact = sorted(float((a[:, idx] - b[:, idx]).mean()) for idx in itertools.product(range(4), repeat=4))
    r = pooled_difference(a, b, resamples=20_000, seed=2)
    assert r.estimate == pytest.approx(float((a - b).mean()))
    for bound, q in ((r.interval.low, 0.025), (r.interval.high, 0.975)):
        assert _quantile(exact, q - 0.01) - 1e-12 <= bound <= _quantile(exact, q + 0.01) + 1e-12


def test_stratified_bootstrap_matches_all_resamples():
    """clusters="none": each stratum resampled on its own; all (3^3)^2 resamples of a [2, 3] grid."""
    a = np.array([[1, 1, 0], [1, 0, 1]])
    b = np.array([[0, 1, 0], [0, 0, 0]])
    v = a - b
    per_stratum = [[float(v[dd, list(idx)].mean()) for idx in itertools.product(range(3), repeat=3)] for dd in range(2)]
    exact = sorted((x + y) / 2 for x in per_stratum[0] for y in per_stratum[1])
    r = pooled_difference(a, b, clusters="none", resamples=20_000, seed=4)
    for bound, q in ((r.interval.low, 0.025), (r.interval.high, 0.975)):
        assert _quantile(exact, q - 0.01) - 1e-12 <= bound <= _quantile(exact, q + 0.01) + 1e-12
    assert "stratified" in r.interval.method


# ----------------------------------------------------------------------------- Mantel-Haenszel for matched pairs
def test_mantel_haenszel_matched_pairs_is_pooled_mcnemar():
    gen = torch.Generator().manual_seed(5)
    a, b = _random_grid(gen, (3, 40), 0.55), _random_grid(gen, (3, 40), 0.4)
    r = pooled_difference(a, b, clusters="none", resamples=200)
    per_b = [sum(int(a[d, i] == 1 and b[d, i] == 0) for i in range(40)) for d in range(3)]
    per_c = [sum(int(a[d, i] == 0 and b[d, i] == 1) for i in range(40)) for d in range(3)]
    assert r.discordant == (sum(per_b), sum(per_c))
    # MH chi-square with every pair (d, i) its own 2x2 stratum (rows: method, columns: success / failure).
    num, var = 0.0, 0.0
    for d, i in itertools.product(range(3), range(40)):
        m1 = int(a[d, i]) + int(b[d, i])  # successes in this matched set of 2
        num += int(a[d, i]) - m1 / 2
        var += m1 * (2 - m1) / 4  # hypergeometric variance: r1 r2 m1 m2 / (N^2 (N - 1)), N = 2
    bb, cc = r.discordant
    assert num**2 / var == pytest.approx((bb - cc) ** 2 / (bb + cc), rel=1e-12)
    concatenated = mcnemar_exact(a.flatten().tolist(), b.flatten().tolist())
    assert r.p_value == concatenated.p_value == pytest.approx(_binomial_two_sided(bb, cc), rel=1e-12)


# ----------------------------------------------------------------------------- contrasts and retention
@pytest.mark.parametrize("clusters", ["episode", "none"])
def test_two_outcome_contrast_equals_difference(clusters):
    gen = torch.Generator().manual_seed(6)
    a, b = _random_grid(gen, (3, 60), 0.6), _random_grid(gen, (3, 60), 0.5)
    d = pooled_difference(a, b, clusters=clusters, resamples=500, seed=7)
    c = pooled_contrast([a, b], [1, -1], clusters=clusters, resamples=500, seed=7)
    assert (c.interval.estimate, c.interval.low, c.interval.high) == pytest.approx(
        (d.interval.estimate, d.interval.low, d.interval.high), abs=1e-12)
    assert c.p_value == pytest.approx(d.p_value, rel=1e-12, abs=1e-15)
    assert c.per_stratum == pytest.approx(d.per_stratum)
    assert c.estimate == pytest.approx(float((a - b).double().mean()))


def test_constant_contrast_has_zero_width_and_mapping_order():
    ones, zeros = np.ones((3, 25), dtype=int), np.zeros((3, 25), dtype=int)
    r = pooled_contrast([ones, zeros, zeros, ones], (1, -1, -1, 1), resamples=300)
    assert (r.estimate, r.interval.low, r.interval.high) == (2.0, 2.0, 2.0)
    # Mappings are ordered by delay, whatever the insertion order.
    a = {7: [1, 1, 1, 1], 5: [0, 0, 0, 0]}
    b = {5: [0, 0, 0, 0], 7: [0, 0, 0, 0]}
    m = pooled_difference(a, b, resamples=200)
    assert m.delays == (5, 7) and m.per_stratum == (0.0, 1.0)
    assert m.as_dict()["delays"] == [5, 7]


def test_retention():
    gen = torch.Generator().manual_seed(8)
    ref = _random_grid(gen, (50,), 0.7)
    same = pooled_retention(ref.expand(4, 50), ref, resamples=300)
    assert (same.estimate, same.interval.low, same.interval.high) == (1.0, 1.0, 1.0)
    assert same.per_stratum == (1.0,) * 4 and same.p_value is None
    method = _random_grid(gen, (4, 50), 0.5)
    r = pooled_retention(method, ref.tolist(), resamples=500)
    rates = [sum(row) / 50 for row in method.tolist()]
    p_ref = sum(ref.tolist()) / 50
    assert r.estimate == pytest.approx(sum(rates) / 4 / p_ref)
    assert r.per_stratum == pytest.approx(tuple(x / p_ref for x in rates))
    assert r.interval.low < r.estimate < r.interval.high
    # A rare reference: resamples without a success are dropped, the interval stays finite.
    rare = pooled_retention([[1, 0, 0, 0, 0, 0]], [1, 0, 0, 0, 0, 0], resamples=500)
    assert math.isfinite(rare.interval.high) and rare.estimate == 1.0


def test_as_dict_is_plain():
    import json

    r = pooled_difference(np.array([[1, 0, 1], [1, 1, 0]]), [[0, 0, 1], [1, 0, 0]], resamples=200)
    d = r.as_dict()
    assert isinstance(r, PooledComparison) and json.loads(json.dumps(d)) == d
    assert d["discordant"] == [2, 0] and d["per_stratum"] == pytest.approx([1 / 3, 1 / 3])
    assert d["estimate"] == r.estimate and d["p_value"] == r.p_value and d["clusters"] == "episode"
    import rfd_torchrl.eval as evaluation

    assert set(evaluation.__all__) >= {"PooledComparison", "pooled_difference", "pooled_contrast", "pooled_retention",
                                  "mcnemar_sample_size", "sign_flip_power", "episode_differences"}


# ----------------------------------------------------------------------------- sample size and power
def test_connor_sample_size_gives_its_power():
    """Simulate studies of n pairs with (p10, p01) = (0.25, 0.10); the exact McNemar test at 0.05 has ~80% power."""
    p10, p01 = 0.25, 0.10
    n = mcnemar_sample_size(p10 - p01, p10 + p01)
    assert n == mcnemar_sample_size(p01 - p10, p10 + p01)
    gen = torch.Generator().manual_seed(9)
    u = torch.rand(3000, n, generator=gen)
    bs, cs = (u < p10).sum(1).tolist(), ((u >= p10) & (u < p10 + p01)).sum(1).tolist()
    cache: dict = {}
    rejected = sum(cache.setdefault((b, c), _binomial_two_sided(b, c)) <= 0.05 for b, c in zip(bs, cs))
    assert abs(rejected / 3000 - 0.8) < 0.05
    # The pilot-based sign-flip power (one delay, D_i = +-1) agrees at the same n.
    pilot = [1.0] * 25 + [-1.0] * 10 + [0.0] * 65
    assert abs(sign_flip_power(pilot, n, draws=2000) - 0.8) < 0.05
    assert sign_flip_power(pilot, 4 * n, draws=500) > 0.99
    assert sign_flip_power([0.0, 0.0], 50) == 0.0


@pytest.mark.parametrize("kwargs, quoted", [
    (dict(delta=0.0, discordance=0.3), "delta=0.0"),
    (dict(delta=0.4, discordance=0.3), "delta=0.4"),
    (dict(delta=0.2, discordance=1.2), "discordance=1.2"),
    (dict(delta=0.2, discordance=0.3, power=1.5), "1.5"),
    (dict(delta=0.2, discordance=0.3, level=95), "95"),
    (dict(delta=float("nan"), discordance=0.3), "nan"),
])
def test_sample_size_errors(kwargs, quoted):
    with pytest.raises(ValueError, match="got") as err:
        mcnemar_sample_size(**kwargs)
    assert quoted in str(err.value)


# ----------------------------------------------------------------------------- errors
def test_input_errors_name_the_value():
    grid = [[1, 0, 1, 0, 1]] * 2
    with pytest.raises(ValueError, match=r"\(2, 5\).*\(3, 5\)"):
        pooled_difference(grid, [[1, 0, 1, 0, 1]] * 3)
    with pytest.raises(ValueError, match=r"\[6\] only in a and \[7\] only in b"):
        pooled_difference({5: [1, 0], 6: [1, 1]}, {5: [1, 0], 7: [0, 0]})
    with pytest.raises(ValueError, match="the value 2.0"):
        pooled_difference([[1, 2, 0]], [[1, 0, 0]])
    with pytest.raises(ValueError, match="1.5"):
        pooled_difference(grid, grid, level=1.5)
    with pytest.raises(ValueError, match="'pairs'"):
        pooled_difference(grid, grid, clusters="pairs")
    with pytest.raises(ValueError, match=r"shape \(5,\)"):
        pooled_difference([1, 0, 1, 0, 1], [1, 0, 1, 0, 1])
    with pytest.raises(ValueError, match="'mapping'"):
        pooled_difference({5: [1, 0]}, [[1, 0]])
    with pytest.raises(ValueError, match=r"\{5: 2, 6: 3\}"):
        pooled_difference({5: [1, 0], 6: [1, 1, 0]}, {5: [1, 0], 6: [1, 1, 0]})
    with pytest.raises(ValueError, match="50"):
        pooled_difference(grid, grid, resamples=50)
    with pytest.raises(ValueError, match="got 1 for 2"):
        pooled_contrast([grid, grid], [1])
    with pytest.raises(ValueError, match="'x'"):
        pooled_contrast([grid, grid], [1, "x"])
    with pytest.raises(ValueError, match=r"p_ref = 0 on 5 episodes"):
        pooled_retention(grid, [0, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="got 4 values"):
        pooled_retention(grid, [1, 0, 1, 0])
    with pytest.raises(ValueError, match="the value 0.5"):
        pooled_retention(grid, [1, 0.5, 1, 0, 1])
    with pytest.raises(ValueError, match="n must be an int >= 1, got 0"):
        sign_flip_power([1.0, -1.0], 0)
