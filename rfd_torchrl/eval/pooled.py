"""Paired comparisons of closed-loop success pooled over a delay grid (paper Sec. 5.2; re-exported by :mod:`.stats`).

Closed-loop evaluation runs every method at every delay ``d`` of a grid on the same ``n``
episodes (same seeds, hence the same initial states and events), so one method's outcomes
are a ``[D, n]`` array of 0/1 successes (or a mapping ``{delay: [n]}``, sorted by key) and
episode ``i`` is one cluster across all delays and methods. A pre-registered comparison is
estimated once, pooled over the grid, with strata (delays) weighted by their episode count,
i.e. the plain mean over strata since every stratum holds ``n`` episodes:

* :func:`pooled_difference`: ``mean_d (p_a(d) - p_b(d))``;
* :func:`pooled_contrast`: ``sum_k c_k mean_{d,i} x_kdi`` (e.g. PR's gain for RFD minus PR's
  gain for RTC: outcomes ``(rfd K=32, rfd K=1, rtc K=32, rtc K=1)``, coefficients ``(1, -1, -1, 1)``);
* :func:`pooled_retention`: ``mean_d p_method(d) / p_ref`` against the synchronous reference.

``clusters="episode"`` (the default: the same episodes at every delay) resamples whole
episodes in the bootstrap and flips the sign of each episode's summed contrast in the
randomization test; ``clusters="none"`` (strata of mutually independent episodes) resamples
within each stratum and tests pairs ``(d, i)`` as independent units (for two methods: the
exact McNemar test on the pooled discordant counts, which is the Mantel-Haenszel test for
matched pairs). :func:`mcnemar_sample_size` and :func:`sign_flip_power` size the episodes
per cell from a pilot. Every random draw uses a ``torch.Generator`` seeded with ``seed``.
"""
from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import torch
from torch import Tensor

from rfd_torchrl.eval.stats import (
    Interval,
    _check_level,
    _order_statistic_interval,
    _outcomes,
    _values,
    mcnemar_exact,
    normal_quantile,
)

__all__ = [
    "PooledComparison",
    "pooled_difference",
    "pooled_contrast",
    "pooled_retention",
    "episode_differences",
    "mcnemar_sample_size",
    "sign_flip_power",
]

_CLUSTERS = ("episode", "none")
_EXACT_UNITS = 20  # exact sign-flip enumeration up to 2^20 patterns


# ----------------------------------------------------------------------------- result
@dataclass(frozen=True)
class PooledComparison:
    """A comparison pooled over a delay grid: estimate with interval, two-sided p-value and per-delay estimates.

    ``statistic`` is ``"difference"``, ``"contrast"`` or ``"retention"``; ``test`` names the test
    behind ``p_value`` (``None`` where no test is defined, as for retention); ``strata`` and
    ``episodes`` are ``D`` and ``n`` (per stratum); ``per_stratum`` the same statistic at each
    delay; ``delays`` the mapping keys (``None`` for plain arrays); ``discordant`` the pooled
    ``(only a, only b)`` counts of a difference; ``coefficients`` those of a contrast.

    Example:
        >>> r = pooled_difference([[1, 1, 0, 1], [1, 0, 0, 1]], [[1, 0, 0, 1], [0, 0, 0, 1]], resamples=200)
        >>> r.interval.estimate, r.per_stratum, r.discordant, r.as_dict()["strata"]
        (0.25, (0.25, 0.25), (2, 0), 2)
    """

    statistic: str
    interval: Interval
    p_value: float | None
    test: str
    strata: int
    episodes: int
    per_stratum: tuple[float, ...]
    clusters: str = "episode"
    delays: tuple | None = None
    discordant: tuple[int, int] | None = None
    coefficients: tuple[float, ...] | None = field(default=None)

    @property
    def estimate(self) -> float:
        """The pooled point estimate (``interval.estimate``)."""
        return self.interval.estimate

    def as_dict(self) -> dict:
        """Plain floats, ints, strings and lists (JSON-safe; a non-finite bound stays a float)."""
        ci = self.interval
        plain = lambda k: k.item() if hasattr(k, "item") else k  # noqa: E731  numpy / torch scalars
        return {
            "statistic": self.statistic,
            "estimate": float(ci.estimate),
            "low": float(ci.low),
            "high": float(ci.high),
            "level": float(ci.level),
            "interval_method": ci.method,
            "p_value": None if self.p_value is None else float(self.p_value),
            "test": self.test,
            "strata": int(self.strata),
            "episodes": int(self.episodes),
            "per_stratum": [float(v) for v in self.per_stratum],
            "clusters": self.clusters,
            "delays": None if self.delays is None else [plain(k) for k in self.delays],
            "discordant": None if self.discordant is None else [int(v) for v in self.discordant],
            "coefficients": None if self.coefficients is None else [float(v) for v in self.coefficients],
        }


