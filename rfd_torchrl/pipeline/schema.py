"""The typed results of one run of the main job (``results.json``; paper Sec. 5, method.md "Metrics").

:class:`Results` holds what the stages measured: alignment statistics per
``(split, d, method, metric)`` with the per-state values behind them
(:class:`MethodAlignment` of :class:`StateSummary`), closed-loop records per
``(method, d, K)`` with the per-episode successes that paired tests need
(:class:`ClosedLoopRecord`), latency (:class:`Latency`), stage timings and the
demonstrations' summary (:class:`DemoSummary`). :class:`ReportArrays` holds the arrays
the figures need beyond it (one handoff's executed segments).

Every record validates its fields when built, and ``from_dict`` accepts exactly the
record's fields: an unknown or a missing name raises :class:`SchemaError` with the path
to it, and so does an attribute or metric name that does not exist. Things genuinely
absent (a method not configured, a delay not run) read as ``None`` through
:meth:`Results.alignment_of` and :meth:`Results.record`. The JSON layout is the one the
stages' summaries already have: ``alignment[split][str(d)][method][metric]`` and
``closed_loop[method][str(d)]["K<K>"]``.
"""
from __future__ import annotations

import json
import math
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from rfd_torchrl.metrics.support import SUPPORT_METRICS

from rfd_torchrl.pipeline.methods import METHODS

__all__ = [
    "SchemaError",
    "SPLITS",
    "VARIANTS",
    "METHOD_LABELS",
    "method_label",
    "ordered_methods",
    "StateSummary",
    "MethodAlignment",
    "ClosedLoopRecord",
    "Timing",
    "Latency",
    "DemoSummary",
    "EnvSwitches",
    "Chunk",
    "Results",
    "ReportArrays",
]

#: The two kinds of alignment states: demonstrations and closed-loop VLA rollouts.
SPLITS = ("demo", "rollout")
#: Env switches ``(non_markovian, events)`` of the default run and of the two control experiments.
VARIANTS = {"default": (True, True), "markovian": (False, True), "no_events": (True, False)}
#: Display names of the methods (``vla``: the VLA's own samples at ``o+``).
METHOD_LABELS = {"sync": "VLA (sync)", "naive": "Naive", "rtc": "RTC", "ttrtc": "TT-RTC", "paint": "PAINT",
                 "tss": "TSS", "rfd": "RFD", "vla": "VLA"}


class SchemaError(ValueError):
    """A results mapping that does not match the schema: unknown, missing or ill-typed field (the path is quoted).

    Example:
        >>> Chunk.from_dict({"H": 50, "S": 10})
        Traceback (most recent call last):
        ...
        rfd_torchrl.pipeline.schema.SchemaError: Chunk: Chunk got unknown field(s) ['S'] and lacks ['s']; expected exactly ['H', 's']
    """


def method_label(method: str) -> str:
    """The display name of ``method`` (``KeyError`` for a name that is no method).

    Example:
        >>> method_label("ttrtc")
        'TT-RTC'
    """
    if method not in METHOD_LABELS:
        raise KeyError(f"unknown method {method!r}; expected one of {sorted(METHOD_LABELS)}")
    return METHOD_LABELS[method]


def ordered_methods(names) -> list[str]:
    """The asynchronous methods among ``names`` in the paper's order (``sync`` and ``vla`` left out).

    Example:
        >>> ordered_methods(["rfd", "sync", "rtc", "vla"])
        ['rtc', 'rfd']
    """
    names = set(names)
    return [m for m in METHODS if m in names and m != "sync"]


# ----------------------------------------------------------------------------- codecs
def _identity(v):
    return v


@dataclass(frozen=True)
class _Codec:
    """How one field is checked/converted (``decode(value, path)``) and written to JSON (``encode``)."""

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


