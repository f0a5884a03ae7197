"""Generic env pieces every tier shares: the delay transform, delay strategies, parallel sharding.

Benchmark envs live in :mod:`rfd_torchrl.tasks` (one package per tier).
"""
from rfd_torchrl.envs.delay import AGGREGATIONS, EXECUTED_STEPS, DelayTransform, default_aggregation, window_key
from rfd_torchrl.envs.delay_strategies import DelayStrategy, FixedDelay, RandomDelay, TraceDelay
from rfd_torchrl.envs.testing import IntegratorEnv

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
    "IntegratorEnv",
]
