"""The typed results of one run of the main job (``results.json``; paper Sec. 5, docs/method.md "Metrics").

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
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rfd_torchrl.metrics.support import SUPPORT_METRICS

from rfd_torchrl.pipeline.codecs import (  # noqa: F401  (SchemaError is part of this module's interface)
    INTEGER, NAME, NUMBER, SCALAR, STRING, Codec, SchemaError, _choice, _f, _int_key, _mapping, _optional,
    _plain_mapping, _record, _sequence, _number, _integer, _boolean,
)
from rfd_torchrl.pipeline.codecs import Record as _Record
from rfd_torchrl.pipeline.methods import ALL_METHODS, METHODS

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
    "MeasuredOn",
    "Latency",
    "DemoSummary",
    "DEFAULT_SIZE",
    "BENCHMARKS",
    "Chunk",
    "Results",
    "ReportArrays",
]

#: The two kinds of alignment states: demonstrations and closed-loop VLA rollouts.
SPLITS = ("demo", "rollout")
#: The control variants of the tiers with a scripted demonstrator (embedded, RoboMimic): name -> the env switches
#: that define it (:func:`~rfd_torchrl.pipeline.results.variant_name`; a task without switches runs ``"default"``).
VARIANTS = {"default": {"non_markovian": True, "events": True}, "markovian": {"non_markovian": False, "events": True},
            "no_events": {"non_markovian": True, "events": False}}
#: The paper's benchmarks (:attr:`Results.benchmark`: the one whose numbers a claim quotes).
BENCHMARKS = ("robomimic", "libero")
#: The size the paper's claims are judged at; any other (``size=smoke``, ``size=tiny``) is not evidence.
DEFAULT_SIZE = "default"
#: The sizes whose numbers count as evidence: the default run and the larger ``size=paper`` (RoboMimic's
#: delay grid at the episodes a power computation chose); the reduced sizes only check the pipeline.
EVIDENCE_SIZES = (DEFAULT_SIZE, "paper")
#: Display names of the methods (``vla``: the VLA's own samples at ``o+``).
METHOD_LABELS = {"sync": "VLA (sync)", "naive": "Naive", "rtc": "RTC", "ttrtc": "TT-RTC", "paint": "PAINT",
                 "tss": "TSS", "rfd": "RFD", "vla": "VLA",
                 "bid": "BID", "bid_rfd": "BID over RFD", "a2c2": "A2C2", "a2c2_rfd": "A2C2 over RFD"}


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
    """The asynchronous methods among ``names`` in the paper's order, then the baselines (``sync``, ``vla`` left out).

    Example:
        >>> ordered_methods(["bid", "rfd", "sync", "rtc", "vla"])
        ['rtc', 'rfd', 'bid']
    """
    names = set(names)
    return [m for m in ALL_METHODS if m in names and m != "sync"]


STR_KEY, DELAY_KEY, K_KEY, METHOD_KEY = STRING, _int_key(), _int_key("K"), _choice(ALL_METHODS)
SWITCHES = _mapping(STR_KEY, SCALAR)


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
        rfd_torchrl.pipeline.codecs.SchemaError: StateSummary.mean: 0.9 is not the mean 0.5 of the 2 per-state values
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
    seam_mean: float | None = _f(_optional(NUMBER))  # None: the env has no seam entry (not measured)
    seam_max: float | None = _f(_optional(NUMBER))
    seam_violation_rate: float | None = _f(_optional(NUMBER))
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
    """Mean and p99 latency (ms) of ``repeats`` timed calls after ``warmup`` untimed ones (docs/method.md "Latency").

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
class MeasuredOn(_Record):
    """Where one latency measurement ran under ``torchrun``: the rank and its device.

    Example:
        >>> MeasuredOn(rank=1, device="cuda:1").to_dict()
        {'rank': 1, 'device': 'cuda:1'}
    """

    rank: int = _f(INTEGER)
    device: str = _f(STRING)


