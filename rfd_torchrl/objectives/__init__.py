"""TorchRL ``LossModule``s: flow matching (and, later, TT-RTC, TSS, RFD, resolver)."""
from .flow_matching import FlowMatchingLoss, masked_mean

__all__ = ["FlowMatchingLoss", "masked_mean"]
