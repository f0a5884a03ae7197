"""Evaluation: closed-loop runs through the delay transform, distribution alignment, latency, statistics.

* :mod:`.closed_loop`: :class:`DelayedRollout` (the one TorchRL ``Collector`` path) and
  :func:`evaluate` (success per episode, shared seeds across methods);
* :mod:`.alignment`: handoff states and support precision / recall against the VLA at ``o+``;
* :mod:`.latency`: warm-up, mean and p99 of a call that ends with a host read;
* :mod:`.stats`: every interval and paired test (Wilson, mean CIs, McNemar, Newcombe,
  Bonett-Price, paired bootstrap);
* :mod:`.pooled`: comparisons pooled over a delay grid (episode-clustered bootstrap, sign-flip
  and Mantel-Haenszel tests, retention) and the episodes a comparison needs.
"""
from rfd_torchrl.eval.alignment import (
    HANDOFF_KEYS,
    VLAPlanActor,
    demonstration_states,
    rollout_states,
    summarize_support,
    support_alignment,
)
from rfd_torchrl.eval.closed_loop import DelayedRollout, EvalResult, evaluate
from rfd_torchrl.eval.latency import LatencyStats, host_read, measure_latency
from rfd_torchrl.eval.pooled import (
    PooledComparison,
    episode_differences,
    mcnemar_sample_size,
    pooled_contrast,
    pooled_difference,
    pooled_retention,
    sign_flip_power,
)
from rfd_torchrl.eval.stats import (
    Interval,
    McNemarResult,
    SuccessComparison,
    bonett_price_ratio_interval,
    compare_success,
    independent_difference,
    mcnemar_exact,
    mean_confidence_interval,
    mean_interval,
    mean_sem,
    newcombe_paired_interval,
    normal_quantile,
    paired_bootstrap,
    paired_mean_difference,
    success_contrast,
    wilson_interval,
)

__all__ = [
    "DelayedRollout",
    "EvalResult",
    "evaluate",
    "HANDOFF_KEYS",
    "VLAPlanActor",
    "demonstration_states",
    "rollout_states",
    "summarize_support",
    "support_alignment",
    "LatencyStats",
    "host_read",
    "measure_latency",
    "PooledComparison",
    "episode_differences",
    "mcnemar_sample_size",
    "pooled_contrast",
    "pooled_difference",
    "pooled_retention",
    "sign_flip_power",
    "Interval",
    "McNemarResult",
    "SuccessComparison",
    "bonett_price_ratio_interval",
    "compare_success",
    "independent_difference",
    "mcnemar_exact",
    "mean_confidence_interval",
    "mean_interval",
    "mean_sem",
    "newcombe_paired_interval",
    "normal_quantile",
    "paired_bootstrap",
    "paired_mean_difference",
    "success_contrast",
    "wilson_interval",
]
