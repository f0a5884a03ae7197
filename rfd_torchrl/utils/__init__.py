"""Small utilities: atomic writes, the plain training loop and its TorchRL-trainer equivalent."""
from .io import atomic_save, atomic_write_json, atomic_write_text
from .trainer import make_trainer, train_with_trainer
from .training import OptimConfig, train

__all__ = ["atomic_save", "atomic_write_json", "atomic_write_text", "OptimConfig", "train", "make_trainer",
           "train_with_trainer"]