# ----------------------------------------------------------------------------- inputs
def _grid(x, name: str) -> tuple[tuple | None, Tensor]:
    """``(delays or None, [D, n] bool tensor)`` of one method's outcomes (array or ``{delay: [n]}``)."""
    if isinstance(x, Mapping):
        if len(x) == 0:
            raise ValueError(f"{name} must hold at least one delay, got an empty mapping")
        try:
            keys = tuple(sorted(x))
        except TypeError as err:
            raise ValueError(f"{name}'s delays must be sortable keys, got {list(x)!r}") from err
        rows = [_outcomes(x[k], f"{name}[{k!r}]") for k in keys]
        lengths = {k: r.numel() for k, r in zip(keys, rows)}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"every delay of {name} needs the same number of episodes, got lengths {lengths!r}")
        return keys, torch.stack(rows)
    try:
        t = torch.as_tensor(x.detach().cpu() if isinstance(x, Tensor) else x, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(f"{name} must be a [delays, episodes] array of 0/1, got {x!r}") from err
    if t.dim() != 2 or t.numel() == 0:
        raise ValueError(f"{name} must be a [delays, episodes] array (or a mapping delay -> episodes), "
                         f"got shape {tuple(t.shape)}")
    return None, _outcomes(t, name).reshape(t.shape)


def _grids(outcomes: Sequence, names: Sequence[str]) -> tuple[tuple | None, list[Tensor]]:
    """Parse several methods' outcomes; all must be mappings with the same delays, or arrays of one shape."""
    parsed = [_grid(x, nm) for x, nm in zip(outcomes, names)]
    keys0 = parsed[0][0]
    for (keys, t), nm in zip(parsed[1:], names[1:]):
        if (keys is None) != (keys0 is None):
            kinds = {n: "mapping" if k is not None else "array" for (k, _), n in zip(parsed, names)}
            raise ValueError(f"outcomes must all be mappings {{delay: episodes}} or all arrays, got {kinds!r}")
        if keys is not None and keys != keys0:
            only0, only1 = sorted(set(keys0) - set(keys)), sorted(set(keys) - set(keys0))
            raise ValueError(f"{names[0]} and {nm} must hold the same delays, got {only0!r} only in {names[0]} "
                             f"and {only1!r} only in {nm} (delays {list(keys0)!r} vs {list(keys)!r})")
    shapes = {nm: tuple(t.shape) for (_, t), nm in zip(parsed, names)}
    if len(set(shapes.values())) != 1:
        raise ValueError(f"paired outcomes need the same [delays, episodes] shape, got {shapes!r}")
    return keys0, [t for _, t in parsed]


def _check_clusters(clusters) -> str:
    if clusters not in _CLUSTERS:
        raise ValueError(f"clusters must be one of {_CLUSTERS!r}, got {clusters!r}")
    return clusters


def _check_resamples(resamples) -> int:
    if isinstance(resamples, bool) or not isinstance(resamples, int) or resamples < 100:
        raise ValueError(f"resamples must be an int >= 100, got {resamples!r}")
    return resamples


# ----------------------------------------------------------------------------- bootstrap and sign flips
def _resampled_means(x: Tensor, resamples: int, g: torch.Generator) -> Tensor:
    """Column means ``[B, k]`` of ``resamples`` draws of the ``n`` rows of ``x [n, k]`` with replacement."""
    n = x.shape[0]
    out, block = [], max(1, 4_000_000 // n)
    for start in range(0, resamples, block):
        b = min(block, resamples - start)
        idx = torch.randint(n, (b, n), generator=g)
        counts = torch.zeros(b, n, dtype=torch.float64).scatter_add_(1, idx, torch.ones(b, n, dtype=torch.float64))
        out.append(counts @ x / n)
    return torch.cat(out)


def _contrast_draws(v: Tensor, clusters: str, resamples: int, seed: int) -> Tensor:
    """Bootstrap draws of ``v.mean()`` for per-(delay, episode) values ``v [D, n]``.

    ``"episode"``: resample whole episodes (columns, all delays together); ``"none"``: resample
    each stratum's episodes independently and average the strata's means.
    """
    g = torch.Generator().manual_seed(int(seed))
    if clusters == "episode":
        return _resampled_means(v.mean(0, keepdim=True).T, resamples, g)[:, 0]
    return torch.stack([_resampled_means(row[:, None], resamples, g)[:, 0] for row in v]).mean(0)


def _sign_flip(values: Tensor, resamples: int, seed: int, unit: str) -> tuple[float, str]:
    """Two-sided sign-flip randomization test of ``H0: each unit's value is symmetric about 0``.

    ``T = sum_u v_u``; under ``H0`` the signs of the ``m`` nonzero ``v_u`` are exchangeable, so
    ``p = P(|T*| >= |T|)`` over sign patterns: binomial (exact integer sums) when all nonzero
    ``|v_u|`` are equal, exact enumeration of the ``2^m`` patterns when ``m <= 20``, otherwise
    ``(1 + #{|T*| >= |T|}) / (1 + B)`` over ``B = resamples`` random patterns.
    """
    v = values[values != 0]
    m = v.numel()
    if m == 0:
        return 1.0, f"sign-flip over {unit} (no nonzero {unit})"
    mags = v.abs()
    if bool((mags == mags[0]).all()):  # T* / |v| = 2X - m with X ~ Bin(m, 1/2)
        k = int((v > 0).sum())
        hits = sum(math.comb(m, j) for j in range(m + 1) if abs(2 * j - m) >= abs(2 * k - m))
        return min(1.0, hits / 2**m), f"sign-flip over {unit}, exact (binomial, {m} nonzero)"
    t = abs(float(v.sum()))
    tol = 1e-9 * max(1.0, float(mags.sum()))
    hits = 0
    if m <= _EXACT_UNITS:
        bits = torch.arange(m)
        for start in range(0, 2**m, 1 << 16):
            pattern = torch.arange(start, min(start + (1 << 16), 2**m))
            signs = 1.0 - 2.0 * ((pattern[:, None] >> bits) & 1).double()
            hits += int(((signs @ v).abs() >= t - tol).sum())
        return hits / 2**m, f"sign-flip over {unit}, exact (2^{m} patterns)"
    g = torch.Generator().manual_seed(int(seed))
    block = max(1, 4_000_000 // m)
    for start in range(0, resamples, block):
        b = min(block, resamples - start)
        signs = torch.randint(0, 2, (b, m), generator=g).double() * 2 - 1
        hits += int(((signs @ v).abs() >= t - tol).sum())
    return (1 + hits) / (1 + resamples), f"sign-flip over {unit}, Monte Carlo (B={resamples}, seed={seed})"


def _compare(xs: list[Tensor], coef: Tensor, clusters: str, resamples: int, seed: int, level: float):
    """``(interval, p, test, per-stratum)`` of the pooled contrast ``sum_k c_k x_k`` of ``[D, n]`` outcomes."""
    v = torch.einsum("k,kdn->dn", coef, torch.stack(xs).double())  # per-(delay, episode) contrast
    estimate = float(v.mean())
    low, high = _order_statistic_interval(_contrast_draws(v, clusters, resamples, seed), level)
    how = "episode bootstrap" if clusters == "episode" else "stratified bootstrap"
    # The bootstrap support always holds the estimate in exact arithmetic; keep it so despite rounding.
    interval = Interval(estimate, min(low, estimate), max(high, estimate), level,
                        f"{how} (B={resamples}, seed={seed})")
    if clusters == "episode":
        p, test = _sign_flip(v.sum(0), resamples, seed, "episodes")
    else:
        p, test = _sign_flip(v.flatten(), resamples, seed, "(delay, episode) pairs")
    return interval, p, test, tuple(float(s) for s in v.mean(1))


# ----------------------------------------------------------------------------- comparisons
def pooled_difference(a, b, *, clusters: str = "episode", resamples: int = 10_000, seed: int = 0,
                      level: float = 0.95) -> PooledComparison:
    """``mean_d (p_a(d) - p_b(d))`` of two methods on the same episodes at every delay, with interval and test.

    ``a``, ``b``: ``[D, n]`` 0/1 arrays (torch, numpy, nested lists) or mappings ``{delay: [n]}``
    with the same delays. ``clusters="episode"``: percentile bootstrap over whole episodes and
    the sign-flip test of the per-episode sums ``D_i = sum_d (a_di - b_di)`` (exact up to 20
    nonzero ``D_i``, else Monte Carlo). ``clusters="none"``: bootstrap within each stratum and
    the exact McNemar test on the pooled discordant counts ``(sum_d b_d, sum_d c_d)``, the
    Mantel-Haenszel test for matched pairs pooled over strata. ``discordant`` holds those counts.

    Example (two delays, 4 episodes; ``a`` wins on 2 (delay, episode) pairs, never loses):
        >>> a = {5: [1, 1, 0, 1], 6: [1, 0, 0, 1]}
        >>> b = {5: [1, 0, 0, 1], 6: [0, 0, 0, 1]}
        >>> r = pooled_difference(a, b, resamples=500)
        >>> r.estimate, r.per_stratum, r.discordant, r.p_value, r.delays        # D_i = (1, 1, 0, 0): 2 / 2^2
        (0.25, (0.25, 0.25), (2, 0), 0.5, (5, 6))
        >>> pooled_difference(a, b, clusters="none", resamples=500).p_value      # McNemar 2 vs 0
        0.5
    """
    clusters, level, resamples = _check_clusters(clusters), _check_level(level), _check_resamples(resamples)
    keys, (ta, tb) = _grids([a, b], ["a", "b"])
    interval, p, test, per = _compare([ta, tb], torch.tensor([1.0, -1.0], dtype=torch.float64),
                                      clusters, resamples, seed, level)
    pooled = mcnemar_exact(ta.flatten(), tb.flatten())
    if clusters == "none":
        p, test = pooled.p_value, "exact McNemar on pooled discordant pairs (Mantel-Haenszel for matched pairs)"
    return PooledComparison("difference", interval, p, test, ta.shape[0], ta.shape[1], per, clusters, keys,
                            (pooled.only_a, pooled.only_b))


def pooled_contrast(outcomes: Sequence, coefficients: Sequence[float], *, clusters: str = "episode",
                    resamples: int = 10_000, seed: int = 0, level: float = 0.95) -> PooledComparison:
    """``sum_k c_k mean_{d,i} x_kdi`` of ``k`` methods' ``[D, n]`` outcomes on shared episodes, pooled over the grid.

    The interval is the bootstrap of :func:`pooled_difference`; the p-value is the sign-flip test
    of the per-episode contrasts ``sum_d sum_k c_k x_kdi`` (``clusters="episode"``) or of the
    per-(delay, episode) contrasts (``clusters="none"``): exact when the nonzero contrasts share
    one magnitude (binomial) or number at most 20, else Monte Carlo with ``resamples`` draws.
    With two outcomes and coefficients ``(1, -1)`` it equals :func:`pooled_difference`.

    Example (PR's gain for RFD minus PR's gain for RTC, the same on every episode):
        >>> ones, zeros = [[1] * 30] * 2, [[0] * 30] * 2
        >>> r = pooled_contrast([ones, zeros, ones, ones], [1, -1, -1, 1], resamples=200)
        >>> r.estimate, (r.interval.low, r.interval.high), r.per_stratum, r.p_value == 2 / 2**30
        (1.0, (1.0, 1.0), (1.0, 1.0), True)
    """
    clusters, level, resamples = _check_clusters(clusters), _check_level(level), _check_resamples(resamples)
    if isinstance(outcomes, Mapping) or len(outcomes) == 0:
        raise ValueError(f"outcomes must be a non-empty sequence of per-method outcomes, got {outcomes!r}")
    if len(coefficients) != len(outcomes):
        raise ValueError(f"need one coefficient per outcome array, got {len(coefficients)} for {len(outcomes)}")
    for c in coefficients:
        if isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c):
            raise ValueError(f"coefficients must be finite numbers, got {c!r} in {list(coefficients)!r}")
    keys, xs = _grids(list(outcomes), [f"outcomes[{i}]" for i in range(len(outcomes))])
    coef = tuple(float(c) for c in coefficients)
    interval, p, test, per = _compare(xs, torch.tensor(coef, dtype=torch.float64), clusters, resamples, seed, level)
    return PooledComparison("contrast", interval, p, test, xs[0].shape[0], xs[0].shape[1], per, clusters, keys,
                            coefficients=coef)


def pooled_retention(method, reference, *, resamples: int = 10_000, seed: int = 0,
                     level: float = 0.95) -> PooledComparison:
    """Retention ``mean_d p_method(d) / p_ref``: the share of the synchronous success kept, averaged over the grid.

    ``method``: ``[D, n]`` outcomes (or ``{delay: [n]}``); ``reference``: the ``[n]`` outcomes of
    the synchronous run (``d = 0``) on the same episodes. The interval is the percentile bootstrap
    over whole episodes (draws whose resampled ``p_ref`` is 0 are dropped); ``per_stratum`` is
    ``p_method(d) / p_ref``; no test (``p_value`` is ``None``).

    Example:
        >>> r = pooled_retention({5: [1, 1, 0, 0], 6: [1, 0, 0, 0]}, [1, 1, 1, 0], resamples=500)
        >>> r.estimate, r.per_stratum, r.p_value                                  # 0.375 / 0.75
        (0.5, (0.6666666666666666, 0.3333333333333333), None)
    """
    level, resamples = _check_level(level), _check_resamples(resamples)
    keys, (x,) = _grids([method], ["method"])
    ref = _outcomes(reference, "reference").double()
    if ref.numel() != x.shape[1]:
        raise ValueError(f"reference must hold the method's {x.shape[1]} episodes, got {ref.numel()} values")
    p_ref = float(ref.mean())
    if p_ref == 0:
        raise ValueError(f"reference never succeeded (p_ref = 0 on {ref.numel()} episodes): retention is undefined")
    rates = x.double().mean(1)
    estimate = float(rates.mean()) / p_ref
    means = _resampled_means(torch.stack([x.double().mean(0), ref], 1), resamples,
                             torch.Generator().manual_seed(int(seed)))
    draws = torch.where(means[:, 1] > 0, means[:, 0] / means[:, 1], torch.full_like(means[:, 0], float("nan")))
    low, high = _order_statistic_interval(draws, level)
    interval = Interval(estimate, min(low, estimate), max(high, estimate), level,
                        f"episode bootstrap (B={resamples}, seed={seed})")
    return PooledComparison("retention", interval, None, "none", x.shape[0], x.shape[1],
                            tuple(float(r) / p_ref for r in rates), "episode", keys)


# ----------------------------------------------------------------------------- planning
def episode_differences(a, b) -> Tensor:
    """Per-episode summed differences ``D_i = sum_d (a_di - b_di)`` (float64 ``[n]``), for :func:`sign_flip_power`.

    Example:
        >>> episode_differences([[1, 0, 1], [1, 0, 0]], [[0, 0, 1], [0, 1, 0]])
        tensor([ 2., -1.,  0.], dtype=torch.float64)
    """
    _, (ta, tb) = _grids([a, b], ["a", "b"])
    return (ta.double() - tb.double()).sum(0)


def mcnemar_sample_size(delta: float, discordance: float, *, level: float = 0.95, power: float = 0.8) -> int:
    """Pairs a two-sided McNemar test at ``1 - level`` needs to detect ``delta = p10 - p01`` (Connor 1987).

    ``power`` is the target probability of rejecting at that ``delta``.

    With the discordance ``psi = p10 + p01``:
    ``n = ceil((z_{1-alpha/2} sqrt(psi) + z_power sqrt(psi - delta^2))^2 / delta^2)``.
    Requires ``0 < |delta| <= psi <= 1``.

    Example (``p10 = 0.25``, ``p01 = 0.10``):
        >>> mcnemar_sample_size(0.15, 0.35), mcnemar_sample_size(-0.15, 0.35, power=0.9)
        (120, 160)
    """
    level = _check_level(level)
    if isinstance(power, bool) or not isinstance(power, (int, float)) or not 0.0 < power < 1.0:
        raise ValueError(f"power must be a number in (0, 1), got {power!r}")
    for name, v in (("delta", delta), ("discordance", discordance)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{name} must be a finite number, got {v!r}")
    if not 0 < abs(delta) <= discordance <= 1:
        raise ValueError(f"need 0 < |delta| <= discordance <= 1, got delta={delta!r}, discordance={discordance!r}")
    za, zb = normal_quantile(level), statistics.NormalDist().inv_cdf(power)
    n = (za * math.sqrt(discordance) + zb * math.sqrt(discordance - delta * delta)) ** 2 / (delta * delta)
    return max(1, math.ceil(n - 1e-9))


def sign_flip_power(per_episode_differences, n: int, *, level: float = 0.95, draws: int = 2000,
                    seed: int = 0) -> float:
    """Power of the pooled sign-flip test at ``n`` episodes, by resampling a pilot's per-episode differences.

    Each of ``draws`` simulated studies picks ``n`` values ``D_i`` with replacement from the pilot
    (e.g. :func:`episode_differences`) and applies the test in its normal approximation: under
    sign flips ``T = sum_i D_i`` has mean 0 and variance ``sum_i D_i^2``, so ``H0`` is rejected
    when ``|T| > z_{1-alpha/2} sqrt(sum_i D_i^2)`` (never when all ``D_i = 0``). Returns the share
    rejected; increase ``n`` until it reaches the target power.

    Example (a pilot where A wins on every episode: rejected once ``sqrt(n) > 1.96``):
        >>> sign_flip_power([1.0] * 10, 3), sign_flip_power([1.0] * 10, 4)
        (0.0, 1.0)
    """
    level = _check_level(level)
    pilot = _values(per_episode_differences, "per_episode_differences")
    if not bool(torch.isfinite(pilot).all()):
        raise ValueError(f"per_episode_differences must be finite, got {pilot.tolist()!r}")
    for name, v, least in (("n", n, 1), ("draws", draws, 1)):
        if isinstance(v, bool) or not isinstance(v, int) or v < least:
            raise ValueError(f"{name} must be an int >= {least}, got {v!r}")
    z = normal_quantile(level)
    g = torch.Generator().manual_seed(int(seed))
    rejected, block = 0, max(1, 4_000_000 // n)
    for start in range(0, draws, block):
        b = min(block, draws - start)
        d = pilot[torch.randint(pilot.numel(), (b, n), generator=g)]
        t, spread = d.sum(1).abs(), d.square().sum(1).sqrt()
        rejected += int(((spread > 0) & (t > z * spread)).sum())
    return rejected / draws
