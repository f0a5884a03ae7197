"""Proposers: one interface for the synchronous reference and every asynchronous method.

One file per method family (the pure samplers they wrap live in :mod:`rfd_torchrl.flow`):

==========================  ======================  =============================================
module                      proposers               what they sample
==========================  ======================  =============================================
:mod:`.base`                :class:`Proposer`       the shared pipeline (encode once, ``K`` noise)
:mod:`.reference`           sync, naive             the VLA at ``o+`` / at ``o-``, ignoring ``P``
:mod:`.prefix_clamp`        TT-RTC, RFD             a prefix-conditioned network, ``P`` clamped
:mod:`.rtc`                 RTC                     the VLA at ``o-``, guided towards ``Y``
:mod:`.paint`               PAINT                   the VLA at ``o-``, inverted and repainted
==========================  ======================  =============================================

A new method (for example bidirectional decoding) is a new file here: a subclass of
:class:`Proposer` that declares what it ``reads`` and implements ``_propose``.
"""
from rfd_torchrl.modules.proposers.base import Conditioning, Proposer, ProposerKeys
from rfd_torchrl.modules.proposers.paint import PAINTProposer
from rfd_torchrl.modules.proposers.prefix_clamp import RFDProposer, TTRTCProposer
from rfd_torchrl.modules.proposers.reference import NaiveAsyncProposer, SynchronousProposer
from rfd_torchrl.modules.proposers.rtc import RTCConfig, RTCProposer

__all__ = [
    "Conditioning",
    "Proposer",
    "ProposerKeys",
    "SynchronousProposer",
    "NaiveAsyncProposer",
    "TTRTCProposer",
    "RFDProposer",
    "RTCConfig",
    "RTCProposer",
    "PAINTProposer",
]