def _sequence(item: Callable, *, length: int | None = None) -> _Codec:
    def decode(v, where):
        if hasattr(v, "tolist"):
            v = v.tolist()
        if isinstance(v, (str, bytes, Mapping)) or not hasattr(v, "__iter__"):
            raise _fail(where, "a list", v)
        out = tuple(item(x, f"{where}[{i}]") for i, x in enumerate(v))
        if length is not None and len(out) != length:
            raise _fail(where, f"{length} values", v)
        return out

    return _Codec(decode, list)


def _mapping(key: _Codec, value: _Codec) -> _Codec:
    def decode(v, where):
        if not isinstance(v, Mapping):
            raise _fail(where, "a mapping", v)
        return {key.decode(k, where): value.decode(x, f"{where}[{k!r}]") for k, x in v.items()}

    return _Codec(decode, lambda v: {key.encode(k): value.encode(x) for k, x in v.items()})


def _int_key(prefix: str = "") -> _Codec:
    """Integer keys written as ``f"{prefix}{k}"`` in JSON (``"10"``, ``"K32"``)."""

    def decode(k, where):
        if isinstance(k, str) and k.startswith(prefix) and k[len(prefix):].isdigit():
            return int(k[len(prefix):])
        if isinstance(k, (int, np.integer)) and not isinstance(k, bool) and k >= 0:
            return int(k)
        raise SchemaError(f"{where}: expected keys like {prefix + '10'!r}, got {k!r}")

    return _Codec(decode, lambda k: f"{prefix}{k}")


def _choice(options) -> _Codec:
    def decode(k, where):
        if k not in options:
            raise SchemaError(f"{where}: unknown name {k!r}; expected one of {sorted(options)}")
        return k

    return _Codec(decode)


def _record(cls) -> _Codec:
    def decode(v, where):
        if isinstance(v, cls):
            return v
        if isinstance(v, Mapping):
            return cls.from_dict(v, where)
        raise _fail(where, f"a {cls.__name__} or a mapping", v)

    return _Codec(decode, lambda v: v.to_dict())


def _optional(codec: _Codec) -> _Codec:
    return _Codec(lambda v, w: None if v is None else codec.decode(v, w),
                  lambda v: None if v is None else codec.encode(v))


def _plain_mapping(v, where):
    if not isinstance(v, Mapping):
        raise _fail(where, "a mapping", v)
    return dict(v)


NUMBER, INTEGER, BOOLEAN, STRING = _Codec(_number), _Codec(_integer), _Codec(_boolean), _Codec(_string)
STR_KEY, DELAY_KEY, K_KEY, METHOD_KEY = _Codec(_string), _int_key(), _int_key("K"), _choice(METHODS)


def _f(codec: _Codec, **default):
    return field(metadata={"codec": codec}, **default)


class _Record:
    """Exact-field records: fields checked and converted at construction, ``to_dict`` / ``from_dict`` for JSON."""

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


# ----------------------------------------------------------------------------- records
@dataclass(frozen=True)
class StateSummary(_Record):
    """One alignment metric across states: ``mean ± half_width`` (``[low, high]``, Sec. 5.1), per-state values.

    The summary is the alignment stage's (:func:`~rfd_torchrl.eval.alignment.summarize_support`);
    ``per_state`` are the values it summarises, in the stage's state order (shared by all
    methods of the stage, hence paired). The mean must match them.

    Example:
        >>> s = StateSummary(mean=0.5, half_width=0.1, low=0.4, high=0.6, per_state=[0.25, 0.75])
        >>> s.per_state, s.num_states
        ((0.25, 0.75), 2)
        >>> StateSummary(mean=0.9, half_width=0.1, low=0.8, high=1.0, per_state=[0.25, 0.75])
        Traceback (most recent call last):
        ...
        rfd_torchrl.pipeline.schema.SchemaError: StateSummary.mean: 0.9 is not the mean 0.5 of the 2 per-state values
    """

    mean: float = _f(NUMBER)
    half_width: float = _f(NUMBER)
    low: float = _f(NUMBER)
    high: float = _f(NUMBER)
    per_state: tuple[float, ...] = _f(_sequence(_number))

    def _validate(self):
        if len(self.per_state) < 2:
            raise SchemaError(f"StateSummary.per_state: need at least 2 states, got {len(self.per_state)}")
        mean = math.fsum(self.per_state) / len(self.per_state)
        agree = (math.isclose(mean, self.mean, rel_tol=1e-5, abs_tol=1e-6) if math.isfinite(mean)
                 else not math.isfinite(self.mean))
        if not agree:
            raise SchemaError(f"StateSummary.mean: {self.mean!r} is not the mean {mean!r} of the "
                              f"{len(self.per_state)} per-state values")
        if all(map(math.isfinite, (self.low, self.mean, self.high))) and not self.low <= self.mean <= self.high:
            raise SchemaError(f"StateSummary: need low <= mean <= high, got {self.low!r}, {self.mean!r}, {self.high!r}")

    @property
    def num_states(self) -> int:
        """The number of states summarised."""
        return len(self.per_state)


