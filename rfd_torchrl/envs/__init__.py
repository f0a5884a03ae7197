"""Generic env pieces every tier shares: the delay transform, delay strategies, parallel sharding.

* :mod:`rfd_torchrl.envs.delay`: :class:`DelayTransform`, a control-rate env seen at
  handoff level (one macro-step = one handoff);
* :mod:`rfd_torchrl.envs.delay_strategies`: how many control steps each plan arrives late
  (:class:`DelayStrategy` and the provided ones; a delay in control steps, not a
  wall-clock latency);
* :mod:`rfd_torchrl.envs.parallel`: one batch of envs simulated by several processes.

Benchmark envs live in :mod:`rfd_torchrl.tasks` (one package per tier).
"""
from rfd_torchrl.envs.delay import AGGREGATIONS, EXECUTED_STEPS, DelayTransform, default_aggregation, window_key
from rfd_torchrl.envs.delay_strategies import DelayStrategy, FixedDelay, RandomDelay, TraceDelay

__all__ = [
    "DelayTransform",
    "default_aggregation",
    "window_key",
    "EXECUTED_STEPS",
    "AGGREGATIONS",
    "DelayStrategy",
    "FixedDelay",
    "RandomDelay",
    "TraceDelay",
]
