"""Intervals and paired tests (``rfd_torchrl.eval.stats``) against independent references.

References: hand-computed values and the standard library, brute-force inversion of the
score test (Wilson), enumeration of every sign pattern of the discordant pairs
(McNemar), published values (Newcombe, Bonett-Price), exact symmetries, and coverage on
simulated data with fixed seeds.
"""
from __future__ import annotations

import itertools
import math
import statistics

import numpy as np
import pytest
import torch

from rfd_torchrl.eval.stats import (
    Interval,
    bonett_price_ratio_interval,
    compare_success,
    independent_difference,
    mcnemar_exact,
    mean_confidence_interval,
    mean_interval,
    mean_sem,
    newcombe_paired_interval,
    normal_quantile,
    paired_bootstrap,
    paired_mean_difference,
    success_contrast,
    wilson_interval,
)

Z95 = statistics.NormalDist().inv_cdf(0.975)


def _table(n11, n10, n01, n00):
    """Paired outcomes with the given 2x2 counts (both, only a, only b, neither)."""
    a = [1] * n11 + [1] * n10 + [0] * n01 + [0] * n00
    b = [1] * n11 + [0] * n10 + [1] * n01 + [0] * n00
    return a, b


def _coverage(hits) -> float:
    return float(np.mean(hits))


# ----------------------------------------------------------------------------- one configuration
def test_wilson_matches_the_inverted_score_test():
    """Wilson = every p with |k/n - p| <= z sqrt(p (1 - p) / n), found here by bisection."""
    def edge(k, n, lo, hi, inside_at_hi):
        for _ in range(100):
            mid = (lo + hi) / 2
            inside = abs(k / n - mid) <= 1.96 * math.sqrt(mid * (1 - mid) / n)
            lo, hi = (lo, mid) if inside == inside_at_hi else (mid, hi)
        return (lo + hi) / 2

    for k, n in [(8, 10), (1, 7), (37, 400), (300, 400), (3, 3)]:
        p = k / n
        low = 0.0 if k == 0 else edge(k, n, 0.0, p, True)
        high = 1.0 if k == n else edge(k, n, p, 1.0, False)
        assert wilson_interval(k, n) == pytest.approx((low, high), abs=1e-9)


def test_wilson_hand_value_and_mirror_symmetry():
    # 8/10: centre (0.8 + 1.96^2/20) / (1 + 1.96^2/10), half 1.96 sqrt(0.016 + 1.96^2/400) / (1 + 1.96^2/10)
    z2 = 1.96**2
    centre, half = (0.8 + z2 / 20) / (1 + z2 / 10), 1.96 * math.sqrt(0.016 + z2 / 400) / (1 + z2 / 10)
    assert wilson_interval(8, 10) == pytest.approx((centre - half, centre + half))
    for k in range(11):
        lo, hi = wilson_interval(k, 10)
        lo2, hi2 = wilson_interval(10 - k, 10)
        assert (lo, hi) == pytest.approx((1 - hi2, 1 - lo2))
        assert lo <= k / 10 <= hi


def test_normal_quantile_and_mean_sem_against_stdlib():
    assert normal_quantile(0.95) == pytest.approx(Z95)
    assert normal_quantile(0.8) == pytest.approx(statistics.NormalDist().inv_cdf(0.9))
    v = [0.2, 0.9, 0.4, 0.75]
    assert mean_sem(v) == pytest.approx((statistics.fmean(v), statistics.stdev(v) / 2))
    assert math.isnan(mean_sem([1.0])[1])


def test_mean_confidence_interval_against_stdlib():
    values = torch.tensor([0.2, 0.9, 0.4, 0.75, 0.6, 1.3], dtype=torch.float64)
    ci = mean_confidence_interval(values)
    v = values.tolist()
    half = Z95 * statistics.stdev(v) / math.sqrt(len(v))
    assert ci["mean"].item() == pytest.approx(statistics.fmean(v))
    assert ci["half_width"].item() == pytest.approx(half)
    assert (ci["low"].item(), ci["high"].item()) == pytest.approx((statistics.fmean(v) - half, statistics.fmean(v) + half))
    assert mean_confidence_interval(values, level=0.99)["half_width"] > ci["half_width"]
    as_floats = mean_interval(v)
    assert (as_floats.estimate, as_floats.low, as_floats.high) == pytest.approx((ci["mean"].item(), ci["low"].item(),
                                                                               ci["high"].item()))