@dataclass(frozen=True)
class MethodAlignment(_Record):
    """A method's support precision / recall at one ``(split, d)`` (Sec. 5.1): one :class:`StateSummary` per metric.

    Example:
        >>> s = StateSummary(mean=0.5, half_width=0.1, low=0.4, high=0.6, per_state=[0.25, 0.75])
        >>> m = MethodAlignment(**{name: s for name in SUPPORT_METRICS})
        >>> m.metric("recall").mean, m.num_states
        (0.5, 2)
        >>> m.metric("recal")
        Traceback (most recent call last):
        ...
        KeyError: "unknown alignment metric 'recal'; expected one of ('precision', 'recall', 'self_coverage', 'relative_precision', 'relative_recall')"
    """

    precision: StateSummary = _f(_record(StateSummary))
    recall: StateSummary = _f(_record(StateSummary))
    self_coverage: StateSummary = _f(_record(StateSummary))
    relative_precision: StateSummary = _f(_record(StateSummary))
    relative_recall: StateSummary = _f(_record(StateSummary))

    def _validate(self):
        counts = {name: self.metric(name).num_states for name in SUPPORT_METRICS}
        if len(set(counts.values())) != 1:
            raise SchemaError(f"MethodAlignment: every metric needs the same states, got counts {counts}")

    def metric(self, name: str) -> StateSummary:
        """The summary of ``name`` (one of :data:`~rfd_torchrl.metrics.SUPPORT_METRICS`)."""
        if name not in SUPPORT_METRICS:
            raise KeyError(f"unknown alignment metric {name!r}; expected one of {SUPPORT_METRICS}")
        return getattr(self, name)

    @property
    def num_states(self) -> int:
        """The number of alignment states."""
        return self.precision.num_states


