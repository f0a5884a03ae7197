"""A two-mode chunk dataset with a known answer, for demos and statistical tests.

Each example has a scalar observation ``o ~ U(-1, 1)`` and a chunk of ``H`` 2-D
actions. With probability ``weight`` the chunk is the "right" mode, otherwise the
"left" one; both are straight lines in action space:

    a_i = (m * (0.5 + 0.5 * i / (H - 1)),  o * (1 - i / (H - 1))) + sigma * n,

with ``m = +1`` (right) or ``-1`` (left) and one Gaussian offset ``n`` per chunk. A
policy that learned the data reproduces both modes with proportions ``weight`` and
``1 - weight`` and follows ``o`` on the second coordinate.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict

from rfd_torchrl import keys
from rfd_torchrl.utils.checks import check_int

__all__ = ["two_mode_chunks", "mode_of"]


def two_mode_chunks(
    num: int,
    horizon: int,
    *,
    weight: float = 0.7,
    sigma: float = 0.05,
    generator: torch.Generator | None = None,
) -> TensorDict:
    """Draws ``num`` examples ``{"observation": [num, 1], ("vla_action", "chunk"): [num, H, 2], "mode": [num]}``.

    ``mode`` is ``True`` for the right mode (probability ``weight``); ``horizon`` is the
    chunk length ``H >= 2``.

    Example:
        >>> td = two_mode_chunks(1000, 8, generator=torch.Generator().manual_seed(0))
        >>> td["vla_action", "chunk"].shape, round(float(td["mode"].float().mean()), 1)
        (torch.Size([1000, 8, 2]), 0.7)
        >>> two_mode_chunks(10, 1)
        Traceback (most recent call last):
        ...
        ValueError: horizon (H) must be an integer >= 2, got 1
    """
    if not 0.0 <= weight <= 1.0:
        raise ValueError(f"weight must lie in [0, 1] (the right mode's probability), got {weight!r}")
    num, horizon = check_int("num", num, 1), check_int("horizon (H)", horizon, 2)  # H >= 2: i / (H - 1) is defined
    obs = torch.rand(num, 1, generator=generator) * 2 - 1
    mode = torch.rand(num, generator=generator) < weight
    sign = torch.where(mode, 1.0, -1.0)
    frac = torch.linspace(0.0, 1.0, horizon)
    x = sign[:, None] * (0.5 + 0.5 * frac)
    y = obs * (1.0 - frac)
    chunk = torch.stack([x, y], dim=-1) + sigma * torch.randn(num, 1, 2, generator=generator)
    return TensorDict({keys.OBSERVATION: obs, keys.ACTION_CHUNK: chunk, "mode": mode}, batch_size=[num])


def mode_of(chunk: torch.Tensor) -> torch.Tensor:
    """Classifies chunks ``[..., H, 2]`` by mode: ``True`` where the mean x-action is positive.

    Example:
        >>> mode_of(torch.tensor([[[0.6, 0.0], [1.0, 0.0]]]))
        tensor([True])
    """
    return chunk[..., 0].mean(-1) > 0
