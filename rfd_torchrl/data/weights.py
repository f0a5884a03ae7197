"""Per-step sampling weights of ``o+`` for the training buffer (:func:`~rfd_torchrl.data.make_training_buffer`)."""
from __future__ import annotations

import torch
from tensordict import TensorDict  # noqa: F401  (doctest)
from tensordict.utils import NestedKey
from torch import Tensor

from rfd_torchrl.utils.checks import check_int
from rfd_torchrl.data.demos import Demonstrations

__all__ = ["event_window_weights"]


def event_window_weights(demos: Demonstrations, key: NestedKey, *, window: int, boost: float) -> Tensor:
    """Per-step sampling weights ``[num_steps]``: ``1 + boost`` on the ``window`` steps after each event, else 1.

    ``key`` is a recorded boolean entry that fires on the step whose transition brought
    the event (the embedded env's ``keys.EVENT``: the hazard is in the observations
    from the next step on), so steps ``t + 1 .. t + window`` of the same episode are the
    reaction window. Used as the ``weights`` of
    :func:`~rfd_torchrl.data.make_training_buffer`, it trains every policy more often on
    the states that ask for a reaction.

    Example:
        >>> ev = torch.tensor([False, True, False, False, False])
        >>> ep = TensorDict({"observation": torch.zeros(5, 1), "action": torch.zeros(5, 1), "event": ev}, [5])
        >>> demos = Demonstrations.from_episodes([ep, ep.clone()])
        >>> event_window_weights(demos, "event", window=2, boost=3.0).tolist()
        [1.0, 1.0, 4.0, 4.0, 1.0, 1.0, 1.0, 4.0, 4.0, 1.0]
    """
    window = check_int("window", window, 0)
    if not (isinstance(boost, (int, float)) and boost >= 0):
        raise ValueError(f"boost must be a number >= 0, got {boost!r}")
    if key not in set(demos.data.keys(include_nested=True)):
        raise KeyError(f"the demonstrations hold no {key!r} entry (record it with extra_keys=[{key!r}])")
    flags = demos.data[key][:].reshape(demos.num_steps).bool()
    episode = torch.repeat_interleave(torch.arange(demos.num_episodes), demos.lengths)
    inside = torch.zeros(demos.num_steps, dtype=torch.bool)
    for lag in range(1, window + 1):
        inside[lag:] |= flags[:-lag] & (episode[lag:] == episode[:-lag])
    return 1.0 + boost * inside.double()
