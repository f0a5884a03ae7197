"""Argument checks shared by the library: one message format, the bad value quoted."""
from __future__ import annotations

__all__ = ["check_int"]


def check_int(name: str, value, low: int = 1) -> int:
    """``value`` as an ``int`` if it is an integral number ``>= low`` (bools refused), else a ``ValueError``.

    Example:
        >>> check_int("episodes", 8)
        8
        >>> check_int("warmup", 0, low=0)
        0
    """
    try:
        ok = not isinstance(value, bool) and int(value) == value and value >= low
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)
