"""The plain training loop: the reference :func:`~rfd_torchrl.training.trainer.make_trainer` is tested against.

Also the "your own loop" form of ``docs/rfd_loss.md``: any loop over a batch source
that sums a loss module's ``loss_*`` entries works. The library's stages train with
TorchRL's trainer (:func:`~rfd_torchrl.training.trainer.train_with_trainer`), which
reproduces this loop bit for bit on CPU and adds checkpoints.
"""
from __future__ import annotations

from typing import Callable

import torch
from tensordict import TensorDictBase
from torchrl.objectives import LossModule
from tqdm.auto import tqdm

from rfd_torchrl.training import OptimConfig, make_optimizer

__all__ = ["train"]


def train(
    loss_module: LossModule,
    batches: Callable[[int], TensorDictBase],
    *,
    steps: int,
    config: OptimConfig = OptimConfig(),
    desc: str = "train",
    log_every: int = 50,
    logger=None,
    progress: bool = True,
    callback: Callable[[int], None] | None = None,
    callback_every: int = 0,
) -> list[dict[str, float]]:
    """Minimises the sum of the ``loss_*`` entries of ``loss_module`` for ``steps`` steps.

    ``batches(step)`` returns the training tensordict of that step. Returns the logged
    history (every ``log_every`` steps: step, each loss entry, learning rate); a TorchRL
    logger, when given, receives the same scalars. Host syncs happen only at log steps.
    ``callback(step)`` runs after every ``callback_every`` updates (validation, checkpoint
    selection) with the module in training mode restored afterwards.

    Example:
        >>> from tensordict import TensorDict
        >>> from rfd_torchrl.models import MixerFlowPolicy
        >>> from rfd_torchrl.objectives import FlowMatchingLoss
        >>> loss = FlowMatchingLoss(MixerFlowPolicy(obs_dim=1, action_dim=2, horizon=4, width=16, depth=1))
        >>> td = TensorDict({"observation": torch.zeros(8, 1), ("vla_action", "chunk"): torch.ones(8, 4, 2)}, [8])
        >>> hist = train(loss, lambda step: td, steps=20, log_every=10, progress=False)
        >>> [h["step"] for h in hist]
        [10, 20]
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    loss_module.train()
    opt, sched = make_optimizer(loss_module.parameters(), config, steps)
    params = [p for g in opt.param_groups for p in g["params"]]
    history: list[dict[str, float]] = []
    bar = tqdm(range(steps), desc=desc, disable=not progress, mininterval=1.0)
    for step in bar:
        out = loss_module(batches(step))
        loss = sum(v for k, v in out.items() if k.startswith("loss"))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if config.grad_clip and config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
        opt.step()
        sched.step()
        if callback is not None and callback_every > 0 and ((step + 1) % callback_every == 0 or step + 1 == steps):
            loss_module.eval()
            callback(step + 1)
            loss_module.train()
        if (step + 1) % log_every == 0 or step + 1 == steps:
            row = {"step": step + 1, "lr": sched.get_last_lr()[0]}
            row.update({k: float(v.detach()) for k, v in out.items() if v.numel() == 1})
            history.append(row)
            bar.set_postfix({k: f"{v:.4f}" for k, v in row.items() if k.startswith("loss")})
            if logger is not None:
                for k, v in row.items():
                    if k != "step":
                        logger.log_scalar(f"{desc}/{k}", v, step=step + 1)
    loss_module.eval()
    return history