@dataclass(frozen=True)
class ClosedLoopRecord(_Record):
    """One closed-loop configuration ``(method, d, K)`` (Sec. 5.2): the stage's summary and each episode's success.

    Fields are those of :class:`~rfd_torchrl.eval.EvalResult` (``success_ci``: 95%
    Wilson), ``handoffs`` (summed over episodes) and ``episode_success`` (the stage's
    ``per_episode.pt``; episodes share seeds across methods, so they pair up).

    Example:
        >>> r = ClosedLoopRecord(episodes=4, delay="10", success_rate=0.5, success_ci=(0.15, 0.85), mean_return=0.5,
        ...     mean_length=100.0, seam_mean=0.05, seam_max=0.3, seam_violation_rate=0.0, event_counts={},
        ...     unfinished=0, handoffs=40, episode_success=[True, False, True, False])
        >>> r.successes, r.to_dict()["episode_success"]
        (2, [True, False, True, False])
    """

    episodes: int = _f(INTEGER)
    delay: str = _f(STRING)
    success_rate: float = _f(NUMBER)
    success_ci: tuple[float, float] = _f(_sequence(_number, length=2))
    mean_return: float = _f(NUMBER)
    mean_length: float = _f(NUMBER)
    seam_mean: float = _f(NUMBER)
    seam_max: float = _f(NUMBER)
    seam_violation_rate: float = _f(NUMBER)
    event_counts: dict[str, float] = _f(_mapping(STR_KEY, NUMBER))
    unfinished: int = _f(INTEGER)
    handoffs: int = _f(INTEGER)
    episode_success: tuple[bool, ...] = _f(_sequence(_boolean))

    def _validate(self):
        if self.episodes < 1 or len(self.episode_success) != self.episodes:
            raise SchemaError(f"ClosedLoopRecord.episode_success: need episodes={self.episodes} >= 1 outcomes, "
                              f"got {len(self.episode_success)}")
        if not math.isclose(self.success_rate, self.successes / self.episodes, abs_tol=1e-9):
            raise SchemaError(f"ClosedLoopRecord.success_rate: {self.success_rate!r} is not the share "
                              f"{self.successes}/{self.episodes} of successful episodes")
        lo, hi = self.success_ci
        if not 0.0 <= lo <= self.success_rate <= hi <= 1.0:
            raise SchemaError(f"ClosedLoopRecord.success_ci: {self.success_ci!r} must lie in [0, 1] around "
                              f"the rate {self.success_rate!r}")
        if self.unfinished < 0 or self.handoffs < 0:
            raise SchemaError(f"ClosedLoopRecord: unfinished={self.unfinished!r} and handoffs={self.handoffs!r} "
                              "must be >= 0")

    @property
    def successes(self) -> int:
        """The number of successful episodes."""
        return sum(self.episode_success)


@dataclass(frozen=True)
class Timing(_Record):
    """Mean and p99 latency (ms) of ``repeats`` timed calls after ``warmup`` untimed ones (method.md "Latency").

    The latency stage's :class:`~rfd_torchrl.eval.latency.LatencyStats`.

    Example:
        >>> Timing(mean_ms=12.0, p99_ms=12.3, repeats=30, warmup=3).to_dict()
        {'mean_ms': 12.0, 'p99_ms': 12.3, 'repeats': 30, 'warmup': 3}
    """

    mean_ms: float = _f(NUMBER)
    p99_ms: float = _f(NUMBER)
    repeats: int = _f(INTEGER)
    warmup: int = _f(INTEGER)


@dataclass(frozen=True)
class Latency(_Record):
    """The latency stage: one proposal per ``K`` and one resolution, on ``device`` for ``method`` (method.md "Latency").

    Example:
        >>> t = {"repeats": 30, "warmup": 3}
        >>> lat = Latency.from_dict({"propose": {"1": {"mean_ms": 27.0, "p99_ms": 28.0, **t}},
        ...     "resolve": {"mean_ms": 12.0, "p99_ms": 12.3, **t}, "device": "cpu", "method": "rfd"})
        >>> lat.propose[1].mean_ms, lat.resolve.p99_ms
        (27.0, 12.3)
    """

    propose: dict[int, Timing] = _f(_mapping(_int_key(), _record(Timing)))
    resolve: Timing = _f(_record(Timing))
    device: str = _f(STRING)
    method: str = _f(_choice(METHODS))


@dataclass(frozen=True)
class DemoSummary(_Record):
    """The demonstration stage's summary (episodes kept, steps, mean length, the demonstrator's success rate, seed).

    Example:
        >>> DemoSummary(episodes=256, steps=51200, mean_length=200.0, demonstrator_success_rate=0.9, seed=0).steps
        51200
    """

    episodes: int = _f(INTEGER)
    steps: int = _f(INTEGER)
    mean_length: float = _f(NUMBER)
    demonstrator_success_rate: float = _f(NUMBER)
    seed: int = _f(INTEGER)


@dataclass(frozen=True)
class EnvSwitches(_Record):
    """The env switches that define the variant (:data:`VARIANTS`).

    Example:
        >>> EnvSwitches(non_markovian=False, events=True).variant
        'markovian'
    """

    non_markovian: bool = _f(BOOLEAN)
    events: bool = _f(BOOLEAN)

    @property
    def variant(self) -> str:
        """``"default"``, ``"markovian"`` or ``"no_events"`` (``"custom"`` for both off)."""
        return next((k for k, v in VARIANTS.items() if v == (self.non_markovian, self.events)), "custom")


