"""What the delay transform refuses, each error naming the value, what was expected and what to do.

:class:`~rfd_torchrl.envs.delay.DelayTransform` calls these on its inputs:

* at construction, :func:`strategy_max_delay` (a strategy without ``max_delay`` or without
  ``sample`` fails here, not at the first step) and :func:`check_shard`;
* at every macro-step, :func:`checked_chunk` (the actor's chunk: present at the chunk
  key, shaped ``[*B, H, A]``, with the base env's action width ``A``) and
  :func:`checked_delays` (the strategy's draw: a tensor of whole numbers ``[*B]`` in
  ``0..d_max``; ``1.7`` is an error, never floored).

They only refuse inputs that were wrong before; accepted inputs are returned unchanged
(delays as ``long``, as the transform always cast them).
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from rfd_torchrl import keys
from rfd_torchrl.envs.delay_strategies import DelayStrategy
from rfd_torchrl.utils.checks import check_int

__all__ = ["strategy_max_delay", "check_shard", "checked_chunk", "checked_delays"]


def strategy_max_delay(strategy: DelayStrategy) -> int:
    """``strategy.max_delay`` (``d_max``) as an int ``>= 0``, or an error if it is missing or ``sample`` is not implemented.

    Example:
        >>> class Forgetful(DelayStrategy):
        ...     def sample(self, batch_shape, generator=None):
        ...         return torch.ones(batch_shape, dtype=torch.long)
        >>> strategy_max_delay(Forgetful())
        Traceback (most recent call last):
        ...
        TypeError: Forgetful has no max_delay: a DelayStrategy must state the largest delay its sample can return (set self.max_delay in __init__, or max_delay = ... on the class)
    """
    name = type(strategy).__name__
    if type(strategy).sample is DelayStrategy.sample:
        raise TypeError(f"{name} does not implement sample(batch_shape, generator): a DelayStrategy must return the "
                        "delays of the next handoff (a long tensor of shape batch_shape)")
    d_max = getattr(strategy, "max_delay", None)
    if d_max is None:
        raise TypeError(f"{name} has no max_delay: a DelayStrategy must state the largest delay its sample can return "
                        "(set self.max_delay in __init__, or max_delay = ... on the class)")
    return check_int(f"max_delay of {strategy!r}", d_max, 0)


def check_shard(shard) -> tuple[int, int] | None:
    """``shard`` as ``(first, total)`` ints with ``0 <= first < total`` (``None`` passes), else a ``ValueError``.

    Example:
        >>> check_shard((2, 4)), check_shard(None)
        ((2, 4), None)
        >>> check_shard((4, 4))
        Traceback (most recent call last):
        ...
        ValueError: shard must be (first, total) with 0 <= first < total, got (4, 4)
    """
    if shard is None:
        return None
    if (len(tuple(shard)) != 2 or any(isinstance(v, bool) or int(v) != v for v in shard)
            or not 0 <= shard[0] < shard[1]):
        raise ValueError(f"shard must be (first, total) with 0 <= first < total, got {shard!r}")
    return int(shard[0]), int(shard[1])


def checked_chunk(td: TensorDictBase, chunk_key: NestedKey, batch: torch.Size, H: int, action_dim: int,
                  action_key: NestedKey, *, env_keys=()) -> torch.Tensor:
    """The actor's chunk ``td[chunk_key]`` if it is a tensor ``[*batch, H, action_dim]``, else an error saying why.

    A missing chunk lists the keys the actor wrote (those of ``td`` outside ``env_keys``
    and the handoff entries), and says so when it wrote the base env's one-step action;
    a chunk without action dimension, a ``[*B, K, H, A]`` stack of proposals, another
    horizon and another action width (an action-width mismatch between policy and env)
    each get their own message.

    Example:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"action": torch.zeros(2, 1)}, [2])
        >>> checked_chunk(td, keys.ACTION_CHUNK, torch.Size([2]), 4, 1, "action")
        Traceback (most recent call last):
        ...
        KeyError: "no chunk at ('vla_action', 'chunk'): the actor must write a chunk [2, 4, 1] [*B, H, A] there (or pass DelayTransform(chunk_key=...)); keys it wrote besides the env's entries: ['action']; 'action' is the base env's one-step action: behind the delay transform the env takes a chunk of H=4 actions per step"
        >>> td[keys.ACTION_CHUNK] = torch.zeros(2, 4)
        >>> checked_chunk(td, keys.ACTION_CHUNK, torch.Size([2]), 4, 1, "action")
        Traceback (most recent call last):
        ...
        ValueError: the chunk at ('vla_action', 'chunk') has shape (2, 4), expected (2, 4, 1) [*B, H, A] (batch (2,), H=4, A=1); it has no action dimension: write chunk.unsqueeze(-1) for 1-D actions
    """
    expected = (*batch, H, action_dim)
    chunk = td.get(chunk_key, None)
    if chunk is None:
        env_keys = set(env_keys)
        written = sorted((k for k in td.keys(True, True) if k not in env_keys and k != "_step"
                          and not (isinstance(k, tuple) and k[0] == keys.HANDOFF)), key=str)
        hint = (f"; {action_key!r} is the base env's one-step action: behind the delay transform the env takes a "
                f"chunk of H={H} actions per step" if action_key in written else "")
        raise KeyError(f"no chunk at {chunk_key!r}: the actor must write a chunk {list(expected)} [*B, H, A] there "
                       f"(or pass DelayTransform(chunk_key=...)); keys it wrote besides the env's entries: "
                       f"{written}{hint}")
    if not isinstance(chunk, torch.Tensor):
        raise TypeError(f"the chunk at {chunk_key!r} must be a tensor {list(expected)} [*B, H, A], got "
                        f"{type(chunk).__name__}")
    shape, n = tuple(chunk.shape), len(batch)
    if chunk.ndim != n + 2 or shape[:n] != tuple(batch):
        hint = ""
        if chunk.ndim == n + 1 and shape[-1] == H:
            hint = ("; it has no action dimension: write chunk.unsqueeze(-1) for 1-D actions" if action_dim == 1
                    else f"; it has no action dimension (the env's actions have A={action_dim} entries)")
        elif chunk.ndim == n + 3:
            hint = "; that is K chunks per env: select one proposal per env before the env (a resolver)"
        raise ValueError(f"the chunk at {chunk_key!r} has shape {shape}, expected {expected} [*B, H, A] "
                         f"(batch {tuple(batch)}, H={H}, A={action_dim}){hint}")
    if shape[-2] != H:
        raise ValueError(f"expected a chunk with H={H} positions at {chunk_key!r}, got {shape}; the policy's "
                         f"horizon must be the transform's H={H}")
    if shape[-1] != action_dim:
        raise ValueError(f"action-width mismatch: the chunk at {chunk_key!r} has A={shape[-1]} action entries per "
                         f"step, the base env's action spec at {action_key!r} has A={action_dim}; make the policy "
                         f"produce the env's actions (e.g. action_dim={action_dim})")
    return chunk


def checked_delays(delays, strategy: DelayStrategy, batch: torch.Size, d_max: int, device=None) -> torch.Tensor:
    """``strategy``'s draw ``delays`` as a long tensor ``[*batch]`` in ``0..d_max``, else an error quoting it.

    Floating-point draws are accepted when they hold whole numbers (``2.0``) and refused
    otherwise (``1.7`` would be floored silently by a cast).

    Example:
        >>> from rfd_torchrl.envs.delay_strategies import FixedDelay
        >>> checked_delays(torch.tensor([2.0, 1.0]), FixedDelay(2), torch.Size([2]), 2).tolist()
        [2, 1]
        >>> checked_delays(torch.tensor([1.7, 1.0]), FixedDelay(2), torch.Size([2]), 2)
        Traceback (most recent call last):
        ...
        ValueError: the delay strategy FixedDelay(2) returned non-integral delays [1.7, 1]; a delay is a whole number of control steps: return a long tensor (round a latency up with torch.ceil, as TraceDelay does)
    """
    where = f"the delay strategy {strategy!r}"
    if not isinstance(delays, torch.Tensor):
        raise TypeError(f"{where} returned {delays!r}; sample must return a long tensor of shape {tuple(batch)}")
    if delays.is_floating_point() and not bool((delays == delays.round()).all()):
        shown = "[" + ", ".join(f"{v:g}" for v in delays.flatten().tolist()) + "]"
        raise ValueError(f"{where} returned non-integral delays {shown}; a delay is a whole number of "
                         "control steps: return a long tensor (round a latency up with torch.ceil, as TraceDelay "
                         "does)")
    delays = delays.to(device=device, dtype=torch.long)
    if delays.shape != batch or bool((delays < 0).any() or (delays > d_max).any()):
        raise ValueError(f"{where} returned {delays.tolist()}, expected shape {tuple(batch)} in 0..{d_max} (its "
                         "max_delay); make sample return one delay per env within 0..max_delay")
    return delays
