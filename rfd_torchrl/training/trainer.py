"""The library's training loop on TorchRL's own :class:`~torchrl.trainers.Trainer`, with checkpoints and resume.

:func:`make_trainer` builds a :class:`StepTrainer` (a thin :class:`torchrl.trainers.Trainer`
subclass) that runs the plain training loop (``tests/loop.py``, which it matches step for
step and bit for bit on CPU): AdamW and the warm-up / cosine ``LambdaLR`` of
:func:`~rfd_torchrl.training.optim.make_optimizer`, the sum of the ``loss_*`` entries,
gradient-norm clipping, history rows and logger scalars every ``log_every`` steps, an
optional callback. On top, it checkpoints with TorchRL's unified checkpointing
(:class:`torchrl.checkpoint.Checkpoint` in a :class:`torchrl.checkpoint.CheckpointRotation`
directory: weights, optimizer, scheduler, step counters, history, the process-global
RNGs and the batch source's ``torch.Generator`` states) and a run restarted with the same
arguments and ``checkpoint_dir`` continues from the newest checkpoint to bit-identical
final weights. :func:`train_with_trainer` builds and runs one, returning the history.

How it sits on TorchRL 0.15's Trainer:

* ``Trainer.train`` iterates a *collector* and cannot run without one (it calls
  ``iter(collector)``, ``collector.init_random_frames`` and ``collector.shutdown()``).
  Offline training has no environment, so the collector is :class:`StepClock`: it yields
  one empty ``TensorDict`` of batch size ``[1]`` per optimisation step, so TorchRL's frame
  counter (``collected_frames``, ``total_frames``) counts optimisation steps and its
  ``save_trainer_interval`` and rotation step are in steps. The data come from the
  ``process_optim_batch`` stage, exactly like TorchRL's
  :class:`~torchrl.trainers.ReplayBufferTrainer` (whose ``sample`` is used for replay
  buffers): :class:`BatchSourceHook` replaces the tick by ``batches(step)``,
  ``replay_buffer.sample()`` or ``sampler.sample()``.
  (``OfflineToOnlineTrainer`` also trains without a collector, but it is a SAC trainer:
  it needs an actor-critic loss with an ``actor_network`` and target updaters.)
* The update is an :class:`~torchrl.trainers.OptimizationStepper`, :class:`LossSumStepper`,
  not :class:`~torchrl.trainers.DefaultOptimizationStepper`: the latter adds a
  ``grad_norm`` entry (the history rows would differ from the plain loop's) and reads it back
  to the host every step.
* The schedule is TorchRL's :class:`~torchrl.trainers.LRSchedulerHook` (``interval="optim"``)
  around ``make_optimizer``'s ``LambdaLR``.
* Logging and the progress bar are ours (``post_optim_complete_log``, ``setup``,
  ``post_steps``, ``shutdown`` hooks) so that the rows, the logger's names
  ``f"{desc}/{key}"`` and steps are the plain loop's; TorchRL's own logging accumulates every
  step's losses in memory and its bar redraws every step.
* Checkpoints are TorchRL's: ``Trainer(checkpoint=<a Checkpoint>, checkpoint_rotation=
  CheckpointRotation(checkpoint_dir, keep_last=...))``, saved every ``checkpoint_every``
  steps and at the end, restored with ``Trainer.load_from_file`` (newest checkpoint of
  the directory; global RNG last). ``Checkpoint.save`` writes into a hidden staging
  directory and publishes it with ``os.replace``, so a killed run leaves either a whole
  checkpoint or none; the staged files are ``fsync``-ed before (:class:`~rfd_torchrl.training.checkpointing.DurableCheckpoint`,
  as :mod:`rfd_torchrl.utils.io` does), and stale staging directories of killed saves
  are removed at the next start.
"""
from __future__ import annotations

import json
import os
import weakref
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.checkpoint import Checkpoint, CheckpointRotation
from torchrl.trainers import LRSchedulerHook, OptimizationStepper, Trainer, TrainerHookBase
from tqdm.auto import tqdm

from rfd_torchrl.training.batch_source import BatchSourceHook
from rfd_torchrl.training.checkpointing import CHECKPOINT_PREFIX, DurableCheckpoint, remove_stale_staging
from rfd_torchrl.utils.checks import check_int
from rfd_torchrl.objectives.common import masked_mean_reduction
from rfd_torchrl.utils.distributed import all_reduce_mean, presample_flow_randomness, shard, wrap_ddp, world
from rfd_torchrl.training.optim import OptimConfig, make_optimizer

