"""The main job's stage graph for any :class:`~.task.Task`, submitted to :class:`~.lanes.StageLanes`.

:func:`submit_job` submits the paper's stages in order, each with the stages it needs
(``after=``): (1) demonstrations, (2) base policy ("VLA"), (3) teacher banks, (4) the
TT-RTC / TSS / RFD students across delays ``0..d_max``, (5) the resolver, (6) support
alignment at ``o+`` on demonstration and rollout states, (7) closed-loop success for
every ``(method, d, K)``, (8) latency. With ``StageLanes(workers=1)`` every stage runs
where it is submitted, in that order; with more workers, ready stages run side by side in
one-thread processes (several tasks' jobs may share the lanes, e.g. Lift and Square in
``recipes/rfd_pr_robomimic.py``, so both cores simulate). Every stage seeds its own
randomness (:meth:`~.store.StageStore.run`), so the outputs are those of the sequential
job whatever the schedule.

``cfg`` is the recipe's composed config as plain containers (``chunk``, ``demos``,
``base``, ``sampling``, ``banks``, ``students``, ``delays``, ``resolver``, ``alignment``,
``closed_loop``, ``methods``, ``latency``, ``seed``, ``progress``), checked against
:func:`~.config.job_schema` by the recipe body (:mod:`~.recipe`); the shared sections are the
groups of ``recipes/config/common/``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from rfd_torchrl.eval.waves import wave_count
from rfd_torchrl.pipeline.lanes import StageFuture, StageLanes
from rfd_torchrl.pipeline.methods import BASELINES
from rfd_torchrl.pipeline.stages import (
    load_a2c2,
    load_policy,
    load_resolver,
    stage_a2c2,
    stage_alignment,
    stage_banks,
    stage_base_policy,
    stage_closed_loop,
    stage_demonstrations,
    stage_latency,
    stage_resolver,
    stage_student,
)
from rfd_torchrl.pipeline.store import StageStore
from rfd_torchrl.tasks.base import Task

__all__ = ["JobFutures", "submit_job", "submit_training", "closed_loop_conditions", "baselines", "baseline_ks"]

STUDENTS = ("ttrtc", "tss", "rfd")


@dataclass
class JobFutures:
    """The futures of one job's stages (:meth:`~.lanes.StageFuture.result` gives each :class:`~.store.Stage`).

    :func:`submit_job` returns it; ``closed_loop`` is keyed by :func:`closed_loop_conditions`.
    Example (the embedded env's run, ``recipes/rfd_pr.py``)::

        futures = submit_job(lanes, store, task, cfg)
        sync = futures.closed_loop["sync", 0, 1].result().summary["success_rate"]
    """

    demos: StageFuture
    vla: StageFuture
    banks: StageFuture
    students: dict[str, StageFuture]
    resolver: StageFuture
    alignment: dict[tuple[str, int], StageFuture] = field(default_factory=dict)
    closed_loop: dict[tuple[str, int, int], StageFuture] = field(default_factory=dict)
    latency: StageFuture | None = None
    #: A2C2's correction head, when a baseline uses it (``methods.baselines``).
    a2c2: StageFuture | None = None
    #: ``() -> {"policies", "resolver", "trained"}``: the trained models, loaded once per process.
    models: Callable[[], dict] | None = field(default=None, repr=False)

    def results(self) -> dict[str, Any]:
        """Every stage, waited for: ``demos``, ``alignment`` ``{(split, d): Stage}``, ``closed_loop``
        ``{(method, d, K): Stage}``, ``latency`` (the arguments of
        :func:`~.results.assemble_results`)."""
        return {"demos": self.demos.result(),
                "alignment": {k: f.result() for k, f in self.alignment.items()},
                "closed_loop": {k: f.result() for k, f in self.closed_loop.items()},
                "latency": None if self.latency is None else self.latency.result()}


def closed_loop_conditions(cfg: Mapping) -> list[tuple[str, int, int]]:
    """The ``(method, d, K)`` of the closed-loop table: sync at ``d = 0``; every method with ``K = 1`` at
    every delay, and with ``K`` proposals + PR at the ablation's delay (``closed_loop.ablation_delay``,
    default the largest; the paper's LIBERO grid uses ``d = 10``) and, for
    ``closed_loop.pr_every_delay``, at every delay.

    Example:
        >>> closed_loop_conditions({"methods": {"closed_loop": ["naive", "rfd"]},
        ...     "closed_loop": {"delays": [5, 10], "K": 32, "pr_every_delay": ["rfd"]}})
        [('sync', 0, 1), ('naive', 5, 1), ('rfd', 5, 1), ('rfd', 5, 32), ('naive', 10, 1), ('naive', 10, 32), ('rfd', 10, 1), ('rfd', 10, 32)]
    """
    loop = cfg["closed_loop"]
    ablation = loop.get("ablation_delay") or max(loop["delays"])
    if ablation not in loop["delays"]:
        raise ValueError(f"closed_loop.ablation_delay = {ablation} is not one of the delays {loop['delays']}")
    out = [("sync", 0, 1)]
    for d in loop["delays"]:
        for method in cfg["methods"]["closed_loop"]:
            with_pr = d == ablation or method in loop["pr_every_delay"]
            out += [(method, d, K) for K in ((1, loop["K"]) if with_pr else (1,))]
    for d in loop["delays"]:  # the baselines where RFD+PR runs: paired with it
        if d == ablation or "rfd" in loop["pr_every_delay"]:
            out += [(m, d, K) for m in baselines(cfg) for K in baseline_ks(cfg, m)]
    return out


def baselines(cfg: Mapping) -> list[str]:
    """``methods.baselines`` (default none), checked against :data:`~.methods.BASELINES`.

    Example:
        >>> baselines({"methods": {"baselines": ["bid", "a2c2_rfd"]}})
        ['bid', 'a2c2_rfd']
        >>> baselines({"methods": {"baselines": ["bidd"]}})
        Traceback (most recent call last):
        ...
        ValueError: methods.baselines has unknown baselines ['bidd']; expected some of ['bid', 'bid_rfd', 'a2c2', 'a2c2_rfd']
    """
    names = list((cfg.get("methods") or {}).get("baselines") or [])
    unknown = [m for m in names if m not in BASELINES]
    if unknown:
        raise ValueError(f"methods.baselines has unknown baselines {unknown}; expected some of {list(BASELINES)}")
    return names


def baseline_ks(cfg: Mapping, method: str) -> list[int]:
    """The ``K`` a baseline runs with: ``bid.K`` for ``bid``, ``closed_loop.K`` (PR's) for ``bid_rfd``, 1 for A2C2.

    Example:
        >>> cfg = {"bid": {"K": [16, 32]}, "closed_loop": {"K": 32}}
        >>> baseline_ks(cfg, "bid"), baseline_ks(cfg, "bid_rfd"), baseline_ks(cfg, "a2c2")
        ([16, 32], [32], [1])
    """
    if method == "bid":
        ks = (cfg.get("bid") or {}).get("K") or []
        ks = [ks] if isinstance(ks, int) else list(ks)
        if not ks or not all(isinstance(k, int) and k >= 2 for k in ks):
            raise ValueError(f"bid.K must be a list of proposal counts >= 2, got {ks!r}")
        return ks
    if method == "bid_rfd":
        return [int(cfg["closed_loop"]["K"])]
    return [1]


def trained_students(cfg: Mapping) -> tuple[str, ...]:
    """The students the job trains: ``methods.students`` (default all of :data:`STUDENTS`), checked against the methods.

    A method evaluated with its own student (TT-RTC, TSS, RFD) needs that student trained;
    leaving some out (``'methods.students=[rfd]'``) saves their training in a study of one
    method.

    Example:
        >>> trained_students({"methods": {"students": ["rfd"], "alignment": ["rtc", "rfd"], "closed_loop": ["rfd"]}})
        ('rfd',)
        >>> trained_students({"methods": {"students": ["rfd"], "alignment": ["ttrtc"], "closed_loop": []}})
        Traceback (most recent call last):
        ...
        ValueError: methods.alignment evaluates ['ttrtc'], whose students methods.students=['rfd'] does not train; add them to methods.students
    """
    methods = cfg["methods"]
    kinds = tuple(methods.get("students") or STUDENTS)
    unknown = [k for k in kinds if k not in STUDENTS]
    if unknown:
        raise ValueError(f"methods.students has unknown students {unknown}; expected some of {list(STUDENTS)}")
    for section in ("alignment", "closed_loop", "latency"):
        used = methods.get(section) or []
        used = [used] if isinstance(used, str) else list(used)
        missing = [m for m in used if m in STUDENTS and m not in kinds]
        if missing:
            raise ValueError(f"methods.{section} evaluates {missing}, whose students methods.students={list(kinds)} "
                             "does not train; add them to methods.students")
    return kinds


#: The groups of stages :func:`submit_job` can run in the main process (``here=``).
GROUPS = ("demonstrations", "base_policy", "teacher_banks", "students", "resolver", "evaluation", "latency")


def _submitter(lanes: StageLanes, prefix: str, here: tuple[str, ...]) -> Callable[..., StageFuture]:
    """``submit(name, thunk, after, priority, group, units)``: into the lanes, or here for the groups of ``here``.

    ``units`` (the ranks sharding the stage keeps busy) lets spread lanes (``torchrun``)
    run the stage on one rank beside others (:class:`~.lanes.StageLanes`).
    """

    def submit(name: str, thunk: Callable[[], Any], after=(), priority: float = 0.0, group: str = "",
               units: int | None = None) -> StageFuture:
        if (group or name) in here and not (lanes.spread and units is not None):
            return lanes.run_here(prefix + name, thunk, after=after)
        return lanes.submit(prefix + name, thunk, after=after, priority=priority, units=units)

    return submit


def submit_training(lanes: StageLanes, store: StageStore, task: Task, cfg: Mapping, *, logger=None,
                    prefix: str = "", simulation_priority: float = 0.0, here: tuple[str, ...] = ()) -> JobFutures:
    """Submits stages (1)-(5): demonstrations, base policy, teacher banks, students and resolver.

    Arguments as :func:`submit_job`, which evaluates what this trains; a caller that only
    needs the trained models (the real-time recipe, ``recipes/run_realtime.py``) calls it
    alone and loads them with ``futures.models()`` (cached stages are read, missing ones run).

    Example::

        futures = submit_training(StageLanes(1), store, task, cfg)
        policies, resolver = futures.models()["policies"], futures.models()["resolver"]
    """
    unknown = sorted(set(here) - set(GROUPS))
    if unknown:
        raise ValueError(f"unknown stage groups {unknown} in here=; expected some of {list(GROUPS)}")
    trained_students(cfg)  # a method without its student: an error before any stage runs
    seed, H, s, N, progress = cfg["seed"], cfg["chunk"]["H"], cfg["chunk"]["s"], cfg["chunk"]["N"], cfg["progress"]
    sampling = dict(cfg.get("sampling") or {})

    submit = _submitter(lanes, prefix, here)
    # 1. Demonstrations from the task's scripted demonstrator.
    demos = submit("demonstrations", lambda: stage_demonstrations(
        store, task, episodes=cfg["demos"]["episodes"], num_envs=cfg["demos"]["num_envs"], seed=seed,
        progress=progress), priority=simulation_priority)
    # 2. The base policy ("VLA"): flow matching on (o_t, a_{t:t+H}); every training stage
    #    draws its batches with the same event-window weights (cfg.sampling).
    vla = submit("base_policy", lambda: stage_base_policy(
        store, task, demos.result(), {**cfg["base"], **sampling}, seed=seed, progress=progress, logger=logger),
        after=[demos], priority=2.0)
    # 3. Teacher banks: M chunks of the frozen VLA at every logged observation.
    banks_cfg = cfg["banks"]
    banks = submit("teacher_banks", lambda: stage_banks(
        store, task, demos.result(), vla.result(), rfd_samples=banks_cfg["rfd_samples"],
        resolver_samples=banks_cfg["resolver_samples"], resolver_observations=banks_cfg["resolver_observations"],
        num_steps=N, batch_size=banks_cfg["batch_size"], seed=seed, progress=progress),
        after=[demos, vla], priority=2.0)

    # 4. Students across delays 0..d_max: TT-RTC (demonstrated continuations), TSS (teacher
    #    samples at o+) and RFD (the teacher's flow field at o+).
    def student(kind: str):
        return lambda: stage_student(store, task, kind, demos.result(), vla.result(),
                                     None if kind == "ttrtc" else banks.result(), {**cfg["students"], **sampling},
                                     d_max=cfg["delays"]["train_max"], delay_law=cfg["delays"]["law"], seed=seed,
                                     progress=progress, logger=logger)

    students = {kind: submit(f"student_{kind}", student(kind), after=[demos, vla, banks],
                             priority=1.0 + int(kind == "rfd"), group="students")
                for kind in trained_students(cfg)}  # RFD (the longest) first
    # 5. The resolver: a diagonal Gaussian of the VLA's executed segment at o+.
    resolver = submit("resolver", lambda: stage_resolver(
        store, task, demos.result(), vla.result(), banks.result(), cfg["resolver"], s=s, seed=seed,
        progress=progress, logger=logger), after=[demos, vla, banks], priority=1.0)
    trained_f = [vla, *students.values(), resolver]
    loaded: dict = {}

    def models():
        """The trained policies and resolver, loaded once per process (workers load their own)."""
        if not loaded:
            policies = {"vla": load_policy(task, vla.result()),
                        **{k: load_policy(task, f.result()) for k, f in students.items()}}
            loaded.update(policies=policies, trained=[f.result() for f in trained_f],
                          resolver=load_resolver(task, resolver.result(), policies["vla"], s=s,
                                                 hidden=cfg["resolver"]["hidden"]))
        return loaded

    return JobFutures(demos=demos, vla=vla, banks=banks, students=students, resolver=resolver, models=models)


def submit_job(lanes: StageLanes, store: StageStore, task: Task, cfg: Mapping, *, logger=None,
               prefix: str = "", simulation_priority: float = 0.0, here: tuple[str, ...] = ()) -> JobFutures:
    """Submits the job's stages for ``task`` into ``lanes`` (caching in ``store``) and returns their futures.

    ``prefix`` names the stages' lane logs (several tasks in one lanes object). Training
    stages run first among ready stages (RFD, the longest, before the other students);
    ``simulation_priority`` orders the evaluation stages against other jobs' stages.
    ``here`` lists groups of :data:`GROUPS` that run in this process instead of a worker
    (:meth:`~.lanes.StageLanes.run_here`; ``"evaluation"`` is alignment and closed loop),
    waiting for their inputs: the embedded job keeps its batched-inference stages on this
    process's two threads, where they are faster than in two one-thread workers
    (``docs/main_job.md``). ``chunk.N`` (Euler steps) reaches every sampler: the teacher
    banks, every proposer of the alignment, closed-loop and latency stages, and the VLA's
    rollouts and support banks of the alignment; each records it in its settings.

    Example:
        >>> import tempfile
        >>> from rfd_torchrl.tasks.embedded import embedded_task
        >>> from rfd_torchrl.pipeline.lanes import StageLanes
        >>> cfg = {"seed": 0, "progress": False, "chunk": {"H": 10, "s": 5, "N": 2}, "sampling": {},
        ...        "demos": {"episodes": 4, "num_envs": 4}, "base": {"steps": 2, "batch_size": 8},
        ...        "banks": {"rfd_samples": 2, "resolver_samples": 4, "resolver_observations": 8, "batch_size": 64},
        ...        "students": {"steps": 2, "batch_size": 8}, "delays": {"train_max": 3, "law": "uniform"},
        ...        "resolver": {"steps": 2, "batch_size": 8, "hidden": [8]},
        ...        "alignment": {"delays": [3], "states": 2, "rollout_states": 2, "samples": 4, "k": 2},
        ...        "closed_loop": {"delays": [3], "episodes": 2, "K": 2, "pr_every_delay": []},
        ...        "methods": {"alignment": ["rfd"], "closed_loop": ["rfd"], "latency": "rfd"},
        ...        "latency": {"ks": [1], "repeats": 1, "warmup": 0}}
        >>> task = embedded_task({"events": False}, {"width": 8, "depth": 1, "patch": 5}, horizon=10)
        >>> store = StageStore(tempfile.mkdtemp(), log=lambda msg: None)
        >>> job = submit_job(StageLanes(1), store, task, cfg)
        >>> sorted(job.results()["closed_loop"])
        [('rfd', 3, 1), ('rfd', 3, 2), ('sync', 0, 1)]
    """
    job = submit_training(lanes, store, task, cfg, logger=logger, prefix=prefix,
                          simulation_priority=simulation_priority, here=here)
    seed, H, s, N, progress = cfg["seed"], cfg["chunk"]["H"], cfg["chunk"]["s"], cfg["chunk"]["N"], cfg["progress"]
    demos, models = job.demos, job.models
    trained_f = [job.vla, *job.students.values(), job.resolver]

    submit = _submitter(lanes, prefix, here)
    # 6. Distribution alignment at o+: support precision / recall per state.
    align = cfg["alignment"]
    for split in ("demo", "rollout"):
        for d in align["delays"]:
            job.alignment[(split, d)] = submit(f"alignment_{split}_d{d}", lambda split=split, d=d: stage_alignment(
                store, task, models()["policies"], models()["trained"], demos.result(), split=split, delay=d,
                methods=cfg["methods"]["alignment"],
                num_states=align["states"] if split == "demo" else align["rollout_states"],
                num_samples=align["samples"], k=align["k"], s=s, horizon=H, num_steps=N, seed=seed,
                progress=progress),
                after=[demos, *trained_f], priority=simulation_priority, group="evaluation",
                units=2 + len(cfg["methods"]["alignment"]))  # the VLA's two banks and each method's proposals
    # 7. Closed-loop success versus delay: each method with K = 1 and with K proposals + PR,
    #    and the baselines (docs/baselines.md) where RFD+PR runs; A2C2's needing its head, trained first.
    loop = cfg["closed_loop"]
    a2c2_cfg = dict(cfg.get("a2c2") or {})
    if any(BASELINES[m][1] == "a2c2" for m in baselines(cfg)):
        job.a2c2 = submit("a2c2", lambda: stage_a2c2(
            store, task, demos.result(), job.vla.result(), a2c2_cfg, s=s, d_max=cfg["delays"]["train_max"],
            num_steps=N, seed=seed, progress=progress, logger=logger), after=[demos, job.vla], priority=1.0,
            group="students")
    head: dict = {}

    def correction(method: str):
        """A2C2's head and the stage it comes from, for an A2C2 baseline (loaded once per process)."""
        if method not in BASELINES or BASELINES[method][1] != "a2c2":
            return None, []
        if not head:
            head["head"] = load_a2c2(job.a2c2.result(), hidden=a2c2_cfg["hidden"])
        return head["head"], [job.a2c2.result()]

    waves = wave_count(loop["episodes"], task.max_envs)
    for method, d, K in closed_loop_conditions(cfg):
        uses_head = method in BASELINES and BASELINES[method][1] == "a2c2"
        job.closed_loop[(method, d, K)] = submit(
            f"closed_loop_{method}_d{d}_K{K}", lambda method=method, d=d, K=K: stage_closed_loop(
                store, task, models()["policies"], None if method == "sync" else models()["resolver"],
                models()["trained"] + correction(method)[1], method=method, delay=d, num_samples=K,
                episodes=loop["episodes"], s=s, horizon=H, num_steps=N, seed=seed, progress=progress,
                correction=correction(method)[0], correction_key=a2c2_cfg.get("observation_key") if uses_head else None,
                bid={"decay": cfg["bid"]["decay"]} if method in ("bid", "bid_rfd") else None),
            after=trained_f + ([job.a2c2] if uses_head else []), priority=simulation_priority, group="evaluation",
            units=waves)
    # 8. Latency of proposal (K = 1 .. 32) and of resolution (after everything else: a quiet machine).
    lat = cfg["latency"]
    job.latency = submit("latency", lambda: stage_latency(
        store, task, models()["policies"], models()["resolver"], models()["trained"], demos.result(),
        method=cfg["methods"]["latency"], ks=lat["ks"], delay=max(loop["delays"]), s=s, horizon=H, num_steps=N,
        repeats=lat["repeats"], warmup=lat["warmup"], seed=seed),
        after=[demos, *trained_f, *job.alignment.values(), *job.closed_loop.values()], priority=-10.0,
        units=len(lat["ks"]) + 1)  # a proposal at each K and the resolution
    return job

