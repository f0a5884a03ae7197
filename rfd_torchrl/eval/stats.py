"""Every interval and test of the evaluation and the report (paper Sec. 5; docs/method.md "Metrics").

One configuration:

* :func:`wilson_interval`: the Wilson score interval of a success rate ``k / n``,
  ``(p + z^2/2n ± z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)``; it stays inside
  ``[0, 1]`` and is not empty at ``p = 0, 1`` (the plots' per-method intervals).
* :func:`mean_sem`: the mean and its standard error ``std / sqrt(n)``.
* :func:`mean_confidence_interval` (tensors, on their device) and :func:`mean_interval`
  (floats): the mean across alignment states ``mean ± z std / sqrt(N)`` (Sec. 5.1).

Two configurations measured on the same units (paired):

* :func:`paired_mean_difference`: per-state differences ``a_i - b_i``. Every method of
  one alignment stage is scored on the same handoff states against the same VLA banks,
  so per-state differences are paired and their interval is much tighter than two
  independent intervals when the states vary in difficulty.
* :func:`mcnemar_exact`, :func:`newcombe_paired_interval`, :func:`compare_success`:
  closed-loop methods share seeds, hence initial states and event schedules, so two
  methods are compared episode by episode. The exact two-sided McNemar test uses only
  the discordant episodes (``b`` = only A succeeded, ``c`` = only B succeeded):
  ``p = min(1, 2 P(X <= min(b, c)))`` with ``X ~ Bin(b + c, 1/2)``. The interval for
  ``p_A - p_B`` is Newcombe's hybrid score ("square-and-add") interval for paired
  proportions (Newcombe 1998, method 10; Fagerland, Lydersen & Laake 2014): Wilson
  limits of both rates combined with the estimated correlation ``psi`` of the 2x2 table.
* :func:`bonett_price_ratio_interval`: ``p_A / p_B`` for paired proportions, the
  Bonett-Price (2006) hybrid Wilson score interval.
* :func:`paired_bootstrap`, :func:`success_contrast`: any statistic of several paired
  success rates (e.g. the PR gain of one method minus that of another), by a percentile
  bootstrap that resamples whole episodes with a fixed seed.

Two independent runs (a control experiment against the default run):

* :func:`independent_difference`: ``a - b`` of two independent normal-approximation
  estimates, half-width ``sqrt(h_a^2 + h_b^2)``.

Pooled over a delay grid: closed-loop runs every method at every delay of a grid on the
same episodes, so one method's outcomes are a ``[D, n]`` array and episode ``i`` is one
cluster across delays and methods. :func:`pooled_difference`, :func:`pooled_contrast` and
:func:`pooled_retention` estimate one pre-registered comparison pooled over the grid (the
mean over strata), with an episode (or stratified) bootstrap interval and a sign-flip
randomization test over episodes (or, for independent strata, McNemar on the pooled
discordant pairs); :func:`mcnemar_sample_size` and :func:`sign_flip_power` size the episodes
per cell from a pilot. They live in :mod:`rfd_torchrl.eval.pooled` (which builds on this module).

No SciPy: binomial tails are exact integer sums, normal quantiles come from
:class:`statistics.NormalDist`.
"""
from __future__ import annotations

import math
import statistics
from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from tensordict import TensorDict
from torch import Tensor

__all__ = [
    "Interval",
    "McNemarResult",
    "SuccessComparison",
    "normal_quantile",
    "wilson_interval",
    "mean_sem",
    "mean_confidence_interval",
    "mean_interval",
    "paired_mean_difference",
    "independent_difference",
    "mcnemar_exact",
    "newcombe_paired_interval",
    "bonett_price_ratio_interval",
    "compare_success",
    "paired_bootstrap",
    "success_contrast",
]