__all__ = ["StepTrainer", "StepClock", "BatchSourceHook", "LossSumStepper", "make_trainer", "train_with_trainer"]

class StepClock:
    """The :class:`StepTrainer`'s collector: one empty tick per optimisation step, until the trainer's budget.

    ``Trainer.train`` iterates a collector; for offline training this one yields an empty
    ``TensorDict`` of batch size ``[1]`` (one "frame") while
    ``trainer.collected_frames < trainer.total_frames`` (and ``< trainer.stop_after``,
    when the trainer has one) and no stop is requested, so
    the trainer's frame counter is the optimisation-step counter, also after a resume.
    The batch itself is drawn by :class:`BatchSourceHook`. Stateless (its state dict is
    empty; the step counter is the trainer's).

    Example:
        >>> clock = StepClock()
        >>> clock.bind(type("T", (), {"collected_frames": 0, "total_frames": 2, "_stop_training": False})())
        >>> next(iter(clock)).batch_size
        torch.Size([1])
    """

    init_random_frames = 0

    def __init__(self) -> None:
        self._tick = TensorDict({}, batch_size=[1])
        self._trainer: Callable[[], Any] | None = None

    def bind(self, trainer) -> None:
        """Attaches the trainer whose ``collected_frames`` / ``total_frames`` bound the iteration."""
        self._trainer = weakref.ref(trainer) if isinstance(trainer, Trainer) else (lambda: trainer)

    def __iter__(self) -> Iterator[TensorDictBase]:
        if self._trainer is None:
            raise RuntimeError("StepClock is not bound to a trainer; call clock.bind(trainer) first")
        trainer = self._trainer()
        end = trainer.total_frames
        if getattr(trainer, "stop_after", None) is not None:
            end = min(end, trainer.stop_after)
        while trainer.collected_frames < end and not trainer._stop_training:
            yield self._tick

    def update_policy_weights_(self, *args, **kwargs) -> None:
        """No-op: there is no remote policy copy to refresh."""

    def shutdown(self) -> None:
        """No-op: nothing to release."""

    def state_dict(self) -> dict[str, Any]:
        """Empty: the step counter is the trainer's ``trainer_state``."""
        return {}

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        """Nothing to restore."""


class LossSumStepper(OptimizationStepper):
    """One update: the sum of the ``loss_*`` entries, backward, gradient-norm clipping, ``optimizer.step()``.

    The plain loop's update (``tests/loop.py``) on ``trainer.optimizer``,
    clipping to ``trainer.clip_norm`` (``None``: no clipping). Returns the loss module's
    output, detached, without extra entries and without a host sync (unlike
    :class:`~torchrl.trainers.DefaultOptimizationStepper`, which adds ``grad_norm``).

    Example:
        >>> from types import SimpleNamespace
        >>> lin = torch.nn.Linear(2, 1)
        >>> t = SimpleNamespace(optimizer=torch.optim.SGD(lin.parameters(), lr=0.1), clip_norm=1.0,
        ...                     compute_loss=lambda td: TensorDict({"loss_a": lin(td["x"]).pow(2).mean()}, []))
        >>> out = LossSumStepper().step(t, TensorDict({"x": torch.ones(4, 2)}, [4]))
        >>> list(out.keys()), out["loss_a"].requires_grad
        (['loss_a'], False)
    """

    def step(self, trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        """Computes the losses of ``sub_batch``, updates the parameters and returns the detached losses."""
        opt = trainer.optimizer
        if opt is None:
            raise RuntimeError("LossSumStepper needs trainer.optimizer, got None")
        out = trainer.compute_loss(sub_batch)
        terms = [v for k, v in out.items() if k.startswith("loss")]
        if not terms:
            raise RuntimeError(f"the loss module returned no 'loss*' entry to minimise, got keys {list(out.keys())}")
        loss = sum(terms)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if trainer.clip_norm is not None:
            torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], trainer.clip_norm)
        opt.step()
        return out.detach()