def test_mean_interval_covers_the_true_mean_95_percent_of_the_time():
    rng = np.random.default_rng(0)
    hits = [mean_interval(rng.normal(0.3, 0.1, 60)).excludes(0.3) is False for _ in range(2000)]
    assert 0.935 <= _coverage(hits) <= 0.965


# ----------------------------------------------------------------------------- paired and independent
def test_paired_mean_difference_hand_value_and_symmetry():
    a, b = [1.0, 3.0, 5.0, 7.0], [0.0, 1.0, 2.0, 3.0]  # differences 1, 2, 3, 4
    ci = paired_mean_difference(a, b)
    half = Z95 * statistics.stdev([1, 2, 3, 4]) / 2
    assert (ci.estimate, ci.low, ci.high) == pytest.approx((2.5, 2.5 - half, 2.5 + half))
    back = paired_mean_difference(b, a)
    assert (back.estimate, back.low, back.high) == pytest.approx((-2.5, -2.5 - half, -2.5 + half))


def test_pairing_removes_the_shared_state_difficulty():
    """States vary a lot in difficulty; the methods differ by a small constant: only pairing sees it."""
    rng = np.random.default_rng(1)
    difficulty = rng.uniform(0.1, 0.9, 64)
    a, b = difficulty + 0.04 + rng.normal(0, 0.01, 64), difficulty
    independent = independent_difference(mean_interval(a), mean_interval(b))
    paired = paired_mean_difference(a, b)
    assert independent.low < 0 < independent.high  # two independent intervals overlap
    assert paired.above(0.0) and paired.half_width < independent.half_width / 5


def test_paired_interval_is_wider_than_independent_for_anti_correlated_states():
    rng = np.random.default_rng(2)
    e = rng.normal(0, 0.1, 64)
    a, b = 0.5 + e, 0.5 - e
    assert paired_mean_difference(a, b).half_width > 1.3 * independent_difference(mean_interval(a),
                                                                                   mean_interval(b)).half_width


def test_independent_difference_hand_value_and_checks():
    d = independent_difference(Interval(1.0, 0.7, 1.3), Interval(0.5, 0.1, 0.9))
    assert (d.estimate, d.low, d.high) == pytest.approx((0.5, 0.0, 1.0))  # half-width hypot(0.3, 0.4) = 0.5
    with pytest.raises(ValueError, match="symmetric"):
        independent_difference(Interval(0.5, 0.1, 0.6), Interval(0.5, 0.4, 0.6))
    with pytest.raises(ValueError, match="0.9"):
        independent_difference(Interval(1.0, 0.7, 1.3, level=0.9), Interval(0.5, 0.1, 0.9))


