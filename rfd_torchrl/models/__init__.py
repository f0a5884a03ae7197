"""The policy interface (:class:`FlowPolicy`) and the built-in backbones."""
from .interface import FlowPolicy, expand_context
from .layers import ObservationEncoder, TimeEmbedding, TokenModulation, modulate, sinusoidal_embedding
from .mixer import MixerBlock, MixerFlowPolicy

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
]
