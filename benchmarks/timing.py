"""Shared timing helper of the benchmark scripts: round-robin repeats, so load drift hits every candidate alike."""
from __future__ import annotations

import time
from typing import Callable, Mapping


def interleaved(fns: Mapping[str, Callable[[], object]], repeats: int, warmup: int = 3) -> dict[str, list[float]]:
    """Seconds per call of each function, ``repeats`` rounds of one call each, after ``warmup`` calls each.

    Example:
        >>> times = interleaved({"noop": lambda: None}, repeats=3, warmup=1)
        >>> len(times["noop"])
        3
    """
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return times
