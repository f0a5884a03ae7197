"""A minimal training loop for any TorchRL ``LossModule``: AdamW, warm-up + cosine, clipping.

The library's stages train with TorchRL's trainer (:func:`rfd_torchrl.training.trainer.make_trainer`),
which reproduces this loop bit for bit and adds checkpoints; :func:`train` stays as the
reference it is tested against and for users' own loops. Its settings are
an :class:`OptimConfig`: the defaults suit the embedded backbone (measured, see
:class:`OptimConfig`); :meth:`OptimConfig.paper_vla` and :meth:`OptimConfig.paper_resolver`
are the paper's SmolVLA recipes (method.md, "Optimisation settings").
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

#: The paper's terminal learning rate of the base VLA, TT-RTC and RFD (absolute).
PAPER_VLA_FINAL_LR = 2.5e-6


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with betas ``betas``, linear warm-up over ``warmup_steps``, cosine decay to ``final_lr_fraction * lr``.

    Gradients are clipped to norm ``grad_clip`` (0 disables). ``fused=True`` uses PyTorch's
    fused AdamW kernel (same update up to float rounding): on CPU, where AdamW's default is
    the per-parameter loop, ``python benchmarks/bench_fused.py`` measured the optimiser step
    of the main job's backbone at 6-14 ms (loop) against 1 ms (fused), and the whole
    training step about 1.2x faster. The main job's students and resolver use it; its base
    policy keeps the loop, so that the VLA the env's parameters were fixed with stays
    bit for bit the same (docs/embedded_env.md). The defaults are the
    embedded backbone's, not the paper's: weight decay 1e-4, clip 5, terminal lr 10% of
    the peak (the paper's SmolVLA settings are the presets :meth:`paper_vla` for the
    base VLA, TT-RTC and RFD, and :meth:`paper_resolver`). They are kept because they gave
    the lowest held-out loss on the main job's base policy: ``python benchmarks/bench_optim.py``
    (CPU, 1 thread) trains it (``fit_base_policy``: 256 demonstrations of the main job's
    demonstration stage, 3,000 steps, batch 256, width 64, same initial weights and
    batches) and reports the held-out flow-matching loss with fixed noise and times
    (4,096 examples of 64 held-out episodes; mean ± s.e. over 64 groups) and the
    synchronous closed-loop success on 200 episodes (seed 0, 95% Wilson interval):

    ==================  ==============================================  ===============  ====================
    run                 settings                                        held-out loss    sync success
    ==================  ==============================================  ===============  ====================
    defaults            wd 1e-4, clip 5, 200 warm-up, lr 1e-3 -> 1e-4   0.3754 ± 0.0054  0.290 [0.232, 0.356]
    paper, peak 1e-3    wd 1e-10, clip 10, 50 warm-up, 1e-3 -> 2.5e-5   0.3799 ± 0.0057  0.340 [0.278, 0.408]
    paper, peak 1e-4    wd 1e-10, clip 10, 50 warm-up, 1e-4 -> 2.5e-6   0.4549 ± 0.0037  0.310 [0.250, 0.377]
    ==================  ==============================================  ===============  ====================

    (The paper's warm-up, 1,000 of 60,000 updates, scaled to 50 of 3,000; the main job's
    peak 1e-3 and 200 warm-up steps for the defaults.) Paired with the defaults, the
    held-out loss is higher by 0.0045 ± 0.0015 with the paper's recipe at the same peak
    and by 0.080 ± 0.004 at its own peak 1e-4 (too small for 3,000 steps from scratch);
    the closed-loop success rates lie within each other's intervals.

    Example:
        >>> OptimConfig(lr=1e-3).betas
        (0.9, 0.95)
        >>> cfg = OptimConfig.paper_vla(lr=1e-4)
        >>> cfg.weight_decay, cfg.grad_clip, cfg.warmup_steps, round(cfg.lr * cfg.final_lr_fraction, 10)
        (1e-10, 10.0, 1000, 2.5e-06)
    """

    lr: float = 3e-4
    betas: tuple[float, float] = (0.9, 0.95)
    weight_decay: float = 1e-4
    grad_clip: float = 5.0
    warmup_steps: int = 100
    final_lr_fraction: float = 0.1
    fused: bool = False

    def __post_init__(self):
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr!r}")
        if self.warmup_steps < 0:
            raise ValueError(f"warmup_steps must be >= 0, got {self.warmup_steps!r}")
        if not 0.0 <= self.final_lr_fraction <= 1.0:
            raise ValueError(f"final_lr_fraction must lie in [0, 1], got {self.final_lr_fraction!r}")
        if self.weight_decay < 0 or self.grad_clip < 0:
            raise ValueError(
                f"weight_decay and grad_clip must be >= 0, got {self.weight_decay!r} and {self.grad_clip!r}"
            )

    @classmethod
    def paper_vla(
        cls, lr: float = 1e-4, *, warmup_steps: int = 1000, final_lr: float = PAPER_VLA_FINAL_LR
    ) -> "OptimConfig":
        """The paper's base VLA / TT-RTC / RFD recipe (appendix tables; method.md).

        AdamW (0.9, 0.95), weight decay 1e-10, clipping norm 10, cosine schedule with
        1,000 warm-up steps and an absolute terminal learning rate of 2.5e-6. Peaks:
        1e-4 (RoboMimic VLA, TT-RTC, RFD), 2.5e-5 (LIBERO TT-RTC, RFD).

        Example:
            >>> OptimConfig.paper_vla(lr=2.5e-5).final_lr_fraction
            0.1
        """
        if not final_lr <= lr:
            raise ValueError(f"the terminal lr must not exceed the peak, got final_lr={final_lr!r} > lr={lr!r}")
        return cls(lr=lr, betas=(0.9, 0.95), weight_decay=1e-10, grad_clip=10.0, warmup_steps=warmup_steps,
                   final_lr_fraction=final_lr / lr)

    @classmethod
    def paper_resolver(cls, lr: float = 1e-4, *, warmup_steps: int = 500) -> "OptimConfig":
        """The paper's resolver recipe: AdamW (0.9, 0.95), weight decay 1e-4, clip 5, 500 warm-up, terminal 5% of peak.

        Peaks: 1e-4 (LIBERO, batch 256), 3e-4 (RoboMimic, batch 16).

        Example:
            >>> cfg = OptimConfig.paper_resolver(lr=3e-4)
            >>> cfg.weight_decay, cfg.grad_clip, cfg.warmup_steps, cfg.final_lr_fraction
            (0.0001, 5.0, 500, 0.05)
        """
        return cls(lr=lr, betas=(0.9, 0.95), weight_decay=1e-4, grad_clip=5.0, warmup_steps=warmup_steps,
                   final_lr_fraction=0.05)


def make_optimizer(params, config: OptimConfig, total_steps: int):
    """AdamW plus a linear warm-up / cosine-decay ``LambdaLR`` over ``total_steps``.

    Example:
        >>> opt, sched = make_optimizer(torch.nn.Linear(2, 2).parameters(), OptimConfig(warmup_steps=2), 10)
        >>> [round(g["lr"], 6) for g in opt.param_groups]
        [0.0001]
        >>> opt, sched = make_optimizer(torch.nn.Linear(2, 2).parameters(), OptimConfig.paper_vla(warmup_steps=2), 10)
        >>> for _ in range(10):
        ...     opt.step(); sched.step()
        >>> round(sched.get_last_lr()[0], 12)  # the paper's terminal lr after total_steps
        2.5e-06
    """
    params = [p for p in params if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=config.lr, betas=tuple(config.betas), weight_decay=config.weight_decay,
                            fused=True if config.fused else None)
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
