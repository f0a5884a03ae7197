"""TorchRL ``LossModule``s: flow matching, TT-RTC, teacher-sample supervision, RFD, the resolver."""
from .common import KeyedLoss
from .flow_matching import FlowMatchingLoss, masked_mean
from .resolver import ResolverLoss, resolver_nll, segment_moments
from .rfd import RFDLoss, check_compatible, freeze
from .tss import TeacherSampleLoss
from .ttrtc import TTRTCLoss

__all__ = [
    "KeyedLoss",
    "FlowMatchingLoss",
    "masked_mean",
    "TTRTCLoss",
    "TeacherSampleLoss",
    "RFDLoss",
    "check_compatible",
    "freeze",
    "ResolverLoss",
    "resolver_nll",
    "segment_moments",
]