# ----------------------------------------------------------------------------- results
@dataclass(frozen=True)
class Interval:
    """A point estimate with a two-sided confidence interval ``[low, high]`` at ``level``.

    ``method`` names how it was computed (e.g. ``"newcombe"``). Non-finite bounds are
    allowed (a ratio whose denominator may vanish); ``low > high`` is not.

    Example:
        >>> ci = Interval(0.2, 0.05, 0.35, method="normal")
        >>> round(ci.half_width, 10), ci.above(0.0), ci.below(0.3), ci.excludes(0.0)
        (0.15, True, False, True)
    """

    estimate: float
    low: float
    high: float
    level: float = 0.95
    method: str = ""

    def __post_init__(self):
        if self.low > self.high:
            raise ValueError(f"an interval needs low <= high, got [{self.low!r}, {self.high!r}]")
        if not 0.0 < self.level < 1.0:
            raise ValueError(f"level must lie in (0, 1), got {self.level!r}")

    @property
    def half_width(self) -> float:
        """``(high - low) / 2``."""
        return (self.high - self.low) / 2

    def above(self, threshold: float) -> bool:
        """Whether the whole interval lies above ``threshold`` (``low > threshold``)."""
        return self.low > threshold

    def below(self, threshold: float) -> bool:
        """Whether the whole interval lies below ``threshold`` (``high < threshold``)."""
        return self.high < threshold

    def excludes(self, value: float) -> bool:
        """Whether ``value`` lies outside ``[low, high]`` (e.g. a difference interval excludes 0)."""
        return self.above(value) or self.below(value)


@dataclass(frozen=True)
class McNemarResult:
    """The exact McNemar test of two paired binary outcomes (see :func:`mcnemar_exact`).

    Example:
        >>> mcnemar_exact([1, 1, 0], [1, 0, 0])
        McNemarResult(only_a=1, only_b=0, p_value=1.0)
    """

    only_a: int
    only_b: int
    p_value: float


@dataclass(frozen=True)
class SuccessComparison:
    """Two methods' success on the same episodes: rates, ``p_a - p_b`` (Newcombe) and McNemar's test.

    Example:
        >>> c = compare_success([1, 1, 0, 0], [1, 0, 0, 0])
        >>> c.episodes, c.rate_a, c.rate_b, c.difference.method
        (4, 0.5, 0.25, 'newcombe')
    """

    episodes: int
    rate_a: float
    rate_b: float
    difference: Interval
    mcnemar: McNemarResult


# ----------------------------------------------------------------------------- checks
def _check_level(level) -> float:
    if isinstance(level, bool) or not isinstance(level, (int, float)) or not 0.0 < level < 1.0:
        raise ValueError(f"level must be a number in (0, 1), got {level!r}")
    return float(level)


def _values(x, name: str) -> Tensor:
    """A 1-D float64 tensor of ``x`` (any array-like)."""
    t = torch.as_tensor(x.detach().cpu() if isinstance(x, Tensor) else x, dtype=torch.float64).flatten()
    if t.numel() == 0:
        raise ValueError(f"{name} must hold at least one value, got an empty sequence")
    return t


def _outcomes(x, name: str) -> Tensor:
    """Per-episode binary outcomes as a 1-D bool tensor (values must be 0/1 or bools)."""
    t = _values(x, name)
    bad = t[(t != 0) & (t != 1)]
    if bad.numel():
        raise ValueError(f"{name} must hold binary outcomes (bools or 0/1), got the value {bad[0].item()!r}")
    return t.bool()


def _pair(a, b, names=("a", "b")) -> tuple[Tensor, Tensor]:
    a, b = _outcomes(a, names[0]), _outcomes(b, names[1])
    if a.numel() != b.numel():
        raise ValueError(f"paired outcomes need the same episodes, got {a.numel()} and {b.numel()} values")
    return a, b


def _table(a: Tensor, b: Tensor) -> tuple[int, int, int, int]:
    """``(both, only a, only b, neither)`` counts of paired outcomes."""
    return (int((a & b).sum()), int((a & ~b).sum()), int((~a & b).sum()), int((~a & ~b).sum()))


