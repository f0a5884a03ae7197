"""Wall-clock latency of one call: mean and p99 after warm-up (the paper's App. E.4, "Timing Attribution").

The paper times proposal generation and resolution separately, each "including
preprocessing, CPU-GPU transfers, model computation, and CPU outputs" (App. E.4). :func:`measure_latency` does the same for any zero-argument callable: it
runs ``warmup`` untimed calls, then ``repeats`` timed ones, and every call -- timed or
not -- ends with a host read of the result (:func:`host_read`), so asynchronous device
work is inside the measured interval. Per timed call ``i`` the latency is
``t_i = clock() after the host read - clock() before the call``, and::

    mean = (1 / n) sum_i t_i,        p99 = t_(ceil(0.99 n))   (nearest rank of the sorted t)

With fewer than 100 repeats the p99 is therefore the slowest call.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any, Callable, Mapping, Sequence

import torch
from tensordict import TensorDictBase

from rfd_torchrl.utils.checks import check_int

__all__ = ["LatencyStats", "host_read", "measure_latency"]


def host_read(value: Any) -> Any:
    """Copies every tensor of ``value`` to host memory (waits for the device work that produces it).

    Tensors and tensordicts are copied with ``.cpu()``; mappings, lists and tuples are
    read element-wise; anything else is returned unchanged.

    Example:
        >>> host_read({"chunk": torch.ones(2), "name": "rfd"})["chunk"].device
        device(type='cpu')
    """
    if isinstance(value, (torch.Tensor, TensorDictBase)):
        return value.cpu()
    if isinstance(value, Mapping):
        return {k: host_read(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(host_read(v) for v in value)
    return value


@dataclass(frozen=True)
class LatencyStats:
    """Mean and p99 (nearest rank) of ``repeats`` timed calls, in milliseconds (module doc).

    Example:
        >>> stats = LatencyStats.from_times([2.0, 1.0, 3.0], warmup=1)
        >>> stats.mean_ms, stats.p99_ms, stats.as_dict()["repeats"]
        (2.0, 3.0, 3)
    """

    mean_ms: float
    p99_ms: float
    repeats: int
    warmup: int

    @classmethod
    def from_times(cls, times_ms: Sequence[float], *, warmup: int) -> "LatencyStats":
        """The statistics of the timed calls' latencies ``times_ms`` (at least one)."""
        times = sorted(float(t) for t in times_ms)
        if not times:
            raise ValueError(f"need at least one timed call, got {list(times_ms)!r}")
        p99 = times[math.ceil(0.99 * len(times)) - 1]
        return cls(mean_ms=math.fsum(times) / len(times), p99_ms=p99, repeats=len(times), warmup=int(warmup))

    def as_dict(self) -> dict:
        """``{"mean_ms", "p99_ms", "repeats", "warmup"}`` (a stage summary)."""
        return asdict(self)


def measure_latency(
    fn: Callable[[], Any],
    *,
    repeats: int,
    warmup: int = 3,
    clock: Callable[[], float] = time.perf_counter,
) -> LatencyStats:
    """Latency of ``fn()`` including a host read of its result: mean and p99 after warm-up (module doc).

    Args:
        fn: the call to time, without arguments (prepare its inputs inside it when
            preprocessing belongs to the measurement).

    Keyword Args:
        repeats: timed calls ``n`` (>= 1).
        warmup: untimed calls before them (>= 0), e.g. for allocator and kernel caches.
        clock: seconds as a float (``time.perf_counter``; a fake clock in tests).

    Example:
        >>> stats = measure_latency(lambda: torch.ones(64, 64) @ torch.ones(64, 64), repeats=5, warmup=1)
        >>> stats.repeats, 0.0 < stats.mean_ms <= stats.p99_ms
        (5, True)
    """
    if not callable(fn):
        raise TypeError(f"fn must be callable, got {fn!r}")
    repeats, warmup = check_int("repeats", repeats, 1), check_int("warmup", warmup, 0)
    for _ in range(warmup):
        host_read(fn())
    times = []
    for _ in range(repeats):
        start = clock()
        host_read(fn())
        times.append(1e3 * (clock() - start))
    return LatencyStats.from_times(times, warmup=warmup)