@dataclass(frozen=True)
class Chunk(_Record):
    """Chunk geometry: chunk length ``H`` and execution horizon ``s`` (method.md, timeline).

    Example:
        >>> Chunk(H=50, s=10).to_dict()
        {'H': 50, 's': 10}
    """

    H: int = _f(INTEGER)
    s: int = _f(INTEGER)

    def _validate(self):
        if not 1 <= self.s <= self.H:
            raise SchemaError(f"Chunk: need 1 <= s <= H, got s={self.s!r}, H={self.H!r}")


_ALIGNMENT = _mapping(_choice(SPLITS), _mapping(DELAY_KEY, _mapping(METHOD_KEY, _record(MethodAlignment))))
_CLOSED_LOOP = _mapping(METHOD_KEY, _mapping(DELAY_KEY, _mapping(K_KEY, _record(ClosedLoopRecord))))


@dataclass(frozen=True)
class Results(_Record):
    """Everything one run of the main job measured (``results.json``); see the module docstring for the layout.

    ``delays`` are the asynchronous delays evaluated (``d_max`` the largest),
    ``timings`` each stage's seconds when it ran, ``wall_seconds`` this process's time,
    ``latency`` ``None`` when the stage did not run, ``task`` the task's name and
    ``versions`` the library and simulator versions the run used
    (:func:`~rfd_torchrl.utils.versions.library_versions`); both may be absent from older files.

    Example:
        >>> res = Results(seed=0, config={}, variant="default", env=EnvSwitches(True, True), chunk=Chunk(50, 10),
        ...     delays=[5, 10], demonstrations=DemoSummary(8, 1600, 200.0, 1.0, 0), timings={"demonstrations": 1.5},
        ...     wall_seconds=2.0, peak_memory_mb=100.0, alignment={}, closed_loop={}, latency=None)
        >>> res.d_max, res.record("rfd", 10, 32), res.pr_K, res.to_dict()["delays"]
        (10, None, None, [5, 10])
        >>> Results.from_dict({**res.to_dict(), "sed": 0})
        Traceback (most recent call last):
        ...
        rfd_torchrl.pipeline.schema.SchemaError: Results: Results got unknown field(s) ['sed'] and lacks []; expected exactly ['seed', 'config', 'variant', 'env', 'chunk', 'delays', 'demonstrations', 'timings', 'wall_seconds', 'peak_memory_mb', 'alignment', 'closed_loop', 'latency', 'task', 'versions']
    """

    seed: int = _f(INTEGER)
    config: dict = _f(_Codec(_plain_mapping))
    variant: str = _f(_choice((*VARIANTS, "custom")))
    env: EnvSwitches = _f(_record(EnvSwitches))
    chunk: Chunk = _f(_record(Chunk))
    delays: tuple[int, ...] = _f(_sequence(_integer))
    demonstrations: DemoSummary = _f(_record(DemoSummary))
    timings: dict[str, float] = _f(_mapping(STR_KEY, NUMBER))
    wall_seconds: float = _f(NUMBER)
    peak_memory_mb: float = _f(NUMBER)
    alignment: dict[str, dict[int, dict[str, MethodAlignment]]] = _f(_ALIGNMENT)
    closed_loop: dict[str, dict[int, dict[int, ClosedLoopRecord]]] = _f(_CLOSED_LOOP)
    latency: Latency | None = _f(_optional(_record(Latency)))
    task: str = _f(STRING, default="embedded")
    versions: dict[str, str | None] = _f(_mapping(STR_KEY, _optional(STRING)), default_factory=dict)

    def _validate(self):
        if not self.delays or list(self.delays) != sorted(set(self.delays)) or self.delays[0] < 1:
            raise SchemaError(f"Results.delays: need increasing delays >= 1, got {list(self.delays)!r}")
        for split, per_d in self.alignment.items():
            for d, per_m in per_d.items():
                counts = {m: a.num_states for m, a in per_m.items()}
                if len(set(counts.values())) > 1:  # one stage scores every method on the same states
                    raise SchemaError(f"Results.alignment[{split!r}][{d}]: methods need the same states, got {counts}")

    @classmethod
    def empty(cls, delays=(10,), *, H: int = 50, s: int = 10, variant: str = "default") -> "Results":
        """A run with nothing measured (no alignment, closed loop or latency): the start of examples and tests.

        Example:
            >>> Results.empty((5, 10)).d_max
            10
        """
        env = EnvSwitches(*VARIANTS.get(variant, (False, False)))
        return cls(seed=0, config={}, variant=variant, env=env, chunk=Chunk(H, s), delays=list(delays),
                   demonstrations=DemoSummary(0, 0, 0.0, 0.0, 0), timings={}, wall_seconds=0.0, peak_memory_mb=0.0,
                   alignment={}, closed_loop={}, latency=None)

    @property
    def d_max(self) -> int:
        """The largest asynchronous delay evaluated."""
        return self.delays[-1]

    def alignment_of(self, split: str, d: int, method: str) -> MethodAlignment | None:
        """``method``'s alignment at ``(split, d)``, ``None`` if that was not measured (a bad name raises)."""
        _choice(SPLITS).decode(split, "split")
        METHOD_KEY.decode(method, "method")
        return self.alignment.get(split, {}).get(int(d), {}).get(method)

    def record(self, method: str, d: int, K: int) -> ClosedLoopRecord | None:
        """The closed-loop record of ``(method, d, K)``, ``None`` if that was not run (a bad method name raises)."""
        METHOD_KEY.decode(method, "method")
        return self.closed_loop.get(method, {}).get(int(d), {}).get(int(K))

    @property
    def pr_K(self) -> int | None:
        """The number of proposals resolved by Propose-Resolve (the largest ``K > 1`` run), ``None`` if none."""
        return max((K for per_d in self.closed_loop.values() for per_K in per_d.values() for K in per_K if K > 1),
                   default=None)

    @property
    def sync(self) -> ClosedLoopRecord | None:
        """The synchronous VLA's record (``d = 0``, ``K = 1``), the reference of every closed-loop comparison."""
        return self.record("sync", 0, 1)

    def save(self, path: str | Path) -> Path:
        """Writes :meth:`to_dict` as JSON, atomically."""
        from rfd_torchrl.utils.io import atomic_write_json

        return atomic_write_json(path, self.to_dict())

    @classmethod
    def load(cls, path: str | Path) -> "Results":
        """Reads a ``results.json`` written by :meth:`save` (errors name the file)."""
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except SchemaError as err:
            raise SchemaError(f"{path}: {err}") from None


@dataclass
class ReportArrays:
    """Arrays the figures need beyond :class:`Results`: one handoff's executed segments (Fig. 3).

    ``handoff`` maps ``"vla"`` (the VLA's samples at ``o+``) and each method (its
    proposals at ``(o-, P)``) to normalised segments flattened to ``[n, s * A]``;
    ``handoff_note`` says which state they come from and why (the figure's caption).

    Example:
        >>> ReportArrays({"vla": np.zeros((4, 6)), "rfd": np.ones((4, 6))}).handoff["rfd"].shape
        (4, 6)
    """

    handoff: dict[str, np.ndarray] = field(default_factory=dict)
    handoff_note: str = ""

    def __post_init__(self):
        out = {}
        for name, value in dict(self.handoff).items():
            if name != "vla" and name not in METHODS:
                raise SchemaError(f"ReportArrays.handoff: unknown name {name!r}; expected 'vla' or one of {METHODS}")
            x = np.asarray(value.detach().cpu() if hasattr(value, "detach") else value, dtype=np.float64)
            if x.ndim != 2 or len(x) == 0:
                raise SchemaError(f"ReportArrays.handoff[{name!r}]: expected segments [n, s * A], got shape {x.shape}")
            out[name] = x
        self.handoff = out
