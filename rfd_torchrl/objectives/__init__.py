"""TorchRL ``LossModule``s: flow matching, TT-RTC, teacher-sample supervision, RFD, the resolver."""
from rfd_torchrl.objectives.common import KeyedLoss
from rfd_torchrl.objectives.flow_matching import FlowMatchingLoss, masked_mean
from rfd_torchrl.objectives.resolver import ResolverLoss, resolver_nll, segment_moments
from rfd_torchrl.objectives.rfd import RFDLoss, check_compatible, freeze
from rfd_torchrl.objectives.tss import TeacherSampleLoss
from rfd_torchrl.objectives.ttrtc import TTRTCLoss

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
