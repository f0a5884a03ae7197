"""Argument checks shared by the library: one message format, the bad value quoted.

* :func:`check_int`: an integral number with a lower bound (bools refused);
* :func:`check_chunk_geometry`: the rule every asynchronous handoff obeys,
  ``0 <= d <= s`` and ``s + d <= H`` (the paper's Sec. 2: the next chunk is planned while
  the current one still has ``d`` committed actions, and its executed segment
  ``d : d + s`` must lie inside the chunk).
"""
from __future__ import annotations

__all__ = ["check_int", "check_chunk_geometry"]


def check_int(name: str, value, low: int = 1) -> int:
    """``value`` as an ``int`` if it is an integral number ``>= low`` (bools refused), else a ``ValueError``.

    Example:
        >>> check_int("episodes", 8)
        8
        >>> check_int("warmup", 0, low=0)
        0
        >>> check_int("K", 1.5)
        Traceback (most recent call last):
        ...
        ValueError: K must be an integer >= 1, got 1.5
    """
    try:
        ok = not isinstance(value, bool) and int(value) == value and value >= low
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    return int(value)


def check_chunk_geometry(H, s, d_max, *, what: str = "") -> tuple[int, int, int]:
    """``(H, s, d_max)`` as ints if ``H, s >= 1``, ``0 <= d_max <= s`` and ``s + d_max <= H``, else a ``ValueError``.

    ``H`` is the chunk length, ``s`` the actions executed per chunk and ``d_max`` the
    largest delay (committed actions) a handoff may have. ``what`` names the caller in
    the message (e.g. the delay strategy).

    Example:
        >>> check_chunk_geometry(50, 10, 10)
        (50, 10, 10)
        >>> check_chunk_geometry(12, 10, 4)
        Traceback (most recent call last):
        ...
        ValueError: need s + d_max <= H (the executed segment d:d+s inside the chunk), got H=12, s=10, d_max=4; use a longer chunk or a smaller s or d_max
    """
    H, s = check_int("H (chunk length)", H, 1), check_int("s (executed actions per chunk)", s, 1)
    d_max = check_int("d_max (largest delay)", d_max, 0)
    where = f" ({what})" if what else ""
    if d_max > s:
        raise ValueError(f"need 0 <= d <= s (a chunk is planned while at most s actions run), got d_max={d_max} "
                         f"with s={s}{where}; use d_max <= s")
    if s + d_max > H:
        raise ValueError(f"need s + d_max <= H (the executed segment d:d+s inside the chunk), got H={H}, s={s}, "
                         f"d_max={d_max}{where}; use a longer chunk or a smaller s or d_max")
    return H, s, d_max
