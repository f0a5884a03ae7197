"""Evaluation: closed-loop runs through the delay transform, confidence intervals."""
from .closed_loop import EvalResult, evaluate
from .stats import mean_sem, wilson_interval

__all__ = ["EvalResult", "evaluate", "wilson_interval", "mean_sem"]
