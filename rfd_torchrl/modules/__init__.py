"""TensorDict modules: samplers (and, later, proposers, the resolver, the PR actor)."""
from .sampler import ChunkSampler, sample_chunks

__all__ = ["ChunkSampler", "sample_chunks"]