# ----------------------------------------------------------------------------- one configuration
def normal_quantile(level: float = 0.95) -> float:
    """The two-sided standard-normal quantile ``z`` with ``P(|Z| <= z) = level`` (1.95996 for 95%).

    Example:
        >>> round(normal_quantile(0.95), 5), round(normal_quantile(0.99), 4)
        (1.95996, 2.5758)
    """
    return statistics.NormalDist().inv_cdf(0.5 + _check_level(level) / 2)


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval ``(low, high)`` for ``successes`` out of ``n`` trials (95% for ``z = 1.96``).

    Example:
        >>> lo, hi = wilson_interval(8, 10)
        >>> round(lo, 4), round(hi, 4)
        (0.4902, 0.9433)
        >>> wilson_interval(0, 5)[0]
        0.0
    """
    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ValueError(f"n must be an integer >= 1, got {n!r}")
    if int(successes) != successes or not 0 <= successes <= n:
        raise ValueError(f"successes must be an integer in [0, n={n}], got {successes!r}")
    if not z > 0:
        raise ValueError(f"z must be > 0, got {z!r}")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # In exact arithmetic the interval contains p; keep it so at p = 0 or 1 despite rounding.
    return max(0.0, min(centre - half, p)), min(1.0, max(centre + half, p))


def mean_sem(values) -> tuple[float, float]:
    """Mean and standard error of the mean ``std / sqrt(n)`` (``nan`` SEM for a single value).

    Example:
        >>> mean_sem([1.0, 2.0, 3.0])
        (2.0, 0.5773502691896258)
    """
    x = torch.as_tensor(values, dtype=torch.float64).flatten()
    if x.numel() == 0:
        raise ValueError("mean_sem needs at least one value, got an empty sequence")
    sem = float(x.std(unbiased=True) / math.sqrt(x.numel())) if x.numel() > 1 else float("nan")
    return float(x.mean()), sem


def mean_confidence_interval(values: Tensor, *, level: float = 0.95) -> TensorDict:
    """Mean across states and its normal-approximation interval ``mean ± z std / sqrt(N)`` (Sec. 5.1).

    ``std`` is the unbiased sample standard deviation over the ``N`` entries of
    ``values`` (all dimensions pooled) and ``z`` = :func:`normal_quantile` of ``level``,
    appropriate for the hundreds of states of the paper's histograms. Computed on the
    tensor's device without a host sync. Non-finite values (relative metrics at zero
    self-coverage) propagate.

    Returns:
        A :class:`TensorDict` with scalar entries ``mean``, ``half_width``, ``low``, ``high``.

    Example:
        >>> ci = mean_confidence_interval(torch.tensor([0.0, 1.0, 2.0, 3.0]))
        >>> ci["mean"], round(ci["half_width"].item(), 4)
        (tensor(1.5000), 1.2652)
    """
    if not isinstance(values, Tensor) or not values.is_floating_point():
        raise TypeError(f"values must be a floating-point tensor, got {values!r}")
    if values.numel() < 2:
        raise ValueError(f"a confidence interval needs at least 2 states, got shape {tuple(values.shape)}")
    if not isinstance(level, float) or not 0.0 < level < 1.0:
        raise ValueError(f"level must be a float in (0, 1), got {level!r}")
    flat = values.reshape(-1)
    mean = flat.mean()
    half = normal_quantile(level) * flat.std(correction=1) / math.sqrt(flat.numel())
    return TensorDict({"mean": mean, "half_width": half, "low": mean - half, "high": mean + half}, batch_size=[])


def mean_interval(values, *, level: float = 0.95) -> Interval:
    """:func:`mean_confidence_interval` of any array-like, as a float :class:`Interval`.

    Example:
        >>> ci = mean_interval([0.0, 1.0, 2.0, 3.0])
        >>> ci.estimate, round(ci.low, 4), round(ci.high, 4)
        (1.5, 0.2348, 2.7652)
    """
    ci = mean_confidence_interval(_values(values, "values"), level=float(_check_level(level)))
    return Interval(float(ci["mean"]), float(ci["low"]), float(ci["high"]), level, "normal")


# ----------------------------------------------------------------------------- paired
def paired_mean_difference(a, b, *, level: float = 0.95) -> Interval:
    """Mean of the per-state differences ``a_i - b_i`` with its normal interval (states shared by ``a`` and ``b``).

    Example:
        >>> base = [0.1, 0.5, 0.9, 0.3]
        >>> ci = paired_mean_difference([x + 0.1 for x in base], base)   # the same +0.1 everywhere
        >>> round(ci.estimate, 6), round(ci.half_width, 6)
        (0.1, 0.0)
    """
    a, b = _values(a, "a"), _values(b, "b")
    if a.shape != b.shape:
        raise ValueError(f"paired values need the same states, got {a.numel()} and {b.numel()} values")
    ci = mean_interval(a - b, level=level)
    return Interval(ci.estimate, ci.low, ci.high, ci.level, "paired normal")


def independent_difference(a: Interval, b: Interval) -> Interval:
    """``a - b`` of two independent normal-approximation estimates, half-width ``sqrt(h_a^2 + h_b^2)``.

    For quantities from different runs (a control experiment against the default run),
    whose states are not shared. Both intervals must be symmetric and of one level.

    Example:
        >>> d = independent_difference(Interval(1.0, 0.7, 1.3), Interval(0.5, 0.1, 0.9))
        >>> round(d.estimate, 6), round(d.low, 6), round(d.high, 6)
        (0.5, 0.0, 1.0)
    """
    for name, ci in (("a", a), ("b", b)):
        up, down = ci.high - ci.estimate, ci.estimate - ci.low
        if math.isfinite(up + down) and not math.isclose(up, down, rel_tol=1e-6, abs_tol=1e-12):
            raise ValueError(f"{name} must be a symmetric (normal) interval, got {ci!r}")
    if a.level != b.level:
        raise ValueError(f"both intervals need the same level, got {a.level!r} and {b.level!r}")
    half = math.hypot(a.half_width, b.half_width)
    est = a.estimate - b.estimate
    return Interval(est, est - half, est + half, a.level, "independent normal")


def mcnemar_exact(a, b) -> McNemarResult:
    """Exact two-sided McNemar test of paired binary outcomes ``a``, ``b`` (one entry per shared episode).

    With ``only_a`` episodes where only ``a`` succeeded and ``only_b`` where only ``b``
    did, under ``H0: P(only a) = P(only b)`` the count ``only_a`` is ``Bin(only_a +
    only_b, 1/2)``; ``p = min(1, 2 P(X <= min(only_a, only_b)))`` (1 with no discordant
    episode). Concordant episodes do not enter.

    Example:
        >>> r = mcnemar_exact([1, 1, 1, 1, 1, 0, 1], [0, 0, 0, 0, 0, 0, 1])   # 5 vs 0 discordant
        >>> r.only_a, r.only_b, r.p_value                                    # 2 / 2^5
        (5, 0, 0.0625)
    """
    a, b = _pair(a, b)
    _, only_a, only_b, _ = _table(a, b)
    n = only_a + only_b
    if n == 0:
        return McNemarResult(0, 0, 1.0)
    tail = sum(math.comb(n, i) for i in range(min(only_a, only_b) + 1))
    return McNemarResult(only_a, only_b, min(1.0, 2 * tail / 2**n))  # exact integer ratio, rounded once


def newcombe_paired_interval(a, b, *, level: float = 0.95) -> Interval:
    """Newcombe's hybrid score interval for ``p_a - p_b`` on paired binary outcomes (Newcombe 1998, method 10).

    With the 2x2 table ``(n11 both, n10 only a, n01 only b, n00 neither)``, rates
    ``p_a = (n11 + n10) / n``, ``p_b = (n11 + n01) / n``, their Wilson limits
    ``(l_a, u_a)``, ``(l_b, u_b)`` at ``level``, and the correlation estimate ``psi =
    A' / sqrt((n11+n10)(n01+n00)(n11+n01)(n10+n00))`` where ``A = n11 n00 - n10 n01`` and
    ``A' = A - n/2`` if ``A > n/2``, ``0`` if ``0 <= A <= n/2``, ``A`` if ``A < 0``
    (``psi = 0`` if a margin is empty)::

        low  = D - sqrt((p_a - l_a)^2 - 2 psi (p_a - l_a)(u_b - p_b) + (u_b - p_b)^2)
        high = D + sqrt((u_a - p_a)^2 - 2 psi (u_a - p_a)(p_b - l_b) + (p_b - l_b)^2)

    with ``D = p_a - p_b``. Since ``psi >= -1``, ``low >= l_a - u_b``: whenever the two
    Wilson intervals are separated, this interval excludes 0 as well.

    Example (Cavo et al. 2012, Fagerland et al. 2017, Table 8.x: ``-0.0621 [-0.1186, -0.0046]``):
        >>> a = [1] * 59 + [1] * 6 + [0] * 16 + [0] * 80
        >>> b = [1] * 59 + [0] * 6 + [1] * 16 + [0] * 80
        >>> ci = newcombe_paired_interval(a, b)
        >>> round(ci.estimate, 4), round(ci.low, 4), round(ci.high, 4)
        (-0.0621, -0.1186, -0.0046)
    """
    level = _check_level(level)
    a, b = _pair(a, b)
    n11, n10, n01, n00 = _table(a, b)
    n = n11 + n10 + n01 + n00
    z = normal_quantile(level)
    pa, pb = (n11 + n10) / n, (n11 + n01) / n
    la, ua = wilson_interval(n11 + n10, n, z)
    lb, ub = wilson_interval(n11 + n01, n, z)
    margins = (n11 + n10) * (n01 + n00) * (n11 + n01) * (n10 + n00)
    assoc = n11 * n00 - n10 * n01
    if margins == 0 or 0 <= assoc <= n / 2:
        psi = 0.0
    else:
        psi = (assoc - n / 2 if assoc > n / 2 else assoc) / math.sqrt(margins)
    diff = pa - pb
    low = diff - math.sqrt(max((pa - la) ** 2 - 2 * psi * (pa - la) * (ub - pb) + (ub - pb) ** 2, 0.0))
    high = diff + math.sqrt(max((ua - pa) ** 2 - 2 * psi * (ua - pa) * (pb - lb) + (pb - lb) ** 2, 0.0))
    return Interval(diff, max(-1.0, low), min(1.0, high), level, "newcombe")


def bonett_price_ratio_interval(a, b, *, level: float = 0.95) -> Interval:
    """Bonett-Price (2006) hybrid Wilson score interval for ``p_a / p_b`` on paired binary outcomes.

    Only episodes where at least one succeeded count: ``n* = n11 + n10 + n01``,
    ``k_a = n11 + n10``, ``k_b = n11 + n01``. With the adjusted quantile
    ``z* = z sqrt((n10 + n01 + 2) / ((k_a + 1)(k_b + 1))) / (sqrt((1 - (k_a + 1)/(n* + 2)) / (k_a + 1))
    + sqrt((1 - (k_b + 1)/(n* + 2)) / (k_b + 1)))``, and Wilson limits of ``k_a / n*`` and
    ``k_b / n*`` at ``z*``, the interval is ``[l_a / u_b, u_a / l_b]`` (``[0, inf]`` when
    nobody succeeded; ``high = inf`` when ``b`` never succeeded).

    Example (Cavo et al. 2012; Fagerland et al. 2017: ``0.8667 [0.7579, 0.9910]``):
        >>> a = [1] * 59 + [1] * 6 + [0] * 16 + [0] * 80
        >>> b = [1] * 59 + [0] * 6 + [1] * 16 + [0] * 80
        >>> ci = bonett_price_ratio_interval(a, b)
        >>> round(ci.estimate, 4), round(ci.low, 4), round(ci.high, 4)
        (0.8667, 0.7579, 0.991)
    """
    level = _check_level(level)
    a, b = _pair(a, b)
    n11, n10, n01, _ = _table(a, b)
    star, ka, kb = n11 + n10 + n01, n11 + n10, n11 + n01
    if star == 0:
        return Interval(float("nan"), 0.0, float("inf"), level, "bonett-price")
    spread = math.sqrt((n10 + n01 + 2) / ((ka + 1) * (kb + 1)))
    side_a = math.sqrt((1 - (ka + 1) / (star + 2)) / (ka + 1))
    side_b = math.sqrt((1 - (kb + 1) / (star + 2)) / (kb + 1))
    z = normal_quantile(level) * spread / (side_a + side_b)
    la, ua = wilson_interval(ka, star, z)
    lb, ub = wilson_interval(kb, star, z)
    estimate = ka / kb if kb else float("inf")
    return Interval(estimate, la / ub, ua / lb if lb > 0 else float("inf"), level, "bonett-price")


def compare_success(a, b, *, level: float = 0.95) -> SuccessComparison:
    """Paired comparison of two methods' per-episode successes: rates, Newcombe interval of ``p_a - p_b``, McNemar.

    Example:
        >>> a = [1] * 30 + [1] * 10 + [0] * 60          # A succeeds wherever B does, and on 10 more
        >>> b = [1] * 30 + [0] * 10 + [0] * 60
        >>> c = compare_success(a, b)
        >>> round(c.difference.estimate, 2), c.difference.above(0.0), c.mcnemar.only_a, c.mcnemar.only_b
        (0.1, True, 10, 0)
    """
    ta, tb = _pair(a, b)
    return SuccessComparison(ta.numel(), float(ta.double().mean()), float(tb.double().mean()),
                             newcombe_paired_interval(ta, tb, level=level), mcnemar_exact(ta, tb))


def _order_statistic_interval(values: Tensor, level: float) -> tuple[float, float]:
    """Percentile limits (inverse empirical CDF) of ``values``; ``nan`` values are dropped."""
    v = values[~torch.isnan(values)].sort().values
    m = v.numel()
    if m == 0:
        return float("nan"), float("nan")
    tail = (1 - level) / 2
    lo = max(math.ceil(m * tail - 1e-9), 1) - 1
    hi = min(math.ceil(m * (1 - tail) - 1e-9), m) - 1
    return float(v[lo]), float(v[hi])


def paired_bootstrap(
    outcomes: Sequence,
    statistic: Callable[[Tensor], Tensor],
    *,
    resamples: int = 10_000,
    seed: int = 0,
    level: float = 0.95,
) -> Interval:
    """Percentile bootstrap of a statistic of paired rates, resampling whole episodes with a fixed seed.

    ``outcomes`` holds ``k`` per-episode arrays over the same ``n`` episodes (e.g. the
    successes of ``k`` configurations that share seeds). Each of ``resamples`` draws
    picks ``n`` episodes with replacement (``torch.Generator`` seeded with ``seed``) and
    evaluates ``statistic`` on the ``k`` column means, ``[B, k] -> [B]``; the interval is
    the ``(1 - level)/2`` and ``(1 + level)/2`` empirical quantiles (draws where the
    statistic is ``nan`` are dropped), the estimate the statistic on the data itself.

    Example:
        >>> a, b = [1, 1, 0, 1] * 25, [1, 0, 0, 1] * 25
        >>> ci = paired_bootstrap([a, b], lambda m: m[:, 0] - m[:, 1], resamples=2000)
        >>> ci.estimate, 0.1 < ci.low < ci.estimate < ci.high < 0.4
        (0.25, True)
    """
    level = _check_level(level)
    if isinstance(resamples, bool) or not isinstance(resamples, int) or resamples < 100:
        raise ValueError(f"resamples must be an int >= 100, got {resamples!r}")
    if len(outcomes) == 0:
        raise ValueError("paired_bootstrap needs at least one outcome array, got none")
    cols = [_values(x, f"outcomes[{i}]") for i, x in enumerate(outcomes)]
    n = cols[0].numel()
    if any(c.numel() != n for c in cols):
        raise ValueError(f"paired outcomes need the same episodes, got lengths {[c.numel() for c in cols]}")
    x = torch.stack(cols, dim=1)  # [n, k]
    estimate = float(statistic(x.mean(0, keepdim=True)).reshape(-1)[0])
    g = torch.Generator().manual_seed(int(seed))
    stats, block = [], max(1, 4_000_000 // max(n, 1))
    for start in range(0, resamples, block):
        b = min(block, resamples - start)
        idx = torch.randint(n, (b, n), generator=g)
        counts = torch.zeros(b, n, dtype=torch.float64).scatter_add_(1, idx, torch.ones(b, n, dtype=torch.float64))
        stats.append(statistic(counts @ x / n).reshape(b))
    low, high = _order_statistic_interval(torch.cat(stats), level)
    return Interval(estimate, low, high, level, f"paired bootstrap (B={resamples}, seed={seed})")


def success_contrast(
    outcomes: Sequence,
    coefficients: Sequence[float],
    *,
    resamples: int = 10_000,
    seed: int = 0,
    level: float = 0.95,
) -> Interval:
    """``sum_i c_i p_i`` of paired success rates with its :func:`paired_bootstrap` interval.

    E.g. whether Propose-Resolve adds more to RFD than to RTC (Sec. 5.2): outcomes
    ``(rfd K=32, rfd K=1, rtc K=32, rtc K=1)`` on shared episodes, coefficients
    ``(1, -1, -1, 1)``.

    Example:
        >>> ones, zeros = [1] * 50, [0] * 50
        >>> ci = success_contrast([ones, zeros, ones, ones], [1, -1, -1, 1], resamples=500)
        >>> ci.estimate, ci.low, ci.high                         # the same on every episode
        (1.0, 1.0, 1.0)
    """
    if len(coefficients) != len(outcomes):
        raise ValueError(f"need one coefficient per outcome array, got {len(coefficients)} for {len(outcomes)}")
    c = torch.tensor([float(v) for v in coefficients], dtype=torch.float64)
    return paired_bootstrap([_outcomes(x, f"outcomes[{i}]") for i, x in enumerate(outcomes)],
                            lambda means: means @ c, resamples=resamples, seed=seed, level=level)
