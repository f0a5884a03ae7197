"""Small utilities: atomic writes, integer checks, library versions, process groups."""
from rfd_torchrl.utils.io import atomic_save, atomic_write_json, atomic_write_text

__all__ = ["atomic_save", "atomic_write_json", "atomic_write_text"]
