"""Delay strategies: how many control steps each plan arrives late.

A delay ``d`` is a whole number of control steps, not a wall-clock latency: the number
of actions of the executed continuation that are committed while the next chunk is
inferred (paper Sec. 2, the execution timeline). The delay transform
(:class:`rfd_torchrl.envs.delay.DelayTransform`) asks its strategy for the delay ``d'``
of the next handoff once per macro-step. A strategy is a small object with

* :attr:`DelayStrategy.max_delay` -- the largest delay it can return (``d_max``), which
  sizes the prefix entry and is validated against ``s`` and ``H`` when the transform is
  built (a strategy without it is refused there);
* :meth:`DelayStrategy.sample` ``(batch_shape, generator) -> long tensor`` in
  ``{0, ..., max_delay}`` (a non-integral delay is an error, not floored);
* :meth:`DelayStrategy.on_reset` ``(mask)`` -- called by the transform at every (partial)
  env reset with the ``[*batch]`` bool mask of the envs that reset: a stateful strategy
  (a per-env Markov chain) restarts those envs' state there. No-op by default;
* :meth:`DelayStrategy.reset` -- optional rewind called by the user, never by the
  transform (a trace plays on across episode resets, so its delays do not depend on when
  episodes end).

To add one (e.g. a delay that depends on a load model), subclass
:class:`DelayStrategy`, set ``max_delay`` and implement ``sample`` (``docs/delay_transform.md``
has a log-normal latency and a Markov-chain example). A latency measured in seconds becomes
control steps with ``ceil(latency / control_period)`` (:class:`TraceDelay`).
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import Tensor

from rfd_torchrl.delays import DelayDistribution
from rfd_torchrl.utils.checks import check_int

__all__ = ["DelayStrategy", "FixedDelay", "RandomDelay", "TraceDelay"]


class DelayStrategy:
    """Base class: draws the delay ``d'`` (control steps) of each handoff (paper Sec. 2).

    Subclasses set :attr:`max_delay` (there is no default: the transform refuses a
    strategy without it) and implement :meth:`sample`; stateful ones override
    :meth:`on_reset`.

    Example:
        >>> class AlwaysOne(DelayStrategy):
        ...     max_delay = 1
        ...     def sample(self, batch_shape, generator=None):
        ...         return torch.ones(batch_shape, dtype=torch.long)
        >>> AlwaysOne().sample((2,)).tolist()
        [1, 1]
    """

    #: Largest delay this strategy can return (``d_max``); every subclass must set it.
    max_delay: int

    def sample(self, batch_shape: Sequence[int], generator: torch.Generator | None = None) -> Tensor:
        """Returns a long tensor of shape ``batch_shape`` with values in ``0..max_delay``."""
        raise NotImplementedError(f"{type(self).__name__} must implement sample(batch_shape, generator)")

    def on_reset(self, mask: Tensor) -> None:
        """Called by the delay transform at every (partial) reset; ``mask`` ``[*batch]`` bool marks the envs that reset.

        The batch is the one :meth:`sample` draws for (with a sharded transform, the whole
        batch ``[total]``, only the transform's rows set). The first reset marks every env.
        Default: nothing (the provided strategies keep no per-env state).

        Example:
            >>> FixedDelay(1).on_reset(torch.tensor([True, False]))  # no state: nothing to do
        """

    def reset(self) -> None:
        """Rewinds a stateful strategy (called by the user, not by the transform)."""


class FixedDelay(DelayStrategy):
    """The constant delay ``d`` at every handoff (``d = 0`` is synchronous execution).

    Example:
        >>> FixedDelay(2).sample((3,)).tolist()
        [2, 2, 2]
    """

    def __init__(self, delay: int):
        self.delay = check_int("delay", delay, 0)
        self.max_delay = self.delay

    def sample(self, batch_shape, generator=None):
        """Returns ``d`` everywhere."""
        return torch.full(tuple(batch_shape), self.delay, dtype=torch.long)

    def __repr__(self) -> str:
        return f"FixedDelay({self.delay})"


class RandomDelay(DelayStrategy):
    """An i.i.d. delay per env and per handoff drawn from a :class:`DelayDistribution`.

    Example:
        >>> strat = RandomDelay(DelayDistribution.uniform(3))
        >>> strat.max_delay
        3
        >>> d = strat.sample((100,), torch.Generator().manual_seed(0))
        >>> bool(d.min() >= 0 and d.max() <= 3)
        True
    """

    def __init__(self, distribution: DelayDistribution):
        if not isinstance(distribution, DelayDistribution):
            raise TypeError(f"RandomDelay expects a DelayDistribution, got {distribution!r}")
        self.distribution = distribution
        self.max_delay = distribution.max

    def sample(self, batch_shape, generator=None):
        """Draws ``d ~ p(d)`` independently for every entry of ``batch_shape``."""
        return self.distribution.sample(tuple(batch_shape), generator=generator)

    def __repr__(self) -> str:
        return f"RandomDelay({self.distribution!r})"


class TraceDelay(DelayStrategy):
    """Replays a measured latency trace, one entry per handoff (cyclically).

    The trace is in control steps, or in seconds when ``control_period`` (seconds per
    control step) is given; a latency ``l`` seconds is then ``d = ceil(l / period)``
    control steps (the robot cannot switch mid-step). Every env of a batch receives the
    same trace entry at a given handoff; ``offset`` shifts the starting point;
    :meth:`reset` rewinds the trace.

    Example:
        >>> TraceDelay([0.031, 0.05, 0.1], control_period=0.02).trace.tolist()
        [2, 3, 5]
        >>> t = TraceDelay([1, 0, 2])
        >>> [t.sample((2,)).tolist() for _ in range(4)]
        [[1, 1], [0, 0], [2, 2], [1, 1]]
    """

    def __init__(self, trace, *, control_period: float | None = None, offset: int = 0):
        values = torch.as_tensor(trace, dtype=torch.float64).flatten()
        if values.numel() == 0:
            raise ValueError(f"the latency trace must be non-empty, got {trace!r}")
        if not torch.isfinite(values).all() or (values < 0).any():
            raise ValueError(f"latencies must be finite and >= 0, got {values.tolist()}")
        if control_period is not None:
            if not (isinstance(control_period, (int, float)) and math.isfinite(control_period) and control_period > 0):
                raise ValueError(f"control_period must be a positive number of seconds, got {control_period!r}")
            # a small tolerance so that 0.04 / 0.02 stays 2, not 3, in floating point
            values = torch.ceil(values / control_period - 1e-9).clamp_min(0)
        elif not torch.equal(values, values.round()):
            raise ValueError(
                f"a trace without control_period must hold integer control steps, got {values.tolist()}"
            )
        self.trace = values.to(torch.long)
        self.offset = check_int("offset", offset, 0)
        self.max_delay = int(self.trace.max())
        self._position = self.offset

    def sample(self, batch_shape, generator=None):
        """Returns the next trace entry for every env and advances the trace."""
        value = self.trace[self._position % self.trace.numel()]
        self._position += 1
        return value.expand(tuple(batch_shape)).clone()

    def reset(self) -> None:
        """Rewinds the trace to ``offset``."""
        self._position = self.offset

    def __repr__(self) -> str:
        return f"TraceDelay(len={self.trace.numel()}, max_delay={self.max_delay})"