@dataclass(frozen=True)
class Latency(_Record):
    """The latency stage: one proposal per ``K`` and one resolution, on ``device`` for ``method`` (docs/method.md "Latency").

    ``measured_on`` (under ``torchrun``): the rank and device of each measurement
    (``"propose K=<K>"``, ``"resolve"``), which the ranks share out.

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
    measured_on: dict[str, MeasuredOn] | None = _f(_optional(_mapping(STRING, _record(MeasuredOn))), default=None)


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
class Chunk(_Record):
    """Chunk geometry: chunk length ``H`` and execution horizon ``s`` (docs/method.md, timeline).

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

    ``variant`` names the run among its task's control variants and ``env`` holds the
    task's switches that define it (any mapping; empty for a task without switches, such
    as LIBERO); ``delays`` are the asynchronous delays evaluated (``d_max`` the largest),
    ``timings`` each stage's seconds when it ran, ``wall_seconds`` this process's time,
    ``latency`` ``None`` when the stage did not run, ``task`` the task's name and
    ``versions`` the library and simulator versions the run used
    (:func:`~rfd_torchrl.utils.versions.library_versions`). What the report says about the
    run: ``size`` (the recipe's ``size=`` group; only :data:`DEFAULT_SIZE` is evidence for
    the paper's claims), ``benchmark`` (the paper's benchmark whose numbers the claims
    quote, ``"robomimic"`` or ``"libero"``; ``None``: no paper number), ``recipe`` (the
    command that reruns it), ``settings`` (the task's own settings, :attr:`Task.settings
    <rfd_torchrl.tasks.base.Task.settings>`) and ``control_commands`` (each control
    variant of the task with the command that runs it). Fields after ``latency`` may be
    absent from older files.

    Example:
        >>> res = Results(seed=0, config={}, variant="default", env={"events": True}, chunk=Chunk(50, 10),
        ...     delays=[5, 10], demonstrations=DemoSummary(8, 1600, 200.0, 1.0, 0), timings={"demonstrations": 1.5},
        ...     wall_seconds=2.0, peak_memory_mb=100.0, alignment={}, closed_loop={}, latency=None)
        >>> res.d_max, res.record("rfd", 10, 32), res.pr_K, res.to_dict()["delays"], res.size
        (10, None, None, [5, 10], 'default')
        >>> Results.from_dict({**res.to_dict(), "sed": 0})
        Traceback (most recent call last):
        ...
        rfd_torchrl.pipeline.codecs.SchemaError: Results: Results got unknown field(s) ['sed'] and lacks []; expected exactly ['seed', 'config', 'variant', 'env', 'chunk', 'delays', 'demonstrations', 'timings', 'wall_seconds', 'peak_memory_mb', 'alignment', 'closed_loop', 'latency', 'task', 'versions', 'size', 'benchmark', 'recipe', 'settings', 'control_commands']
    """

    seed: int = _f(INTEGER)
    config: dict = _f(Codec(_plain_mapping))
    variant: str = _f(NAME)
    env: dict[str, bool | int | float | str | None] = _f(SWITCHES)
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
    size: str = _f(NAME, default=DEFAULT_SIZE)
    benchmark: str | None = _f(_optional(_choice(BENCHMARKS)), default=None)
    recipe: str | None = _f(_optional(STRING), default=None)
    settings: dict = _f(Codec(_plain_mapping), default_factory=dict)
    control_commands: dict[str, str] = _f(_mapping(NAME, STRING), default_factory=dict)

    def _validate(self):
        if not self.delays or list(self.delays) != sorted(set(self.delays)) or self.delays[0] < 1:
            raise SchemaError(f"Results.delays: need increasing delays >= 1, got {list(self.delays)!r}")
        for split, per_d in self.alignment.items():
            for d, per_m in per_d.items():
                counts = {m: a.num_states for m, a in per_m.items()}
                if len(set(counts.values())) > 1:  # one stage scores every method on the same states
                    raise SchemaError(f"Results.alignment[{split!r}][{d}]: methods need the same states, got {counts}")

    @classmethod
    def empty(cls, delays=(10,), *, H: int = 50, s: int = 10, variant: str = "default", **fields) -> "Results":
        """A run with nothing measured (no alignment, closed loop or latency): the start of examples and tests.

        ``env`` is the variant's switches of :data:`VARIANTS` (none for another name);
        ``fields`` set the optional fields (``size``, ``benchmark``, ...).

        Example:
            >>> Results.empty((5, 10)).d_max, Results.empty(size="smoke").evidence
            (10, False)
        """
        return cls(seed=0, config={}, variant=variant, env=dict(VARIANTS.get(variant, {})), chunk=Chunk(H, s),
                   delays=list(delays), demonstrations=DemoSummary(0, 0, 0.0, 0.0, 0), timings={}, wall_seconds=0.0,
                   peak_memory_mb=0.0, alignment={}, closed_loop={}, latency=None, **fields)

    @property
    def evidence(self) -> bool:
        """Whether the run's size is one the paper's claims are judged at (:data:`EVIDENCE_SIZES`)."""
        return self.size in EVIDENCE_SIZES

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
