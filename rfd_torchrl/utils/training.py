"""A minimal training loop for any TorchRL ``LossModule``: AdamW, warm-up + cosine, clipping.

The paper's optimiser settings (resolver, Sec. 4.2 / method.md): AdamW with betas
``(0.9, 0.95)``, weight decay ``1e-4``, gradient clipping at 5, cosine schedule with
linear warm-up. The same loop trains the base policy and every student.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from tensordict import TensorDictBase
from torchrl.objectives import LossModule
from tqdm.auto import tqdm

__all__ = ["OptimConfig", "make_optimizer", "train"]


@dataclass(frozen=True)
class OptimConfig:
    """Optimiser and schedule settings (defaults: the paper's AdamW recipe).

    Example:
        >>> OptimConfig(lr=1e-3).betas
        (0.9, 0.95)
    """

    lr: float = 3e-4
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 1e-4
    grad_clip: float = 5.0
    warmup_steps: int = 100
    final_lr_fraction: float = 0.1

    def __post_init__(self):
        if self.lr <= 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps}")
        if not 0.0 <= self.final_lr_fraction <= 1.0:
            raise ValueError(f"final_lr_fraction must lie in [0, 1], got {self.final_lr_fraction}")


def make_optimizer(params, config: OptimConfig, total_steps: int):
    """AdamW plus a linear warm-up / cosine-decay ``LambdaLR`` over ``total_steps``.

    Example:
        >>> opt, sched = make_optimizer(torch.nn.Linear(2, 2).parameters(), OptimConfig(warmup_steps=2), 10)
        >>> [round(g["lr"], 6) for g in opt.param_groups]
        [0.0001]
    """
    params = [p for p in params if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=config.lr, betas=tuple(config.betas), weight_decay=config.weight_decay)
    warm = max(int(config.warmup_steps), 0)

    def factor(step: int) -> float:
        if step < warm:
            return (step + 1) / (warm + 1)
        progress = min((step - warm) / max(total_steps - warm, 1), 1.0)
        floor = config.final_lr_fraction
        return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress))

    return opt, torch.optim.lr_scheduler.LambdaLR(opt, factor)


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
