"""A plan before a run: each stage's work from the config alone, and its time from measured per-call costs.

``python recipes/rfd_pr_libero.py plan=true`` (any recipe) prints, without running a stage,
building a simulator or loading a weight, the stages the config would run
(:func:`~rfd_torchrl.pipeline.job.submit_job`'s graph: the same conditions,
:func:`~rfd_torchrl.pipeline.job.closed_loop_conditions`), what each one does (training
updates, bank samples, alignment states, closed-loop episodes, control steps and
handoffs) and an estimate of its time on ``plan_ranks`` ranks (``torchrun``), from per-call
costs (:class:`CallCosts`: a tier's measured defaults, or ``plan_costs=<file>``).

The time model, per stage (upper bounds: every episode runs ``max_steps`` control steps,
and a handoff's proposals cost one observation's proposals, with no gain from batching
the envs of a wave):

* training (base policy, students, resolver, A2C2's head): ``updates x batch`` examples at
  the per-example update cost (an RFD update at its own cost), data-parallel over the
  ranks (``docs/scale.md``); the resolver encodes each bank observation once; A2C2's
  batches sample one VLA chunk per example;
* teacher banks: one ``rfd_samples`` sampling per demonstration frame and one
  ``resolver_samples`` sampling per resolver observation, split over the ranks;
* alignment: per state, the VLA's support and query banks and each method's proposals,
  ``samples`` chunks each, the samplers shared out among the ranks (the busiest runs
  ``ceil(samplers / ranks)``); rollout states also play their rollouts, on rank 0;
* closed loop: ``episodes x max_steps`` control steps (split over ``eval_workers``
  simulator processes), one reset per episode, a handoff every ``s`` steps costing a
  ``K``-proposal sampling plus a resolution when ``K > 1``; the waves of ``max_envs``
  episodes are sharded over the ranks, so a rank's share is ``ceil(waves / ranks) / waves``;
* an alignment or closed-loop stage with fewer samplers or waves than ranks is *spread*
  instead (:class:`~rfd_torchrl.pipeline.lanes.StageLanes`): it runs whole on one rank,
  beside the other spread stages;
* latency: ``warmup + repeats`` proposals at each ``K`` and as many resolutions, the
  measurements shared out among the ranks (measurement ``i`` on rank ``i mod ranks``).

The total adds the stages one after another, except the spread evaluation stages, which
take ``max(sum / ranks, longest)`` together (``workers`` lanes may overlap more).

Example:
    >>> costs = CallCosts(propose_s={1: 0.01, 32: 0.1}, resolve_s=0.005, update_s=0.001, rfd_update_s=0.002,
    ...                   sim_step_s=0.005, reset_s=0.2, device="cpu", source="example")
    >>> round(costs.propose(16), 4)   # linear between the measured K
    0.0535
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

from rfd_torchrl.pipeline.methods import BASELINES

__all__ = ["CallCosts", "TaskWork", "PlannedStage", "plan_stages", "total_seconds", "format_plan",
           "LIBERO_SMOLVLA_CPU", "TOTAL"]

#: The label of a plan's total row.
TOTAL = "total (one after another; spread stages side by side)"


@dataclass(frozen=True)
class CallCosts:
    """Seconds per call of what the stages repeat: the time model of a plan (:func:`plan_stages`).

    Attributes:
        propose_s: ``{K: seconds}``: one handoff's ``K`` proposals for one observation
            (encode, ``chunk.N`` Euler steps); other ``K`` are interpolated linearly
            (extrapolated from the two largest).
        resolve_s: one resolution of ``K`` proposals (encode ``o+``, score).
        update_s: one flow-matching training update, per example of the batch.
        rfd_update_s: one RFD training update, per example (teacher at ``o+`` plus student).
        sim_step_s: one control step of one env in one process.
        reset_s: one env reset (building a simulator amortised over its episodes).
        device: where the policy costs were measured (``"cpu"``, ``"cuda"``, the GPU's name).
        source: the measurement they come from (a command, a file, a ledger entry).

    Example:
        >>> CallCosts(propose_s={1: 0.02}, resolve_s=0.01, update_s=0.001, rfd_update_s=0.002, sim_step_s=0.01,
        ...           reset_s=0.3, device="cpu", source="example").propose(8)
        0.02
    """

    propose_s: Mapping[int, float]
    resolve_s: float
    update_s: float
    rfd_update_s: float
    sim_step_s: float
    reset_s: float
    device: str
    source: str

    def __post_init__(self):
        if not self.propose_s:
            raise ValueError("propose_s needs at least one measured K")
        bad = {k: v for k, v in self.propose_s.items() if int(k) < 1 or not float(v) >= 0}
        if bad:
            raise ValueError(f"propose_s needs K >= 1 and seconds >= 0, got {bad}")
        for name in ("resolve_s", "update_s", "rfd_update_s", "sim_step_s", "reset_s"):
            if not float(getattr(self, name)) >= 0:
                raise ValueError(f"{name} must be seconds >= 0, got {getattr(self, name)!r}")

    def propose(self, K: int) -> float:
        """Seconds of one observation's ``K`` proposals (linear in ``K`` between measured points)."""
        points = sorted((int(k), float(v)) for k, v in self.propose_s.items())
        if len(points) == 1:
            return points[0][1]
        i = next((j for j in range(len(points) - 1) if K <= points[j + 1][0]), len(points) - 2)
        (k0, v0), (k1, v1) = points[i], points[i + 1]
        return max(0.0, v0 + (v1 - v0) * (K - k0) / (k1 - k0))

    @classmethod
    def from_file(cls, path: str | Path, *, sim_step_s: float | None = None, reset_s: float | None = None,
                  default: "CallCosts | None" = None) -> "CallCosts":
        """Costs from a JSON file: this class's fields, or the output of ``benchmarks/bench_smolvla.py``.

        A ``bench_smolvla`` file (``outputs/bench/bench_smolvla_full.json``, e.g. from
        ``--full --device cuda``) holds the policy's costs only: the simulator's come from
        ``sim_step_s`` / ``reset_s`` or else from ``default`` (the tier's).

        Example:
            >>> import tempfile
            >>> p = Path(tempfile.mkdtemp()) / "costs.json"
            >>> _ = p.write_text(json.dumps({"propose_s": {"1": 0.02}, "resolve_s": 0.01, "update_s": 0.001,
            ...     "rfd_update_s": 0.002, "sim_step_s": 0.01, "reset_s": 0.3, "device": "cpu", "source": "mine"}))
            >>> CallCosts.from_file(p).propose_s
            {1: 0.02}
        """
        data = json.loads(Path(path).read_text())
        if "times" not in data:  # this class's own fields
            unknown = sorted(set(data) - set(cls.__dataclass_fields__))
            if unknown:
                raise ValueError(f"{str(path)!r}: unknown cost fields {unknown}; expected {sorted(cls.__dataclass_fields__)}")
            return cls(**{**data, "propose_s": {int(k): float(v) for k, v in data["propose_s"].items()}})
        times, batch = data["times"], data.get("train_batch")
        if batch is None:
            raise ValueError(f"{str(path)!r} has no 'train_batch' (written by bench_smolvla.py since 2026-12-25): "
                             "rerun the benchmark")
        sim = sim_step_s if sim_step_s is not None else (None if default is None else default.sim_step_s)
        reset = reset_s if reset_s is not None else (None if default is None else default.reset_s)
        if sim is None or reset is None:
            raise ValueError(f"{str(path)!r} holds the policy's costs only: give sim_step_s and reset_s")
        resolve = next(v for k, v in times.items() if k.startswith("resolve K="))
        return cls(propose_s={int(k.split("=")[1]): v["mean_ms"] / 1e3 for k, v in times.items()
                              if k.startswith("plain K=")},
                   resolve_s=resolve["mean_ms"] / 1e3, update_s=times["flow-matching step"]["mean_ms"] / 1e3 / batch,
                   rfd_update_s=times["rfd step"]["mean_ms"] / 1e3 / batch, sim_step_s=float(sim),
                   reset_s=float(reset), device=str(data.get("versions", {}).get("device", "unknown")),
                   source=f"{path} ({data.get('model', 'bench_smolvla')})")


#: Full-size SmolVLA (``smolvla_base`` architecture) and LIBERO on this project's 2-core CPU VM:
#: ``python benchmarks/bench_smolvla.py --full`` and the simulator timings of ``docs/libero.md``
#: (both cameras at 256 pixels; a soft reset with LIBERO's settle steps).
LIBERO_SMOLVLA_CPU = CallCosts(propose_s={1: 3.75, 32: 21.9}, resolve_s=3.1, update_s=3.8, rfd_update_s=7.2,
                               sim_step_s=0.32, reset_s=3.0, device="cpu (2 cores, no GPU)",
                               source="bench_smolvla.py --full and docs/libero.md's simulator timings, this VM")


@dataclass(frozen=True)
class TaskWork:
    """What a plan needs to know of one task, from the config alone (no simulator, no weights).

    Attributes:
        cfg: the task's job config (the recipe's, with the task's overrides merged).
        max_steps: an episode's control steps at most, averaged over the evaluated episodes
            (LIBERO: per suite).
        max_envs: envs per evaluation wave (``None``: one wave of all episodes).
        frames: demonstration frames at most (the RFD teacher bank's observations; scripted
            episodes end early); ``None``: known only once the data is loaded.
        simulated_demos: the demonstrations are simulated (a scripted demonstrator), not loaded.
        trained_base: the base policy is trained (not a released checkpoint).
        costs: the tier's per-call costs (``None``: none measured; ``plan_costs=`` gives them).

    Example:
        >>> TaskWork(cfg={}, max_steps=200, max_envs=16, frames=12800).simulated_demos
        True
    """

    cfg: Mapping
    max_steps: float
    max_envs: int | None
    frames: int | None
    simulated_demos: bool = True
    trained_base: bool = True
    costs: CallCosts | None = None


@dataclass
class PlannedStage:
    """One stage of a plan: its name, its work in words and numbers, where it runs, its seconds per rank count.

    ``seconds`` maps a number of ranks to the estimate (``None``: no cost measured for it);
    ``shards`` is how many ranks sharding the stage keeps busy (its waves or samplers), given
    for the evaluation stages that more ranks than that run whole, side by side (spread).

    Example:
        >>> PlannedStage("latency", "2 K x 23 calls", "rank 0", {1: 3.0}).seconds[1]
        3.0
    """

    name: str
    work: str
    where: str
    seconds: dict[int, float | None] = field(default_factory=dict)
    units: dict[str, float] = field(default_factory=dict)
    shards: int | None = None

    def spread(self, ranks: int) -> bool:
        """Whether on ``ranks`` ranks the stage runs whole on one rank, beside others (fewer shards than ranks)."""
        return self.shards is not None and self.shards < ranks


def _n(x: float) -> str:
    return f"{x:,.0f}"


def plan_stages(work: TaskWork, *, ranks: Sequence[int] = (1,), eval_workers: int = 1,
                costs: CallCosts | None = None) -> list[PlannedStage]:
    """The stages ``submit_job`` runs for ``work.cfg``, with their work and estimated seconds on each of ``ranks``.

    ``costs`` (default ``work.costs``) prices the calls (the module's time model);
    without costs the seconds are ``None``.

    Example:
        >>> cfg = {"chunk": {"H": 10, "s": 5, "N": 2}, "demos": {"episodes": 4, "num_envs": 4},
        ...        "base": {"steps": 10, "batch_size": 8}, "banks": {"rfd_samples": 2, "resolver_samples": 4,
        ...        "resolver_observations": 8, "batch_size": 64}, "students": {"steps": 10, "batch_size": 8},
        ...        "delays": {"train_max": 3}, "resolver": {"steps": 10, "batch_size": 8},
        ...        "alignment": {"delays": [3], "states": 2, "rollout_states": 2, "samples": 4, "k": 2},
        ...        "closed_loop": {"delays": [3], "episodes": 2, "K": 2, "pr_every_delay": []},
        ...        "methods": {"alignment": ["rfd"], "closed_loop": ["rfd"], "latency": "rfd", "students": ["rfd"]},
        ...        "latency": {"ks": [1], "repeats": 1, "warmup": 0}}
        >>> [s.name for s in plan_stages(TaskWork(cfg, max_steps=20, max_envs=None, frames=80))]  # doctest: +NORMALIZE_WHITESPACE
        ['demonstrations', 'base_policy', 'teacher_banks', 'student_rfd', 'resolver', 'alignment_demo_d3',
         'alignment_rollout_d3', 'closed_loop_sync_d0_K1', 'closed_loop_rfd_d3_K1', 'closed_loop_rfd_d3_K2', 'latency']
    """
    from rfd_torchrl.eval.waves import wave_count
    from rfd_torchrl.pipeline.job import baselines, closed_loop_conditions, trained_students

    cfg, costs = work.cfg, costs if costs is not None else work.costs
    ranks = list(ranks)
    if not ranks or not all(isinstance(r, int) and not isinstance(r, bool) and r >= 1 for r in ranks):
        raise ValueError(f"plan_ranks must be a list of rank counts >= 1, got {ranks!r}")
    s = int(cfg["chunk"]["s"])
    out: list[PlannedStage] = []

    def add(name, text, where, seconds_fn, shards=None, **units):
        def secs(r):  # a spread stage (fewer shards than ranks) runs whole on one rank
            return float(seconds_fn(costs, 1 if shards is not None and shards < r else r))

        out.append(PlannedStage(name, text, where, {r: (None if costs is None or seconds_fn is None else secs(r))
                                                    for r in ranks}, units, shards))

    if work.simulated_demos:
        eps = int(cfg["demos"]["episodes"])
        steps = eps * work.max_steps
        add("demonstrations", f"{_n(eps)} scripted episodes, <= {_n(steps)} control steps", "rank 0",
            lambda c, r: steps * c.sim_step_s + eps * c.reset_s, episodes=eps, steps=steps)
    else:
        add("demonstrations", "load the dataset", "rank 0", None)
    if work.trained_base:
        b = cfg["base"]
        ex = int(b["steps"]) * int(b["batch_size"])
        add("base_policy", f"{_n(b['steps'])} updates x {b['batch_size']}", "data-parallel",
            lambda c, r: ex * c.update_s / r, updates=int(b["steps"]), examples=ex)
    else:
        add("base_policy", "the released checkpoint (no training)", "rank 0", lambda c, r: 0.0)
    banks = cfg["banks"]
    resolver_obs = int(banks["resolver_observations"])
    if work.frames is not None:
        frames = int(work.frames)
        add("teacher_banks", f"<= {_n(frames)} frames x {banks['rfd_samples']} samples (RFD) + {_n(resolver_obs)} "
            f"observations x {banks['resolver_samples']} (resolver)", "data-parallel",
            lambda c, r: (frames * c.propose(int(banks["rfd_samples"]))
                          + resolver_obs * c.propose(int(banks["resolver_samples"]))) / r,
            samplings=frames + resolver_obs)
    else:
        add("teacher_banks", f"every dataset frame x {banks['rfd_samples']} samples (RFD; frames unknown before "
            f"loading: not in the time) + {_n(resolver_obs)} observations x {banks['resolver_samples']} (resolver)",
            "data-parallel", lambda c, r: resolver_obs * c.propose(int(banks["resolver_samples"])) / r,
            samplings=resolver_obs)
    st = cfg["students"]
    ex = int(st["steps"]) * int(st["batch_size"])
    for kind in trained_students(cfg):
        add(f"student_{kind}", f"{_n(st['steps'])} updates x {st['batch_size']}", "data-parallel",
            lambda c, r, kind=kind: ex * (c.rfd_update_s if kind == "rfd" else c.update_s) / r,
            updates=int(st["steps"]), examples=ex)
    res = cfg["resolver"]
    add("resolver", f"{_n(resolver_obs)} encodes, {_n(res['steps'])} updates x {res['batch_size']} of a small head",
        "data-parallel", lambda c, r: resolver_obs * c.resolve_s / r, updates=int(res["steps"]))
    if any(BASELINES[m][1] == "a2c2" for m in baselines(cfg)):
        a2 = cfg["a2c2"]
        ex2 = int(a2["steps"]) * int(a2["batch_size"])
        add("a2c2", f"{_n(a2['steps'])} updates x {a2['batch_size']}, one VLA chunk per example", "data-parallel",
            lambda c, r: ex2 * c.propose(1) / r, updates=int(a2["steps"]), examples=ex2)
    al = cfg["alignment"]
    n_methods = len(cfg["methods"]["alignment"])
    for split in ("demo", "rollout"):
        states = int(al["states"] if split == "demo" else al["rollout_states"])
        for d in al["delays"]:
            calls = states * (2 + n_methods)
            rollout = split == "rollout"
            text = (f"{_n(states)} states x ({n_methods} methods + 2 VLA banks) x {al['samples']} samples"
                    + (f", from rollouts ({_n(states * s)} steps)" if rollout else ""))
            samplers = 2 + n_methods  # sampler i on rank i mod r: the busiest rank runs ceil(samplers / r)
            add(f"alignment_{split}_d{d}", text, "samplers over ranks (or spread)",
                lambda c, r, states=states, rollout=rollout, samplers=samplers: (
                    states * math.ceil(samplers / r) * c.propose(int(al["samples"]))
                    + (states * (s * c.sim_step_s + c.propose(1)) if rollout else 0.0)), shards=samplers,
                samplings=calls)
    loop = cfg["closed_loop"]
    E = int(loop["episodes"])
    waves = wave_count(E, work.max_envs)
    steps = E * work.max_steps
    handoffs = steps / s
    workers = max(1, int(eval_workers))
    for method, d, K in closed_loop_conditions(cfg):
        resolve = K > 1 and BASELINES.get(method, ("", ""))[1] != "bid"  # BID selects by coherence, no resolver

        def secs(c, r, K=K, resolve=resolve):
            whole = handoffs * (c.propose(K) + (c.resolve_s if resolve else 0.0)) + (
                steps * c.sim_step_s + E * c.reset_s) / workers
            return whole * math.ceil(waves / r) / waves

        add(f"closed_loop_{method}_d{d}_K{K}",
            f"{_n(E)} episodes in {waves} wave{'s' * (waves > 1)}, <= {_n(steps)} steps, ~{_n(handoffs)} handoffs",
            "waves over ranks (or spread)", secs, shards=waves, episodes=E, steps=steps, handoffs=handoffs,
            waves=waves)
    lat = cfg["latency"]
    calls = int(lat["repeats"]) + int(lat["warmup"])
    def latency(c, r):  # measurement i on rank i mod r: the busiest rank's share
        measured = [calls * c.propose(int(k)) for k in lat["ks"]] + [calls * c.resolve_s]
        return max(sum(measured[i::r]) for i in range(min(r, len(measured))))

    add("latency", f"{calls} calls at K = {', '.join(map(str, lat['ks']))} and {calls} resolutions",
        "measurements over ranks", latency)
    return out


def total_seconds(stages: Sequence[PlannedStage], ranks: int) -> float | None:
    """A plan's total on ``ranks`` ranks: the stages one after another, the spread ones side by side (module doc).

    ``None`` when no stage has a time; stages without one are left out (the total is then a lower bound).

    Example:
        >>> loops = [PlannedStage(f"loop{i}", "", "", {2: 10.0}, shards=1) for i in range(3)]
        >>> total_seconds([PlannedStage("train", "", "", {2: 5.0})] + loops, 2)   # 5 + max(30 / 2, 10)
        20.0
    """
    known = [st for st in stages if st.seconds.get(ranks) is not None]
    if not known:
        return None
    spread = [st.seconds[ranks] for st in known if st.spread(ranks)]
    rest = sum(st.seconds[ranks] for st in known if not st.spread(ranks))
    return rest + (max(sum(spread) / ranks, max(spread)) if spread else 0.0)


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:,.1f} h"