def _mcnemar_by_enumeration(only_a: int, only_b: int) -> float:
    """Two-sided exact p: the share of all 2^n sign patterns of the discordant pairs at least as extreme."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    obs = abs(only_a - n / 2)
    extreme = sum(abs(sum(bits) - n / 2) >= obs - 1e-12 for bits in itertools.product((0, 1), repeat=n))
    return extreme / 2**n


@pytest.mark.parametrize("only_a,only_b", [(0, 0), (5, 0), (1, 9), (4, 4), (7, 3), (2, 10), (0, 12), (6, 5)])
def test_mcnemar_matches_enumeration_of_the_binomial(only_a, only_b):
    a, b = _table(13, only_a, only_b, 21)  # concordant pairs do not enter
    r = mcnemar_exact(a, b)
    assert (r.only_a, r.only_b) == (only_a, only_b)
    assert r.p_value == pytest.approx(_mcnemar_by_enumeration(only_a, only_b), abs=1e-15)
    assert mcnemar_exact(b, a).p_value == r.p_value
    if only_a + only_b:
        assert mcnemar_exact(*_table(0, only_a, only_b, 0)).p_value == r.p_value


def test_mcnemar_hand_values():
    assert mcnemar_exact(*_table(3, 5, 0, 2)).p_value == 2 / 32
    assert mcnemar_exact(*_table(0, 1, 9, 0)).p_value == pytest.approx(2 * (1 + 10) / 1024)  # C(10,0)+C(10,1)
    assert mcnemar_exact(*_table(0, 200, 150, 0)).p_value < 0.01  # large n: integer arithmetic, no overflow


def test_newcombe_published_example_and_symmetry():
    # Cavo et al. (2012) as in Fagerland, Lydersen & Laake (2017), ch. 8: -0.0621 (-0.1186 to -0.0046)
    a, b = _table(59, 6, 16, 80)
    ci = newcombe_paired_interval(a, b)
    assert (round(ci.estimate, 4), round(ci.low, 4), round(ci.high, 4)) == (-0.0621, -0.1186, -0.0046)
    back = newcombe_paired_interval(b, a)
    assert (back.estimate, back.low, back.high) == pytest.approx((-ci.estimate, -ci.high, -ci.low))
    same = newcombe_paired_interval(a, a)
    assert same.estimate == 0 and same.low < 0 < same.high


def test_newcombe_never_less_decisive_than_separated_wilson_intervals():
    """psi >= -1, so separated Wilson intervals imply a paired interval that excludes 0."""
    rng = np.random.default_rng(3)
    for _ in range(400):
        n11, n10, n01, n00 = rng.multinomial(int(rng.integers(10, 200)), rng.dirichlet(np.ones(4)))
        a, b = _table(n11, n10, n01, n00)
        n = len(a)
        la, ua = wilson_interval(sum(a), n, Z95)
        lb, ub = wilson_interval(sum(b), n, Z95)
        ci = newcombe_paired_interval(a, b)
        assert -1 <= ci.low <= ci.estimate <= ci.high <= 1
        if la > ub:
            assert ci.above(0.0)
        if lb > ua:
            assert ci.below(0.0)


def test_paired_success_interval_excludes_0_where_wilson_intervals_overlap():
    a, b = _table(50, 10, 0, 40)  # A succeeds on every episode B does, and on 10 more
    la, _ = wilson_interval(60, 100)
    _, ub = wilson_interval(50, 100)
    assert la < ub  # the per-method intervals overlap
    c = compare_success(a, b)
    assert c.difference.above(0.0) and c.mcnemar.p_value == 2 / 1024
    assert (c.rate_a, c.rate_b, c.episodes) == (0.6, 0.5, 100)


def _correlated_pairs(rng, n, pa, pb, shared):
    u = rng.uniform(size=n)
    ua = np.where(rng.uniform(size=n) < shared, u, rng.uniform(size=n))
    ub = np.where(rng.uniform(size=n) < shared, u, rng.uniform(size=n))
    return ua < pa, ub < pb


@pytest.mark.parametrize("shared", [0.0, 0.7])
def test_newcombe_coverage_on_simulated_paired_episodes(shared):
    rng = np.random.default_rng(4)
    hits = []
    for _ in range(1500):
        a, b = _correlated_pairs(rng, 80, 0.55, 0.45, shared)
        hits.append(not newcombe_paired_interval(a, b).excludes(0.10))
    assert 0.93 <= _coverage(hits) <= 0.975


def test_bonett_price_published_example_and_reciprocal_symmetry():
    # Cavo et al. (2012) as in Fagerland et al. (2017), ch. 8: 0.8667 (0.7579 to 0.9910)
    a, b = _table(59, 6, 16, 80)
    ci = bonett_price_ratio_interval(a, b)
    assert (round(ci.estimate, 4), round(ci.low, 4), round(ci.high, 4)) == (0.8667, 0.7579, 0.9910)
    back = bonett_price_ratio_interval(b, a)
    assert (back.estimate, back.low, back.high) == pytest.approx((1 / ci.estimate, 1 / ci.high, 1 / ci.low))
    nobody = bonett_price_ratio_interval([0, 0], [0, 0])
    assert math.isnan(nobody.estimate) and (nobody.low, nobody.high) == (0.0, math.inf)
    assert bonett_price_ratio_interval([1, 0], [0, 0]).high == math.inf


def test_bonett_price_coverage_on_simulated_paired_episodes():
    rng = np.random.default_rng(5)
    hits = []
    for _ in range(1500):
        a, b = _correlated_pairs(rng, 200, 0.6, 0.75, 0.6)
        hits.append(not bonett_price_ratio_interval(a, b).excludes(0.8))
    assert 0.93 <= _coverage(hits) <= 0.975


# ----------------------------------------------------------------------------- bootstrap
def test_bootstrap_is_reproducible_and_agrees_with_newcombe_on_many_episodes():
    rng = np.random.default_rng(6)
    a, b = _correlated_pairs(rng, 400, 0.6, 0.5, 0.7)
    diff = lambda m: m[:, 0] - m[:, 1]  # noqa: E731
    one, two = paired_bootstrap([a, b], diff, seed=3), paired_bootstrap([a, b], diff, seed=3)
    assert one == two and "seed=3" in one.method
    assert one.estimate == pytest.approx(a.mean() - b.mean())
    ref = newcombe_paired_interval(a, b)
    assert one.low == pytest.approx(ref.low, abs=0.01) and one.high == pytest.approx(ref.high, abs=0.01)


def test_success_contrast_estimate_is_the_contrast_of_the_rates():
    rng = np.random.default_rng(7)
    outs = [rng.uniform(size=50) < p for p in (0.7, 0.5, 0.4, 0.35)]
    ci = success_contrast(outs, [1, -1, -1, 1], resamples=500)
    assert ci.estimate == pytest.approx(outs[0].mean() - outs[1].mean() - outs[2].mean() + outs[3].mean())
    assert ci.low <= ci.estimate <= ci.high


def test_success_contrast_coverage_on_simulated_gain_differences():
    """(p1 - p2) - (p3 - p4) with four configurations on shared episodes; true value 0.1."""
    rng = np.random.default_rng(8)
    hits = []
    for i in range(200):
        u = rng.uniform(size=150)
        outs = [np.where(rng.uniform(size=150) < 0.7, u, rng.uniform(size=150)) < p for p in (0.7, 0.5, 0.4, 0.3)]
        hits.append(not success_contrast(outs, [1, -1, -1, 1], resamples=500, seed=i).excludes(0.1))
    assert 0.91 <= _coverage(hits) <= 0.98


def test_bootstrap_drops_undefined_draws():
    ratio = lambda m: m[:, 0] / m[:, 1]  # noqa: E731  (0/0 on draws without a success of b: nan, dropped)
    ci = paired_bootstrap([[1, 0, 0, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0, 0, 0]], ratio, resamples=500)
    assert (ci.estimate, ci.low, ci.high) == (1.0, 1.0, 1.0)


def test_validation_errors_quote_the_bad_value():
    with pytest.raises(ValueError, match="0.5"):
        mcnemar_exact([1, 0.5], [1, 0])
    with pytest.raises(ValueError, match="3 and 2"):
        newcombe_paired_interval([1, 0, 1], [1, 0])
    with pytest.raises(ValueError, match="1.5"):
        compare_success([1, 0], [0, 1], level=1.5)
    with pytest.raises(ValueError, match="10"):
        paired_bootstrap([[1, 0]], lambda m: m[:, 0], resamples=10)
    with pytest.raises(ValueError, match=r"\[3, 2\]"):
        paired_bootstrap([[1, 0, 1], [1, 0]], lambda m: m[:, 0])
    with pytest.raises(ValueError, match="2 for 3"):
        success_contrast([[1], [0], [1]], [1, -1])
    with pytest.raises(ValueError, match="empty"):
        mean_interval([])
    with pytest.raises(ValueError, match=r"\(1,\)"):
        mean_confidence_interval(torch.tensor([0.0]))
    with pytest.raises(ValueError, match=r"\[0.3, 0.1\]"):
        Interval(0.2, 0.3, 0.1)
    with pytest.raises(ValueError, match="4 and 3"):
        paired_mean_difference([1, 2, 3, 4], [1, 2, 3])
