"""The optimiser of every training run: AdamW, linear warm-up, cosine decay, gradient clipping.

:class:`OptimConfig` holds the knobs and their one set of defaults (the embedded
backbone's; ``python benchmarks/bench_optim.py`` compares them with the paper's SmolVLA
recipes, :meth:`OptimConfig.paper_vla` and :meth:`OptimConfig.paper_resolver`, from the
paper's appendix tables of optimisation settings); :func:`make_optimizer` builds the
optimiser and schedule the trainer (:func:`~rfd_torchrl.training.trainer.make_trainer`)
steps. :class:`~rfd_torchrl.training.fit.TrainSettings` takes its optimiser defaults from
:class:`OptimConfig`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

__all__ = ["OptimConfig", "make_optimizer", "PAPER_VLA_FINAL_LR"]

#: The paper's terminal learning rate of the base VLA, TT-RTC and RFD (absolute).
PAPER_VLA_FINAL_LR = 2.5e-6


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with betas ``betas``, linear warm-up over ``warmup_steps``, cosine decay to ``final_lr_fraction * lr``.

    The learning rate of update ``k`` (0-based) of ``T`` is ``lr * (k + 1) / (W + 1)``
    during the warm-up ``k < W``, then ``lr * (f + (1 - f) (1 + cos(pi p)) / 2)`` with
    ``p = (k - W) / (T - W)`` and ``f = final_lr_fraction`` (:func:`make_optimizer`).
    Gradients are clipped to norm ``grad_clip`` (0 disables). ``fused=True`` uses
    PyTorch's fused AdamW kernel (the same update up to float rounding; faster on CPU:
    ``python benchmarks/bench_fused.py``).

    The defaults (peak 1e-3, weight decay 1e-4, clip 5, 100 warm-up steps, terminal lr
    10% of the peak) are the embedded backbone's, not the paper's, and are stated here
    once: :class:`~rfd_torchrl.training.fit.TrainSettings` takes them from this class.
    ``python benchmarks/bench_optim.py`` compares them with the paper's recipes
    (:meth:`paper_vla`, :meth:`paper_resolver`) on the main job's base policy.

    Example:
        >>> OptimConfig().lr, OptimConfig().betas
        (0.001, (0.9, 0.95))
        >>> cfg = OptimConfig.paper_vla(lr=1e-4)
        >>> cfg.weight_decay, cfg.grad_clip, cfg.warmup_steps, round(cfg.lr * cfg.final_lr_fraction, 10)
        (1e-10, 10.0, 1000, 2.5e-06)
        >>> OptimConfig(lr=0)
        Traceback (most recent call last):
        ...
        ValueError: lr must be > 0, got 0
    """

    lr: float = 1e-3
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
        """The paper's base VLA / TT-RTC / RFD recipe (its appendix tables of optimisation settings).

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
    """AdamW plus a linear warm-up / cosine-decay ``LambdaLR`` over ``total_steps`` (:class:`OptimConfig`'s schedule).

    Only parameters with ``requires_grad`` are optimised.

    Example:
        >>> opt, sched = make_optimizer(torch.nn.Linear(2, 2).parameters(), OptimConfig(lr=3e-4, warmup_steps=2), 10)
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
