"""Envs: the delay transform and its latency strategies, the embedded benchmark env, a test env."""
from .delay import AGGREGATIONS, EXECUTED_STEPS, DelayTransform, default_aggregation, window_key
from .demonstrator import DemonstratorConfig, ScriptedDemonstrator
from .embedded import OBS_DIM, EmbeddedEnv, EmbeddedEnvConfig
from .latency import DelayStrategy, FixedDelay, RandomDelay, TraceDelay
from .testing import IntegratorEnv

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
    "EmbeddedEnv",
    "EmbeddedEnvConfig",
    "OBS_DIM",
    "ScriptedDemonstrator",
    "DemonstratorConfig",
    "IntegratorEnv",
]
