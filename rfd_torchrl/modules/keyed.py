"""One key-configuration style for every module of :mod:`rfd_torchrl.modules`.

A module's tensordict keys are the fields of one frozen dataclass (defaults from
:mod:`rfd_torchrl.keys`), passed as ``tensor_keys=`` or renamed later with
``set_keys(**renames)``, as TorchRL's losses do; unknown names raise. ``in_keys`` and
``out_keys`` are derived from it, so they always state what the module reads and writes.
"""
from __future__ import annotations

from dataclasses import fields, is_dataclass, replace
from typing import Any

from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key

__all__ = ["KeyedModule"]


class KeyedModule(TensorDictModuleBase):
    """Base of the proposers, the resolver and the actors: keys in a dataclass, ``set_keys`` to rename.

    Subclasses set ``default_keys`` (a frozen dataclass instance) and implement
    ``_set_io_keys`` (``in_keys`` / ``out_keys`` from ``self.tensor_keys``); their
    ``__init__`` calls ``self._init_keys(tensor_keys)`` once the attributes that
    ``_set_io_keys`` reads exist.

    Example:
        >>> from dataclasses import dataclass
        >>> @dataclass(frozen=True)
        ... class CopyKeys:
        ...     source: NestedKey = "a"
        ...     target: NestedKey = "b"
        >>> class Copy(KeyedModule):
        ...     default_keys = CopyKeys()
        ...     def __init__(self, tensor_keys=None):
        ...         super().__init__()
        ...         self._init_keys(tensor_keys)
        ...     def _set_io_keys(self):
        ...         self.in_keys, self.out_keys = [self.tensor_keys.source], [self.tensor_keys.target]
        >>> Copy().set_keys(source=("x", "y")).in_keys
        [('x', 'y')]
    """

    default_keys: Any = None

    def _init_keys(self, tensor_keys) -> None:
        default = self.default_keys
        if not is_dataclass(default):
            raise TypeError(f"{type(self).__name__}.default_keys must be a dataclass instance, got {default!r}")
        if tensor_keys is None:
            tensor_keys = default
        elif type(tensor_keys) is not type(default):
            raise TypeError(
                f"tensor_keys must be a {type(default).__name__}, got {type(tensor_keys).__name__} ({tensor_keys!r})"
            )
        self.tensor_keys = replace(tensor_keys, **{f.name: unravel_key(getattr(tensor_keys, f.name))
                                                   for f in fields(tensor_keys)})
        self._set_io_keys()

    def _set_io_keys(self) -> None:
        raise NotImplementedError

    def set_keys(self, **renames: NestedKey) -> "KeyedModule":
        """Renames tensordict keys (fields of ``tensor_keys``); unknown names raise. Returns ``self``."""
        known = {f.name for f in fields(self.tensor_keys)}
        unknown = sorted(set(renames) - known)
        if unknown:
            raise ValueError(f"unknown keys {unknown} for {type(self).__name__}; expected some of {sorted(known)}")
        self.tensor_keys = replace(self.tensor_keys, **{k: unravel_key(v) for k, v in renames.items()})
        self._set_io_keys()
        return self
