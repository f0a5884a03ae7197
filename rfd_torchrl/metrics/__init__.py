"""Metrics: support precision / recall (paper Sec. 5.1), success statistics."""
from .support import (
    SUPPORT_METRICS,
    executed_segments,
    knn_radii,
    mean_confidence_interval,
    segment_distance,
    summarize_support,
    support_coverage,
    support_precision_recall,
)

__all__ = [
    "SUPPORT_METRICS",
    "executed_segments",
    "knn_radii",
    "mean_confidence_interval",
    "segment_distance",
    "summarize_support",
    "support_coverage",
    "support_precision_recall",
]