def format_plan(name: str, stages: Sequence[PlannedStage], *, ranks: Sequence[int], costs: CallCosts | None) -> str:
    """A markdown table of :func:`plan_stages`' output: one row per stage, one time column per rank count, a total.

    Example:
        >>> print(format_plan("toy", [PlannedStage("latency", "3 calls", "rank 0", {1: 4.0})], ranks=[1], costs=None))
        ... # doctest: +ELLIPSIS
        ### toy: 1 stage
        <BLANKLINE>
        | stage | work | runs | 1 rank |
        |---|---|---|---|
        | latency | 3 calls | rank 0 | 4 s |
        | **total (one after another; spread stages side by side)** | | | **4 s** |
        <BLANKLINE>
        No per-call costs: ...
    """
    ranks = list(ranks)
    head = " | ".join(f"{r} rank{'s' * (r > 1)}" for r in ranks)
    lines = [f"### {name}: {len(stages)} stage{'s' * (len(stages) > 1)}", "",
             f"| stage | work | runs | {head} |", "|---|---|---|" + "---|" * len(ranks)]
    for st in stages:
        lines.append(f"| {st.name} | {st.work} | {st.where} | "
                     + " | ".join(_duration(st.seconds.get(r)) + " spread" * st.spread(r) for r in ranks) + " |")
    totals = []
    for r in ranks:
        total = total_seconds(stages, r)
        partial = any(st.seconds.get(r) is None for st in stages)
        totals.append("-" if total is None else ("> " if partial else "") + _duration(total))
    lines.append(f"| **{TOTAL}** | | | " + " | ".join(f"**{t}**" for t in totals) + " |")
    lines.append("")
    if costs is None:
        lines.append("No per-call costs: give `plan_costs=<file>` (a JSON of `CallCosts` fields, or the output of "
                     "`benchmarks/bench_smolvla.py`) for the times.")
    else:
        props = ", ".join(f"K={k} {v * 1e3:,.0f} ms" for k, v in sorted(costs.propose_s.items()))
        lines.append(f"Per-call costs ({costs.device}; {costs.source}): proposals {props}, resolve "
                     f"{costs.resolve_s * 1e3:,.0f} ms, update {costs.update_s * 1e3:,.1f} ms / example (RFD "
                     f"{costs.rfd_update_s * 1e3:,.1f}), control step {costs.sim_step_s * 1e3:,.1f} ms, reset "
                     f"{costs.reset_s:,.2f} s. Upper bounds: every episode runs its max_steps and a handoff's "
                     "proposals cost one observation's (no batching gain).")
    return "\n".join(lines)
