"""TensorDict modules: samplers, proposers (sync, naive, RTC, TT-RTC, PAINT, RFD), the resolver, the PR actor."""
from .propose_resolve import ProposeResolveActor, select_proposals
from .proposers import (
    Conditioning,
    NaiveAsyncProposer,
    PAINTProposer,
    Proposer,
    ProposerKeys,
    RFDProposer,
    SynchronousProposer,
    TakeProposal,
    TTRTCProposer,
    paint_sample,
)
from .resolver import GaussianHead, Resolver, gaussian_log_density, standardized_distance
from .rtc import RTCConfig, RTCProposer, rtc_guidance_weight, rtc_prefix_weights, rtc_sample
from .sampler import ChunkSampler, sample_chunks

__all__ = [
    "ChunkSampler",
    "sample_chunks",
    "Proposer",
    "ProposerKeys",
    "Conditioning",
    "SynchronousProposer",
    "NaiveAsyncProposer",
    "TTRTCProposer",
    "RFDProposer",
    "PAINTProposer",
    "paint_sample",
    "TakeProposal",
    "RTCConfig",
    "RTCProposer",
    "rtc_prefix_weights",
    "rtc_guidance_weight",
    "rtc_sample",
    "GaussianHead",
    "Resolver",
    "gaussian_log_density",
    "standardized_distance",
    "ProposeResolveActor",
    "select_proposals",
]
