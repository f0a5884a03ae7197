"""Exact-field JSON records: the checks and conversions behind :mod:`rfd_torchrl.pipeline.schema`.

A :class:`Record` subclass is a frozen dataclass whose every field carries a
:class:`Codec` (``field(metadata={"codec": ...})``, written ``_f(codec)``): the codec
checks and converts the value when the record is built and writes it back to JSON. An
unknown, missing or ill-typed field raises :class:`SchemaError` with its path.
"""
from __future__ import annotations

import re
from dataclasses import MISSING, dataclass, field, fields
from typing import Any, Callable, Mapping

import numpy as np

__all__ = ["SchemaError", "Codec", "Record", "NUMBER", "INTEGER", "BOOLEAN", "STRING", "NAME", "SCALAR"]


class SchemaError(ValueError):
    """A results mapping that does not match the schema: unknown, missing or ill-typed field (the path is quoted).

    Example:
        >>> NUMBER.decode("ten", "Chunk.H")
        Traceback (most recent call last):
        ...
        rfd_torchrl.pipeline.codecs.SchemaError: Chunk.H: expected a number, got 'ten'
    """


# ----------------------------------------------------------------------------- codecs
def _identity(v):
    return v


@dataclass(frozen=True)
class Codec:
    """How one field is checked/converted (``decode(value, path)``) and written to JSON (``encode``).

    Example:
        >>> SCALAR.decode(np.float32(0.5), "env.p"), NAME.decode("no_events", "variant")
        (0.5, 'no_events')
    """

    decode: Callable[[Any, str], Any]
    encode: Callable[[Any], Any] = _identity


def _fail(where: str, expected: str, value) -> SchemaError:
    return SchemaError(f"{where}: expected {expected}, got {value!r}")


def _number(v, where):
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise _fail(where, "a number", v)
    return float(v)


def _integer(v, where):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise _fail(where, "an integer", v)
    return int(v)


def _boolean(v, where):
    if isinstance(v, (bool, np.bool_)) or (isinstance(v, (int, np.integer)) and v in (0, 1)):
        return bool(v)
    raise _fail(where, "a bool", v)


def _string(v, where):
    if not isinstance(v, str):
        raise _fail(where, "a string", v)
    return v


def _sequence(item: Callable, *, length: int | None = None) -> Codec:
    def decode(v, where):
        if hasattr(v, "tolist"):
            v = v.tolist()
        if isinstance(v, (str, bytes, Mapping)) or not hasattr(v, "__iter__"):
            raise _fail(where, "a list", v)
        out = tuple(item(x, f"{where}[{i}]") for i, x in enumerate(v))
        if length is not None and len(out) != length:
            raise _fail(where, f"{length} values", v)
        return out

    return Codec(decode, list)


def _mapping(key: Codec, value: Codec) -> Codec:
    def decode(v, where):
        if not isinstance(v, Mapping):
            raise _fail(where, "a mapping", v)
        return {key.decode(k, where): value.decode(x, f"{where}[{k!r}]") for k, x in v.items()}

    return Codec(decode, lambda v: {key.encode(k): value.encode(x) for k, x in v.items()})


def _int_key(prefix: str = "") -> Codec:
    """Integer keys written as ``f"{prefix}{k}"`` in JSON (``"10"``, ``"K32"``)."""

    def decode(k, where):
        if isinstance(k, str) and k.startswith(prefix) and k[len(prefix):].isdigit():
            return int(k[len(prefix):])
        if isinstance(k, (int, np.integer)) and not isinstance(k, bool) and k >= 0:
            return int(k)
        raise SchemaError(f"{where}: expected keys like {prefix + '10'!r}, got {k!r}")

    return Codec(decode, lambda k: f"{prefix}{k}")


def _choice(options) -> Codec:
    def decode(k, where):
        if k not in options:
            raise SchemaError(f"{where}: unknown name {k!r}; expected one of {sorted(options)}")
        return k

    return Codec(decode)


def _record(cls) -> Codec:
    def decode(v, where):
        if isinstance(v, cls):
            return v
        if isinstance(v, Mapping):
            return cls.from_dict(v, where)
        raise _fail(where, f"a {cls.__name__} or a mapping", v)

    return Codec(decode, lambda v: v.to_dict())


def _optional(codec: Codec) -> Codec:
    return Codec(lambda v, w: None if v is None else codec.decode(v, w),
                  lambda v: None if v is None else codec.encode(v))


def _plain_mapping(v, where):
    if not isinstance(v, Mapping):
        raise _fail(where, "a mapping", v)
    return dict(v)


def _name(v, where):
    if not isinstance(v, str) or not _NAME.fullmatch(v):
        raise _fail(where, "a name of letters, digits, '_', '-' or '.' (a folder name)", v)
    return v


def _scalar(v, where):
    if v is None or isinstance(v, (bool, str)):
        return v
    if isinstance(v, (np.bool_,)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return float(v)
    raise _fail(where, "a bool, number, string or None", v)


_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")
NUMBER, INTEGER, BOOLEAN, STRING = Codec(_number), Codec(_integer), Codec(_boolean), Codec(_string)
#: A variant or size name (it names a folder); a task switch's value (bool, number, string or ``None``).
NAME, SCALAR = Codec(_name), Codec(_scalar)


def _f(codec: Codec, **default):
    return field(metadata={"codec": codec}, **default)


class Record:
    """Exact-field records: fields checked and converted at construction, ``to_dict`` / ``from_dict`` for JSON.

    Example:
        >>> @dataclass(frozen=True)
        ... class Pair(Record):
        ...     a: int = _f(INTEGER)
        ...     b: float = _f(NUMBER, default=0.0)
        >>> Pair.from_dict({"a": 1}).to_dict()
        {'a': 1, 'b': 0.0}
        >>> Pair.from_dict({"a": 1.5})
        Traceback (most recent call last):
        ...
        rfd_torchrl.pipeline.codecs.SchemaError: Pair.a: expected an integer, got 1.5
    """

    def __post_init__(self):
        for f in fields(self):
            object.__setattr__(self, f.name, f.metadata["codec"].decode(getattr(self, f.name),
                                                                      f"{type(self).__name__}.{f.name}"))
        self._validate()

    def _validate(self) -> None:
        """Cross-field checks (after every field was converted)."""

    def to_dict(self) -> dict:
        """The JSON form (integer keys as strings, tuples as lists)."""
        return {f.name: f.metadata["codec"].encode(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_dict(cls, data: Mapping, where: str | None = None):
        """The record from its JSON form; an unknown or missing field raises :class:`SchemaError`."""
        where = where or cls.__name__
        if not isinstance(data, Mapping):
            raise _fail(where, f"a mapping for {cls.__name__}", data)
        names = [f.name for f in fields(cls)]
        optional = {f.name for f in fields(cls) if f.default is not MISSING or f.default_factory is not MISSING}
        unknown = sorted(set(data) - set(names))
        missing = [n for n in names if n not in data and n not in optional]
        if unknown or missing:
            raise SchemaError(f"{where}: {cls.__name__} got unknown field(s) {unknown} and lacks {missing}; "
                              f"expected exactly {names}")
        try:
            return cls(**{n: data[n] for n in names if n in data})
        except SchemaError as err:  # re-anchor the path at this record
            msg = str(err)
            raise SchemaError(where + msg[len(cls.__name__):] if msg.startswith(cls.__name__) else msg) from None

