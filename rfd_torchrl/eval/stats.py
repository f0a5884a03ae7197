"""Summary statistics for closed-loop evaluation (paper Sec. 4.2, "Real-Time Execution").

* :func:`wilson_interval`: the Wilson score interval of a success rate,
  ``(p + z^2/2n ± z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)`` (95% for ``z = 1.96``);
  unlike the normal interval it stays inside ``[0, 1]`` and is not empty at ``p = 0, 1``.
* :func:`mean_sem`: the mean and its standard error ``std / sqrt(n)``.
"""
from __future__ import annotations

import math

import torch

__all__ = ["wilson_interval", "mean_sem"]


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval ``(low, high)`` for ``successes`` out of ``n`` trials.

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
    """Mean and standard error of the mean (``nan`` SEM for a single value).

    Example:
        >>> mean_sem([1.0, 2.0, 3.0])
        (2.0, 0.5773502691896258)
    """
    x = torch.as_tensor(values, dtype=torch.float64).flatten()
    if x.numel() == 0:
        raise ValueError("mean_sem needs at least one value, got an empty sequence")
    sem = float(x.std(unbiased=True) / math.sqrt(x.numel())) if x.numel() > 1 else float("nan")
    return float(x.mean()), sem
