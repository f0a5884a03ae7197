"""Pure functions of the flow-matching core: path, flow times, Euler integration.

Flow time runs from ``1`` (noise) to ``0`` (data): ``z = tau * eps + (1 - tau) * B``.
The samplers of the baselines live here too, as pure functions of a velocity field:
RTC's guided sampling (:mod:`.guidance`) and PAINT's inversion and repainting
(:mod:`.repaint`); the proposer modules in :mod:`rfd_torchrl.modules.proposers` are thin
wrappers around them.
"""
from rfd_torchrl.flow.guidance import RTC_SCHEDULES, rtc_guidance_weight, rtc_guided_velocity, rtc_prefix_weights, rtc_sample
from rfd_torchrl.flow.path import expand_time, interpolate, predicted_endpoint, velocity_target
from rfd_torchrl.flow.repaint import paint_sample
from rfd_torchrl.flow.prefix import behind_prefix, segment_at, shift_right
from rfd_torchrl.flow.solver import VelocityFn, align_prefix, euler_integrate, euler_invert, time_grid
from rfd_torchrl.flow.times import (
    BetaTime,
    TimeSampler,
    UniformTime,
    as_delay,
    make_time_sampler,
    per_position_time,
    prefix_mask,
)

__all__ = [
    "RTC_SCHEDULES",
    "rtc_guidance_weight",
    "rtc_guided_velocity",
    "rtc_prefix_weights",
    "rtc_sample",
    "paint_sample",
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
