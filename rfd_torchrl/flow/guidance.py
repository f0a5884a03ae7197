"""Real-Time Chunking's guided sampling (Black, Galliker, Levine 2025) as pure functions (docs/method.md, Baselines).

RTC samples the base VLA at ``o-`` (uniform flow time) and, at every Euler step, pulls
the predicted endpoint ``B_hat = z - tau v`` towards the previous plan ``Y``
(``Y[0:d] = P``, ``Y[d:H-s]`` the previous chunk's later actions) with a
vector-Jacobian product through the whole network:

    g  = (dB_hat / dz)^T [ w * (Y - B_hat) ]          (reverse mode, autograd)
    t  = 1 - tau,  r2 = (1-t)^2 / (t^2 + (1-t)^2),  gw = min(beta, (1-t) / (t r2))
    v' = v - gw * g,   z <- z - v' / N

with prefix weights ``w`` (:func:`rtc_prefix_weights`, ``start = d``, ``end = H - s``)
and ``gw = beta`` at ``t = 0``. ``z.requires_grad_()`` is set *before* ``v`` is
computed, so the Jacobian is the network's (LeRobot's RTC computes ``v`` first and
gets the identity); ``stop_gradient=True`` reproduces that identity-Jacobian variant
for comparison. Positions where the previous plan is not real (the first chunk of an
episode, positions past the previous chunk's end) must get ``w = 0``: multiply the
weights by the validity mask (:data:`~rfd_torchrl.keys.PREV_VALID`), as
:class:`~rfd_torchrl.modules.proposers.RTCProposer` does.
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

from rfd_torchrl.flow.path import predicted_endpoint
from rfd_torchrl.flow.solver import VelocityFn, time_grid
from rfd_torchrl.flow.times import as_delay
from rfd_torchrl.utils.checks import check_int

__all__ = ["RTC_SCHEDULES", "rtc_prefix_weights", "rtc_guidance_weight", "rtc_guided_velocity", "rtc_sample"]


#: Prefix-weight schedules of the reference implementation.
RTC_SCHEDULES = ("exp", "linear", "ones", "zeros")


def rtc_prefix_weights(d, H: int, s: int, schedule: str = "exp") -> Tensor:
    """RTC's per-position guidance weights ``w`` ``[*B, H]`` (docs/method.md, Baselines).

    With ``start = min(d, end)`` and ``end = H - s``:

    * ``linear``: ``w_i = clip((start - 1 - i) / (end - start + 1) + 1, 0, 1)``
      (``1`` on ``i < d``, decaying linearly over ``d <= i < end``);
    * ``exp`` (default): the linear weights mapped by ``w * (exp(w) - 1) / (e - 1)``;
    * ``ones``: ``w_i = 1``; ``zeros`` (hard masking): ``w_i = 1[i < start]``;

    and in every schedule ``w_i = 0`` for ``i >= end``.

    Args:
        d: delay, an int or a long tensor ``[*B]`` (a delay per batch element).
        H: chunk length. s: execution horizon (``1 <= s <= H``).
        schedule: one of :data:`RTC_SCHEDULES`.

    Example:
        >>> rtc_prefix_weights(2, 8, 3, "linear")
        tensor([1.0000, 1.0000, 0.7500, 0.5000, 0.2500, 0.0000, 0.0000, 0.0000])
        >>> rtc_prefix_weights(torch.tensor([0, 2]), 8, 3, "zeros")[1]
        tensor([1., 1., 0., 0., 0., 0., 0., 0.])
    """
    if schedule not in RTC_SCHEDULES:
        raise ValueError(f"unknown RTC prefix-weight schedule {schedule!r}; expected one of {list(RTC_SCHEDULES)}")
    check_int("chunk length H", H, 1)
    if check_int("execution horizon s", s, 1) > H:
        raise ValueError(f"execution horizon s must be an integer in [1, H={H}], got {s!r}")
    dd = as_delay(d, d.shape if isinstance(d, Tensor) else ())
    end = int(H) - int(s)
    i = torch.arange(int(H), device=dd.device, dtype=torch.float32)
    start = dd.clamp(max=end).to(torch.float32).unsqueeze(-1)
    if schedule == "ones":
        w = torch.ones_like(i).expand(start.shape[:-1] + i.shape)
    elif schedule == "zeros":
        w = (i < start).to(torch.float32)
    else:
        w = ((start - 1 - i) / (end - start + 1) + 1).clamp(0.0, 1.0)
        if schedule == "exp":
            w = w * torch.expm1(w) / (math.e - 1)
    return torch.where(i >= end, torch.zeros((), device=w.device), w)


def rtc_guidance_weight(tau: Tensor | float, max_guidance_weight: float = 10.0) -> Tensor:
    """RTC's guidance weight ``gw = min(beta, (1-t) / (t r2))`` at clean time ``t = 1 - tau``.

    ``r2 = (1-t)^2 / (t^2 + (1-t)^2)``, so ``(1-t) / (t r2) = (t^2 + (1-t)^2) / (t (1-t))``,
    evaluated in that form; ``gw = beta`` at ``t = 0`` (``tau = 1``, pure noise).

    Example:
        >>> rtc_guidance_weight(torch.tensor([1.0, 0.5]), 10.0)
        tensor([10.,  2.])
    """
    if not max_guidance_weight > 0:
        raise ValueError(f"max guidance weight beta must be > 0, got {max_guidance_weight!r}")
    if not isinstance(tau, Tensor):
        tau = torch.tensor(float(tau))
    t = 1.0 - tau
    den = t * (1.0 - t)
    ratio = (t * t + (1.0 - t) ** 2) / torch.where(den > 0, den, torch.ones_like(den))
    return torch.where(den > 0, ratio.clamp(max=max_guidance_weight), torch.full_like(den, max_guidance_weight))


def rtc_guided_velocity(
    velocity_fn: VelocityFn,
    z: Tensor,
    tau: Tensor,
    target: Tensor,
    weights: Tensor,
    *,
    max_guidance_weight: float = 10.0,
    stop_gradient: bool = False,
) -> Tensor:
    """One RTC guided velocity ``v' = v - gw * (dB_hat/dz)^T [w * (Y - B_hat)]``.

    Batched over all leading dimensions: the samples do not interact, so the
    gradient of the summed inner product is the per-sample vector-Jacobian product.
    Gradients are enabled here whatever the caller's mode (not inference mode: see
    :class:`RTCProposer`); the result is detached.

    Args:
        velocity_fn: ``v(z, tau)`` with per-position times (the context closed over).
        z: current state ``[..., H, A]``. tau: per-position time ``[..., H]`` (uniform).
        target: ``Y`` ``[..., H, A]``. weights: ``w`` broadcastable to ``[..., H]``.
        max_guidance_weight: ``beta``. stop_gradient: use the identity Jacobian.

    Example:
        >>> z, Y = torch.zeros(1, 3, 1), torch.ones(1, 3, 1)
        >>> tau, w = torch.ones(1, 3), torch.tensor([1.0, 0.5, 0.0])
        >>> v = rtc_guided_velocity(lambda z, tau: -z, z, tau, Y, w, max_guidance_weight=2.0)
        >>> v[0, :, 0].tolist()  # B_hat = 2 z: Jacobian 2 I, gw = beta at tau = 1
        [-4.0, -2.0, -0.0]
    """
    gw = rtc_guidance_weight(tau.detach(), max_guidance_weight).to(z.dtype).unsqueeze(-1)
    w = weights.to(z.dtype).unsqueeze(-1)
    if stop_gradient:
        with torch.no_grad():
            v = velocity_fn(z, tau)
            endpoint = predicted_endpoint(z, tau, v)
            g = torch.where(w > 0, w * (target - endpoint), torch.zeros((), dtype=z.dtype, device=z.device))
        return (v - gw * g).detach()
    with torch.enable_grad():
        z_in = z.detach().requires_grad_(True)
        v = velocity_fn(z_in, tau)
        endpoint = predicted_endpoint(z_in, tau, v)
        # Positions past the guidance horizon have w = 0; `where` keeps unused Y out.
        error = torch.where(w > 0, w * (target - endpoint.detach()), torch.zeros((), dtype=z.dtype, device=z.device))
        (g,) = torch.autograd.grad(endpoint, z_in, grad_outputs=error)
    return (v.detach() - gw * g).detach()


def rtc_sample(
    velocity_fn: VelocityFn,
    noise: Tensor,
    num_steps: int,
    *,
    target: Tensor,
    weights: Tensor,
    max_guidance_weight: float = 10.0,
    stop_gradient: bool = False,
) -> Tensor:
    """Integrates RTC's guided flow from ``tau = 1`` to ``0``: ``z <- z - v'(z, tau_k) / N``.

    ``v'`` is :func:`rtc_guided_velocity` at ``tau_k = 1 - k/N`` (uniform over
    positions: RTC conditions the base VLA on ``o-`` only). Static shapes, no host
    syncs.

    Example:
        >>> Y = torch.ones(2, 4, 1)
        >>> w = rtc_prefix_weights(2, 4, 1)
        >>> out = rtc_sample(lambda z, tau: torch.zeros_like(z), torch.zeros(2, 4, 1), 10, target=Y, weights=w)
        >>> bool((out[:, :2] > 0.5).all()), bool((out[:, 3] == 0).all())
        (True, True)
    """
    z = noise
    for tau_k in time_grid(num_steps):
        tau = torch.full(noise.shape[:-1], tau_k, dtype=noise.dtype, device=noise.device)
        v = rtc_guided_velocity(
            velocity_fn, z, tau, target, weights, max_guidance_weight=max_guidance_weight, stop_gradient=stop_gradient
        )
        z = z - v / num_steps
    return z