class _HistoryHook(TrainerHookBase):
    """Appends the plain loop's history row every ``log_every`` steps and at the last; sends it to the logger and bar.

    Row: ``{"step", "lr", <each scalar entry of the loss output>}``; the logger receives
    ``f"{desc}/{key}"`` for every key but ``step``, at ``step``. Checkpointed: the rows so far.
    Data-parallel: the entries are the mean over the ranks' shards.
    """

    def __init__(self, scheduler, *, log_every: int, desc: str, logger=None, progress=None) -> None:
        self.scheduler, self.log_every, self.desc, self.logger = scheduler, log_every, desc, logger
        self.progress = progress
        self.rows: list[dict[str, float]] = []
        self._trainer: Callable[[], Any] | None = None

    def __call__(self, optim_steps: int, losses: TensorDictBase | None) -> None:
        total = self._trainer().total_frames
        if losses is None or not (optim_steps % self.log_every == 0 or optim_steps == total):
            return None
        row = {"step": optim_steps, "lr": self.scheduler.get_last_lr()[0]}
        scalars = {k: v for k, v in losses.items() if v.numel() == 1}
        if scalars and world().distributed:  # every rank logs at the same steps: the mean over the shards
            scalars = dict(zip(scalars, all_reduce_mean(torch.stack([v.float().reshape(()) for v in scalars.values()]))))
        row.update({k: float(v) for k, v in scalars.items()})
        self.rows.append(row)
        if self.progress is not None and self.progress.bar is not None:
            self.progress.bar.set_postfix({k: f"{v:.4f}" for k, v in row.items() if k.startswith("loss")})
        if self.logger is not None:
            for k, v in row.items():
                if k != "step":
                    self.logger.log_scalar(f"{self.desc}/{k}", v, step=optim_steps)
        return None

    def state_dict(self) -> dict[str, Any]:
        return {"rows": [dict(r) for r in self.rows]}

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        self.rows = [dict(r) for r in state_dict["rows"]]

    def register(self, trainer: Trainer, name: str = "history") -> None:
        self._trainer = weakref.ref(trainer)
        trainer.register_op("post_optim_complete_log", self)
        trainer.register_module(name, self)


class _EvalCallbackHook(TrainerHookBase):
    """``callback(step)`` after every ``every``-th update and the last, with the loss module in eval mode.

    Registered at ``post_optim`` after the scheduler hook (the plain loop's order). A callback
    that has ``state_dict``/``load_state_dict`` is checkpointed with the trainer.
    """

    def __init__(self, callback: Callable[[int], None], every: int) -> None:
        self.callback, self.every = callback, every
        self._trainer: Callable[[], Any] | None = None

    def __call__(self) -> None:
        trainer = self._trainer()
        step = trainer._optim_count
        if step % self.every == 0 or step == trainer.total_frames:
            trainer.loss_module.eval()
            self.callback(step)
            trainer.loss_module.train()

    def state_dict(self) -> dict[str, Any]:
        sd = getattr(self.callback, "state_dict", None)
        return {"callback": sd()} if callable(sd) and callable(getattr(self.callback, "load_state_dict", None)) else {}

    def load_state_dict(self, state_dict: Mapping[str, Any]) -> None:
        if "callback" in state_dict:
            self.callback.load_state_dict(state_dict["callback"])

    def register(self, trainer: Trainer, name: str = "callback") -> None:
        self._trainer = weakref.ref(trainer)
        trainer.register_op("post_optim", self)
        trainer.register_module(name, self)


class _ProgressHook:
    """Our tqdm bar (``desc``, ``mininterval=1``), opened at ``setup`` from the resumed step."""

    def __init__(self, desc: str, enabled: bool) -> None:
        self.desc, self.enabled, self.bar = desc, enabled, None
        self._trainer: Callable[[], Any] | None = None

    def open(self) -> None:
        t = self._trainer()
        self.bar = tqdm(total=t.total_frames, initial=t.collected_frames, desc=self.desc, disable=not self.enabled,
                        mininterval=1.0)

    def update(self) -> None:
        self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def register(self, trainer: Trainer) -> None:
        self._trainer = weakref.ref(trainer)
        trainer.register_op("setup", self.open)
        trainer.register_op("post_steps", self.update)
        trainer.register_op("shutdown", self.close)


