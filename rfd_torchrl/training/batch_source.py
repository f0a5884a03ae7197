"""The batch source of the library's TorchRL trainer: draws each step's batch and checkpoints its randomness.

:class:`BatchSourceHook` is :class:`~rfd_torchrl.training.trainer.StepTrainer`'s
``process_optim_batch`` hook (re-exported by :mod:`rfd_torchrl.training.trainer`).
"""
from __future__ import annotations

import weakref
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase  # noqa: F401  (doctest namespace)
from torchrl.data import ReplayBuffer
from torchrl.trainers import ReplayBufferTrainer, Trainer, TrainerHookBase

from rfd_torchrl.utils.checks import check_int

__all__ = ["BatchSourceHook"]


def _own_generators(obj) -> list[torch.Generator]:
    """``obj.generator`` if it is a ``torch.Generator``, else the ``.generator`` of its attributes (one level)."""
    own = getattr(obj, "generator", None)
    if isinstance(own, torch.Generator):
        return [own]
    found = []
    for value in getattr(obj, "__dict__", {}).values():
        if isinstance(value, torch.Generator):
            found.append(value)
        elif not isinstance(value, (torch.Tensor, TensorDictBase)) and isinstance(
                getattr(type(value), "generator", None), property):
            g = value.generator
            if isinstance(g, torch.Generator):
                found.append(g)
    return found


class BatchSourceHook(TrainerHookBase):
    """Draws the training batch of each step (``process_optim_batch``) and checkpoints its randomness.

    ``source`` is one of:

    * a callable ``batches(step) -> TensorDict`` (``step`` counts from 0);
    * a TorchRL :class:`~torchrl.data.ReplayBuffer`, sampled through TorchRL's
      :meth:`ReplayBufferTrainer.sample <torchrl.trainers.ReplayBufferTrainer.sample>`
      (``batch_size`` or the buffer's own);
    * an object with ``sample(batch_size=None)`` (a sampler).

    The state dict holds the state of every ``torch.Generator`` in ``generators``, plus
    the ones the source exposes itself (a sampler's ``.generator`` or, failing that, its
    attributes' ``.generator`` properties and ``torch.Generator`` attributes; a replay
    buffer's own generator and its
    sampler's), and a replay buffer's sampler state. Buffer contents
    are not checkpointed (offline data: rebuilt identically by the restarted run).
    ``transform`` maps each drawn batch (data-parallel training: this rank's shard).

    Example:
        >>> gen = torch.Generator().manual_seed(0)
        >>> hook = BatchSourceHook(lambda step: TensorDict({"x": torch.rand(2, generator=gen)}, [2]), generators=[gen])
        >>> state = hook.state_dict(); a = hook.draw(0)["x"]
        >>> hook.load_state_dict(state); bool((hook.draw(0)["x"] == a).all())
        True
    """

    def __init__(self, source, *, generators: Iterable[torch.Generator] = (), batch_size: int | None = None,
                 transform: Callable[[TensorDictBase], TensorDictBase] | None = None) -> None:
        self.source = source
        self.transform = transform
        self._sampler_state = None
        found: list[torch.Generator] = []
        if isinstance(source, ReplayBuffer):
            self._draw = ReplayBufferTrainer(source, batch_size=batch_size).sample
            self.kind = "replay_buffer"
            found += [getattr(source, "_rng", None), *_own_generators(source.sampler)]
            self._sampler_state = source.sampler
        elif callable(source):
            if batch_size is not None:
                raise ValueError(f"batch_size={batch_size!r} applies to a replay buffer or sampler, not to a "
                                 f"batches(step) callable ({type(source).__name__})")
            self._draw = None
            self.kind = "callable"
        elif callable(getattr(source, "sample", None)):
            self._draw = (lambda tick: source.sample()) if batch_size is None else (lambda tick: source.sample(batch_size))
            self.kind = "sampler"
            found += _own_generators(source)
        else:
            raise TypeError("the batch source must be a batches(step) callable, a torchrl ReplayBuffer or an object "
                            f"with .sample(), got {type(source).__name__}: {source!r}")
        if batch_size is not None:
            check_int("batch_size", batch_size, 1)
        gens: list[torch.Generator] = []
        for i, g in enumerate(generators):
            if not isinstance(g, torch.Generator):
                raise TypeError(f"generators[{i}] must be a torch.Generator, got {type(g).__name__}: {g!r}")
            gens.append(g)
        gens += [g for g in found if isinstance(g, torch.Generator)]
        self.generators: list[torch.Generator] = []
        for g in gens:  # each generator once, in order
            if not any(g is h for h in self.generators):
                self.generators.append(g)
        self._trainer: Callable[[], Any] | None = None

    def draw(self, step: int) -> TensorDictBase:
        """The batch of step ``step`` (0-based)."""
        batch = self.source(step) if self._draw is None else self._draw(None)
        if not isinstance(batch, TensorDictBase):
            raise TypeError(f"the batch source must return a TensorDict, got {type(batch).__name__} at step {step}")
        return batch if self.transform is None else self.transform(batch)

    def __call__(self, tick: TensorDictBase) -> TensorDictBase:
        # ``Trainer.optim_steps`` counts the step before drawing its batch: step index = count - 1.
        return self.draw(self._trainer()._optim_count - 1)

    def state_dict(self) -> dict[str, Any]:
        """``{"generators": [ByteTensor, ...], "sampler": {...}}``."""
        state: dict[str, Any] = {"generators": [g.get_state() for g in self.generators]}
        if self._sampler_state is not None:
            state["sampler"] = self._sampler_state.state_dict()
        return state

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        """Restores the generators (same number, same order) and the replay buffer's sampler."""
        saved = state_dict["generators"]
        if len(saved) != len(self.generators):
            raise ValueError(f"the checkpoint holds {len(saved)} generator states, this batch source has "
                             f"{len(self.generators)} generators")
        for g, s in zip(self.generators, saved):
            g.set_state(s.cpu())
        if self._sampler_state is not None and "sampler" in state_dict:
            self._sampler_state.load_state_dict(state_dict["sampler"])

    def register(self, trainer: Trainer, name: str = "batch_source") -> None:
        """Registers :meth:`__call__` at ``process_optim_batch`` and the hook as a checkpointed module."""
        self._trainer = weakref.ref(trainer)
        trainer.register_op("process_optim_batch", self)
        trainer.register_module(name, self)
