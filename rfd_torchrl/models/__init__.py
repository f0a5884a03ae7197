"""The policy interface (:class:`FlowPolicy`), the built-in backbones and the LeRobot VLA adapters.

:class:`SmolVLAFlowPolicy`, :class:`PI0FlowPolicy` and :class:`PI05FlowPolicy` import LeRobot only when one is built (without it: an ``ImportError``
naming the install step, ``make setup`` or the ``smolvla`` pip extra), so this package imports with
torch, torchrl and tensordict alone.
"""
from rfd_torchrl.models.interface import FlowPolicy, expand_context
from rfd_torchrl.models.layers import ObservationEncoder, TimeEmbedding, TokenModulation, modulate, sinusoidal_embedding
from rfd_torchrl.models.mixer import MixerBlock, MixerFlowPolicy
from rfd_torchrl.models.pi0 import PI0FlowPolicy, PI05FlowPolicy
from rfd_torchrl.models.smolvla import SmolVLAFlowPolicy

__all__ = [
    "FlowPolicy",
    "expand_context",
    "ObservationEncoder",
    "TimeEmbedding",
    "TokenModulation",
    "modulate",
    "sinusoidal_embedding",
    "MixerBlock",
    "MixerFlowPolicy",
    "SmolVLAFlowPolicy",
    "PI0FlowPolicy",
    "PI05FlowPolicy",
]
