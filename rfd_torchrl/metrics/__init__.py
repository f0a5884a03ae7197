"""Metrics: support precision / recall per state (paper Sec. 5.1).

Intervals and tests over states or episodes live in :mod:`rfd_torchrl.eval.stats`; this
package imports nothing from :mod:`rfd_torchrl.eval`.
"""
from rfd_torchrl.metrics.support import (
    SUPPORT_METRICS,
    executed_segments,
    knn_radii,
    segment_distance,
    support_coverage,
    support_precision_recall,
)

__all__ = [
    "SUPPORT_METRICS",
    "executed_segments",
    "knn_radii",
    "segment_distance",
    "support_coverage",
    "support_precision_recall",
]