class StepTrainer(Trainer):
    """A :class:`torchrl.trainers.Trainer` of ``total_frames`` optimisation steps from a batch source, resumable.

    Built by :func:`make_trainer` (use that). Adds to TorchRL's Trainer: :meth:`train`
    resumes from the newest checkpoint of ``checkpoint_dir`` (when there is one and
    ``resume``), puts the loss module in training mode, runs TorchRL's loop and returns
    the history rows (then eval mode);
    ``stop_after`` requests a clean stop (TorchRL's :meth:`request_stop`, which writes a
    checkpoint) once that many steps are done; :attr:`step` is the number of updates done.

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> from rfd_torchrl.objectives import FlowMatchingLoss
        >>> loss = FlowMatchingLoss(MixerFlowPolicy(obs_dim=1, action_dim=2, horizon=4, width=16, depth=1))
        >>> td = TensorDict({"observation": torch.zeros(8, 1), ("vla_action", "chunk"): torch.ones(8, 4, 2)}, [8])
        >>> trainer = make_trainer(loss, lambda step: td, steps=4, log_every=2, progress=False, stop_after=2)
        >>> [h["step"] for h in trainer.train()], trainer.step, isinstance(trainer, Trainer)
        ([2], 2, True)
    """

    def __init__(self, *, checkpoint_dir: Path | None = None, resume: bool = True, stop_after: int | None = None,
                 run_metadata: Mapping[str, Any] | None = None, **kwargs) -> None:
        self.checkpoint_dir = checkpoint_dir
        self.resume = resume
        self.stop_after = stop_after
        self.run_metadata = dict(run_metadata or {})
        self.world = world()
        super().__init__(**kwargs)
        #: Data-parallel: the DDP-wrapped loss module the updates go through (``None``: one process).
        self.ddp = wrap_ddp(self.loss_module) if self.world.distributed else None
        self.collector.bind(self)
        if stop_after is not None:
            self.register_op("post_steps", self._maybe_stop)

    def compute_loss(self, sub_batch: TensorDictBase, method: str | None = None):
        """The loss module's output; data-parallel, through DDP (the gradients are averaged over the ranks)."""
        if self.ddp is None or method is not None:
            return super().compute_loss(sub_batch, method)
        with masked_mean_reduction(all_reduce_mean):  # the global batch's valid counts: the single-process loss
            return self.ddp(sub_batch)

    def _save_trainer(self) -> None:
        if self.world.main:  # one writer; every rank resumes from its checkpoints
            super()._save_trainer()

    @property
    def step(self) -> int:
        """Optimisation steps done so far (restored on resume)."""
        return self._optim_count

    @property
    def history(self) -> list[dict[str, float]]:
        """The history rows so far (a copy)."""
        return [dict(r) for r in self._modules["history"].rows]

    def _maybe_stop(self) -> None:
        if self.collected_frames >= self.stop_after and not self._stop_training:
            self.request_stop(f"stop_after={self.stop_after}")

    def latest_checkpoint(self) -> Path | None:
        """The newest checkpoint of ``checkpoint_dir`` (``None``: none, or no directory)."""
        if self.checkpoint_rotation is None:
            return None
        return self.checkpoint_rotation.latest()

    def load_latest(self) -> int:
        """Restores the newest checkpoint of ``checkpoint_dir``, if any; returns the step it resumes at (0: none).

        Refuses (``ValueError``) a checkpoint of another run: other ``steps``, optimiser
        settings or ``desc`` (they fix the schedule and the logger's names).
        """
        latest = self.latest_checkpoint()
        if latest is None:
            return 0
        saved = Checkpoint.manifest(latest).get("metadata", {})
        mine = json.loads(json.dumps(self.run_metadata))
        diff = {k: (saved.get(k), v) for k, v in mine.items() if saved.get(k) != v}
        if diff:
            raise ValueError(f"checkpoint {str(latest)!r} belongs to another run; (saved, requested) values differ: "
                             f"{diff}")
        self.load_from_file(latest)
        return self.step

    def train(self) -> list[dict[str, float]]:
        """Resumes (if any checkpoint), runs TorchRL's training loop to ``total_frames`` steps, returns the history."""
        if self.resume:
            self.load_latest()
        if self.checkpoint_dir is not None and self.world.main:
            remove_stale_staging(self.checkpoint_dir)
        self._stop_training, self._stop_reason = False, None  # a new call runs again (e.g. after a stop signal)
        self.loss_module.train()
        super().train()
        self.loss_module.eval()
        return self.history


