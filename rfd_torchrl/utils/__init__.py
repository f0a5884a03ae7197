"""Small utilities: atomic writes, training loops."""
from .io import atomic_save, atomic_write_json, atomic_write_text
from .training import OptimConfig, train

__all__ = ["atomic_save", "atomic_write_json", "atomic_write_text", "OptimConfig", "train"]
