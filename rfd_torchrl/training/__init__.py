"""Training: one optimiser config, the TorchRL trainer, and the ``fit_*`` functions of the stages.

* :class:`OptimConfig` (AdamW, warm-up, cosine decay) and :class:`TrainSettings` (steps,
  batch size, one :class:`OptimConfig`, sampling weights) for one training run;
* :func:`make_trainer` / :func:`train_with_trainer`: TorchRL's ``Trainer`` stepping any
  loss module on batches from any source;
* :func:`fit_base_policy`, :func:`fit_student`, :func:`fit_resolver`: the VLA, the
  TT-RTC / TSS / RFD students and the resolver from demonstrations and teacher banks.
"""
from rfd_torchrl.training.fit import (
    STUDENT_KINDS,
    TrainSettings,
    fit_base_policy,
    fit_resolver,
    fit_student,
    set_normalization,
)
from rfd_torchrl.training.loop import OptimConfig, make_optimizer, train
from rfd_torchrl.training.trainer import make_trainer, train_with_trainer

__all__ = [
    "OptimConfig",
    "TrainSettings",
    "make_optimizer",
    "train",
    "make_trainer",
    "train_with_trainer",
    "fit_base_policy",
    "fit_student",
    "fit_resolver",
    "set_normalization",
    "STUDENT_KINDS",
]
