"""Pure functions of the flow-matching core: path, flow times, Euler integration.

Flow time runs from ``1`` (noise) to ``0`` (data): ``z = tau * eps + (1 - tau) * B``.
"""
from .path import expand_time, interpolate, predicted_endpoint, velocity_target
from .prefix import behind_prefix, segment_at, shift_right
from .solver import VelocityFn, align_prefix, euler_integrate, euler_invert, time_grid
from .times import (
    BetaTime,
    TimeSampler,
    UniformTime,
    as_delay,
    make_time_sampler,
    per_position_time,
    prefix_mask,
)

__all__ = [
    "expand_time",
    "interpolate",
    "predicted_endpoint",
    "velocity_target",
    "behind_prefix",
    "shift_right",
    "segment_at",
    "VelocityFn",
    "align_prefix",
    "euler_integrate",
    "euler_invert",
    "time_grid",
    "BetaTime",
    "TimeSampler",
    "UniformTime",
    "as_delay",
    "make_time_sampler",
    "per_position_time",
    "prefix_mask",
]