def make_trainer(
    loss_module,
    batches,
    *,
    steps: int,
    config: OptimConfig = OptimConfig(),
    desc: str = "train",
    log_every: int = 50,
    logger=None,
    progress: bool = True,
    callback: Callable[[int], None] | None = None,
    callback_every: int = 0,
    checkpoint_dir: str | os.PathLike | None = None,
    checkpoint_every: int = 500,
    keep_last: int = 2,
    resume: bool = True,
    generators: Iterable[torch.Generator] = (),
    batch_size: int | None = None,
    stop_after: int | None = None,
) -> StepTrainer:
    """A TorchRL trainer that minimises the sum of the ``loss_*`` entries of ``loss_module`` for ``steps`` steps.

    ``config`` (:class:`~rfd_torchrl.training.optim.OptimConfig`): AdamW, warm-up + cosine
    ``LambdaLR`` over ``steps``, clipping to ``config.grad_clip``. Every ``log_every``
    steps (and at the last) a history row ``{"step", "lr", <scalar loss entries>}`` is kept
    and sent to ``logger`` as ``f"{desc}/{key}"``; ``callback(step)`` runs every
    ``callback_every`` updates in eval mode; :meth:`StepTrainer.train` returns the rows. ``batches``: a
    ``batches(step)`` callable, a TorchRL replay buffer or a sampler with ``.sample()``
    (``batch_size``: for those two; see :class:`BatchSourceHook`).

    Checkpoints (``checkpoint_dir`` given): every ``checkpoint_every`` steps and at the
    end (or at ``stop_after``), the ``keep_last`` newest kept, each holding the loss
    module's weights and buffers, the optimizer, the scheduler, the trainer's counters,
    the history, the global RNGs (torch, numpy, python) and the states of the
    ``generators`` (plus the batch source's own, see :class:`BatchSourceHook`, and the loss
    module's ``generator`` when it has one: a :class:`~rfd_torchrl.objectives.common.FlowLoss`
    drawing its noise from a ``torch.Generator``). With
    ``resume`` (default) :meth:`StepTrainer.train` first restores the newest one, so a
    killed run restarted with the same arguments ends with bit-identical weights; with
    ``resume=False`` a directory holding checkpoints is refused. All randomness of a step
    must come from the global torch RNG or from those generators.

    Data-parallel (a ``torch.distributed`` group of several ranks, e.g. under ``torchrun``
    after :func:`~rfd_torchrl.utils.distributed.init_distributed`): every rank draws the
    global batch and its flow noise, trains on its shard through DDP, logs the mean over
    the ranks; rank 0 alone logs, shows progress and writes checkpoints, and every rank
    resumes from them (:mod:`rfd_torchrl.utils.distributed`). Seed every rank alike.

    Example:
        >>> import tempfile
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> from rfd_torchrl.objectives import FlowMatchingLoss
        >>> loss = FlowMatchingLoss(MixerFlowPolicy(obs_dim=1, action_dim=2, horizon=4, width=16, depth=1))
        >>> td = TensorDict({"observation": torch.zeros(8, 1), ("vla_action", "chunk"): torch.ones(8, 4, 2)}, [8])
        >>> with tempfile.TemporaryDirectory() as d:
        ...     t = make_trainer(loss, lambda step: td, steps=6, log_every=3, progress=False, checkpoint_dir=d,
        ...                      checkpoint_every=2)
        ...     [h["step"] for h in t.train()], sorted(p.name for p in Path(d).iterdir())
        ([3, 6], ['checkpoint-000000000004', 'checkpoint-000000000006'])
    """
    steps = check_int("steps", steps, 1)
    log_every = check_int("log_every", log_every, 1)
    callback_every = check_int("callback_every", callback_every, 0)
    if not isinstance(config, OptimConfig):
        raise TypeError(f"config must be an OptimConfig, got {type(config).__name__}: {config!r}")
    if not isinstance(loss_module, torch.nn.Module):
        raise TypeError(f"loss_module must be a torch.nn.Module (a TorchRL LossModule), got "
                        f"{type(loss_module).__name__}: {loss_module!r}")
    if callback is not None and not callable(callback):
        raise TypeError(f"callback must be callable, got {type(callback).__name__}: {callback!r}")
    if stop_after is not None:
        stop_after = check_int("stop_after", stop_after, 1)
        if stop_after > steps:
            raise ValueError(f"stop_after must not exceed steps={steps}, got {stop_after!r}")
    where = world()
    transform = None
    if where.distributed:  # the global batch and its flow noise on every rank, then this rank's rows
        transform = lambda batch: shard(presample_flow_randomness(loss_module, batch), where)  # noqa: E731
        logger, progress = (logger, progress) if where.main else (None, False)
    own = getattr(loss_module, "generator", None)  # a loss drawing its noise from its own generator
    generators = [*generators, *([own] if isinstance(own, torch.Generator) else [])]
    source = BatchSourceHook(batches, generators=generators, batch_size=batch_size, transform=transform)

    checkpoint = rotation = None
    if checkpoint_dir is not None:
        checkpoint_dir = Path(checkpoint_dir)
        if checkpoint_dir.exists() and not checkpoint_dir.is_dir():
            raise NotADirectoryError(f"checkpoint_dir must be a directory, got the file {str(checkpoint_dir)!r}")
        checkpoint_every = check_int("checkpoint_every", checkpoint_every, 1)
        keep_last = check_int("keep_last", keep_last, 1)
        checkpoint = DurableCheckpoint()
        rotation = CheckpointRotation(checkpoint_dir, keep_last=keep_last, prefix=CHECKPOINT_PREFIX)
        if not resume and rotation.latest() is not None:
            raise FileExistsError(f"checkpoint_dir {str(checkpoint_dir)!r} already holds checkpoints "
                                  f"(newest {rotation.latest().name!r}) and resume=False")
    run_metadata = {"total_steps": steps, "optim": asdict(config), "desc": desc}

    loss_module.train()
    opt, sched = make_optimizer(loss_module.parameters(), config, steps)
    trainer = StepTrainer(
        checkpoint_dir=checkpoint_dir,
        resume=resume,
        stop_after=stop_after,
        run_metadata=run_metadata,
        collector=StepClock(),
        total_frames=steps,
        frame_skip=1,
        optim_steps_per_batch=1,
        loss_module=loss_module,
        optimizer=opt,
        optimization_stepper=LossSumStepper(),
        logger=logger,
        clip_grad_norm=True,
        clip_norm=float(config.grad_clip) if config.grad_clip and config.grad_clip > 0 else None,
        progress_bar=False,  # ours (_ProgressHook): TorchRL's redraws its description every step
        # TorchRL saves when (step - last save) > interval: every checkpoint_every steps
        save_trainer_interval=(checkpoint_every - 1) if checkpoint is not None else steps,
        checkpoint=checkpoint,
        checkpoint_rotation=rotation,
        checkpoint_metadata=(lambda t: run_metadata) if rotation is not None else None,
        auto_log_optim_steps=False,
    )
    progress_hook = _ProgressHook(desc, progress)
    progress_hook.register(trainer)
    source.register(trainer)
    LRSchedulerHook(sched, interval="optim").register(trainer)
    if callback is not None and callback_every > 0:
        _EvalCallbackHook(callback, callback_every).register(trainer)
    _HistoryHook(sched, log_every=log_every, desc=desc, logger=logger, progress=progress_hook).register(trainer)
    return trainer


