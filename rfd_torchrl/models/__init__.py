"""The policy interface (:class:`FlowPolicy`), the built-in backbones and the SmolVLA adapter.

:class:`SmolVLAFlowPolicy` imports LeRobot only when one is built.
"""
from .interface import FlowPolicy, expand_context
from .layers import ObservationEncoder, TimeEmbedding, TokenModulation, modulate, sinusoidal_embedding
from .mixer import MixerBlock, MixerFlowPolicy
from .smolvla import SmolVLAFlowPolicy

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
]