def train_with_trainer(loss_module, batches, **kwargs) -> list[dict[str, float]]:
    """Trains ``loss_module`` on TorchRL's Trainer for ``steps`` steps and returns the history rows.

    ``make_trainer(loss_module, batches, **kwargs).train()``: ``kwargs`` are
    :func:`make_trainer`'s (``steps``, ``config``, ``desc``, ``log_every``,
    ``logger``, ``progress``, ``callback``, ``callback_every``, and the checkpoint and
    source options ``checkpoint_dir``, ``checkpoint_every``, ``keep_last``, ``resume``,
    ``generators``, ``batch_size``, ``stop_after``).

    Example:
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> from rfd_torchrl.objectives import FlowMatchingLoss
        >>> loss = FlowMatchingLoss(MixerFlowPolicy(obs_dim=1, action_dim=2, horizon=4, width=16, depth=1))
        >>> td = TensorDict({"observation": torch.zeros(8, 1), ("vla_action", "chunk"): torch.ones(8, 4, 2)}, [8])
        >>> hist = train_with_trainer(loss, lambda step: td, steps=6, log_every=4, progress=False)
        >>> [h["step"] for h in hist], sorted(hist[-1])
        ([4, 6], ['loss_flow', 'lr', 'step'])
    """
    return make_trainer(loss_module, batches, **kwargs).train()
