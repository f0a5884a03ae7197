"""The stages of the main job, each cached in a :class:`~rfd_torchrl.pipeline.store.StageStore`.

The order follows the paper: (1) demonstrations, (2) base policy ("VLA"), (3) teacher
banks, (4) TT-RTC / TSS / RFD students, (5) resolver, (6) distribution alignment,
(7) closed-loop success, (8) latency; and A2C2's correction head (:func:`stage_a2c2`) for the
baselines that use it. Every stage takes a :class:`Task` (any env and
policy), its settings and its upstream stages, writes its outputs atomically into its
own folder and returns the :class:`Stage`; ``load_*`` functions read them back.

The training stages (2, 4, 5) train with TorchRL's trainer and checkpoint into their
folder's ``checkpoints/`` every ``checkpoint_every`` steps: a stage killed midway
resumes from its last checkpoint to the weights of an uninterrupted run. Under
``torchrun`` they are data-parallel (every rank trains, rank 0 writes; see
:mod:`rfd_torchrl.utils.distributed`), the closed-loop stages (7) share their waves of
episodes (:func:`stage_closed_loop`), the alignment stages (6) their samplers
(:func:`stage_alignment`) and the latency stage (8) its measurements among the ranks
(or a stage runs on one rank beside others: the recipes' spread stages,
:class:`~rfd_torchrl.pipeline.lanes.StageLanes`), and the other stages run on rank 0
while the others wait (:meth:`StageStore.run`).

A stage's outputs are a function of its settings and inputs only: the store runs each
stage with the global torch generators seeded from the stage's own key
(:meth:`StageStore.run`), and the stages that draw noise at evaluation time (rollouts,
proposals, VLA banks) draw it from their own ``torch.Generator`` seeded with
:func:`~rfd_torchrl.pipeline.store.derive_seed` of the stage's seed and name. The
computations themselves live in :mod:`rfd_torchrl.eval` (closed loop, alignment,
latency) and :mod:`.training`; this module wires them to the cache.
"""
from __future__ import annotations

import functools
import shutil
import time
from pathlib import Path
from typing import Mapping, Sequence

import torch
from tensordict import TensorDict

from rfd_torchrl import keys
from rfd_torchrl.data.demos import Demonstrations, record_demonstrations
from rfd_torchrl.data.teacher_bank import TeacherBank
from rfd_torchrl.delays import DelayDistribution
from rfd_torchrl.eval.alignment import demonstration_states, rollout_states, summarize_support, support_alignment
from rfd_torchrl.eval.closed_loop import evaluate
from rfd_torchrl.eval.latency import measure_latency
from rfd_torchrl.models.interface import FlowPolicy
from rfd_torchrl.modules import CorrectionHead, Resolver
from rfd_torchrl.utils.distributed import gather_objects, is_main, rank0_value, world
from rfd_torchrl.utils.io import atomic_save
from rfd_torchrl.pipeline.methods import BASELINES, make_actor, make_method_actor, make_proposer
from rfd_torchrl.pipeline.store import Stage, StageStore, derive_seed
from rfd_torchrl.tasks.base import Task
from rfd_torchrl.training.fit import TrainSettings, fit_base_policy, fit_resolver, fit_student

__all__ = [
    "stage_demonstrations", "load_demonstrations",
    "stage_base_policy", "stage_student", "load_policy",
    "stage_banks", "load_bank",
    "stage_resolver", "load_resolver",
    "stage_a2c2", "load_a2c2",
    "stage_alignment", "stage_closed_loop", "stage_latency",
]

#: The keys of the ``a2c2`` section (:func:`stage_a2c2`).
A2C2_KEYS = ("steps", "batch_size", "lr", "hidden", "warmup_steps", "weight_decay", "grad_clip", "observation_key")


#: Resolver settings that are not :class:`TrainSettings` fields: read by :func:`stage_resolver` itself.
RESOLVER_KEYS = ("hidden", "validate_every")
#: The folder of a training stage's TorchRL checkpoints (removed once the stage's outputs are written).
CHECKPOINTS = "checkpoints"


def _save_trained(path: Path, file: str, state: dict) -> None:
    """A training stage's result: written by rank 0 only (data-parallel ranks hold the same weights)."""
    if is_main():
        atomic_save(path / file, state)
        shutil.rmtree(path / CHECKPOINTS, ignore_errors=True)


def _world_summary() -> dict:
    """The ranks a training stage ran on (every rank draws the global batch from the stage's seed)."""
    w = world()
    return {"world_size": w.size} if w.distributed else {}


def _settings(cfg: Mapping, section: str, consumed: Sequence[str] = ()) -> TrainSettings:
    """``cfg`` as :class:`TrainSettings`; a key that is neither a field nor in ``consumed`` (read by the stage
    itself, e.g. the resolver's ``hidden``) is an error naming it and the config ``section``.

    Example:
        >>> _settings({"steps": 5, "hidden": [8]}, "resolver", consumed=("hidden",)).steps
        5
        >>> _settings({"stepz": 5}, "students")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: unknown training setting 'stepz' in students: expected one of ['batch_size', ...]; check its spelling
    """
    fields = TrainSettings.__dataclass_fields__
    for key in cfg:
        if key not in fields and key not in consumed:
            raise ValueError(f"unknown training setting {key!r} in {section}: expected one of "
                             f"{sorted([*fields, *consumed])}; check its spelling")
    return TrainSettings(**{k: v for k, v in dict(cfg).items() if k in fields})


def _generator(policy: FlowPolicy, seed: int, *labels) -> torch.Generator:
    """A generator on ``policy``'s device seeded with ``derive_seed(seed, *labels)``."""
    return torch.Generator(device=policy.action_loc.device).manual_seed(derive_seed(seed, *labels))


# (1) ---------------------------------------------------------------------------------
def stage_demonstrations(store: StageStore, task: Task, *, episodes: int | None, num_envs: int, seed: int,
                         successful_only: bool = True, progress: bool = True) -> Stage:
    """Records ``episodes`` scripted demonstrations (successful ones only, by default).

    A task with recorded data (``task.load_demos``, e.g. a RoboMimic file or a LeRobot
    dataset) loads its first ``episodes`` instead (``None``: all of them); their success
    rate is reported as 1 (the data is taken as given).
    """

    extra = ["success"] + ([task.event_key] if task.event_key is not None else [])

    def run(path: Path) -> dict:
        if task.load_demos is not None:  # recorded data (e.g. a RoboMimic file): taken as it is
            loaded = task.load_demos(episodes)
            if episodes is not None and loaded.num_episodes < episodes:
                raise RuntimeError(f"the task's data has {loaded.num_episodes} episodes; {episodes} requested")
            loaded.save(path / "demos")
            return {"episodes": loaded.num_episodes, "steps": loaded.num_steps,
                    "mean_length": float(loaded.lengths.float().mean()), "demonstrator_success_rate": 1.0,
                    "seed": seed}
        env = task.make_env(num_envs, seed)
        demo = task.make_demonstrator(env, seed)
        want = episodes if not successful_only else int(episodes * 1.25) + num_envs
        demos = record_demonstrations(env, demo, want, max_steps=task.max_steps, extra_keys=extra, seed=seed,
                                      progress=progress, action_key=task.action_key)
        success = torch.stack([demos.episode(e)["success"].any() for e in range(demos.num_episodes)])
        keep = [e for e in range(demos.num_episodes) if (bool(success[e]) or not successful_only)][:episodes]
        if len(keep) < episodes:
            raise RuntimeError(f"only {len(keep)} successful demonstrations out of {demos.num_episodes}; need {episodes}")
        kept = Demonstrations.from_episodes([demos.episode(e).clone() for e in keep], action_key=task.action_key,
                                            metadata={**demos.metadata, "successful_only": successful_only})
        kept.save(path / "demos")
        return {"episodes": kept.num_episodes, "steps": kept.num_steps, "mean_length": float(kept.lengths.float().mean()),
                "demonstrator_success_rate": float(success.float().mean()), "seed": seed}

    return store.run("demonstrations", {"task": task.settings, "episodes": episodes, "num_envs": num_envs, "seed": seed,
                                        "successful_only": successful_only, "recorded": [str(k) for k in extra]}, run)


def load_demonstrations(stage: Stage) -> Demonstrations:
    """The demonstrations written by :func:`stage_demonstrations`."""
    return Demonstrations.load(stage.path / "demos")


# (2), (4) ----------------------------------------------------------------------------------
def load_policy(task: Task, stage: Stage) -> FlowPolicy:
    """A policy of ``task`` with the weights saved by a training stage (eval mode, no gradients).

    The base-policy stage of a task with a released checkpoint (``task.pretrained``) saved
    no weights: its policy is ``task.make_policy()`` itself.
    """
    policy = task.make_policy()
    if not stage.summary.get("pretrained"):
        policy.load_state_dict(torch.load(stage.path / "policy.pt", weights_only=True))
    policy.requires_grad_(False)
    return policy.eval()


def stage_base_policy(store: StageStore, task: Task, demos: Stage, cfg: Mapping, *, seed: int, progress: bool = True,
                      logger=None) -> Stage:
    """Flow matching of the base policy (the "VLA") on the demonstrations.

    For a task whose VLA is a released checkpoint (``task.pretrained``, e.g. SmolVLA's
    LIBERO checkpoint) nothing is trained: the stage records the checkpoint's name, and
    :func:`load_policy` returns ``task.make_policy()``.
    """
    if task.pretrained:
        return store.run("base_policy", {"pretrained": task.pretrained, "task": task.settings},
                         lambda path: {"pretrained": task.pretrained, "trained_steps": 0}, deps=[demos])

    settings = _settings(cfg, "base")  # an unknown key fails here, before any stage runs

    def run(path: Path) -> dict:
        torch.manual_seed(seed)  # the initial weights too
        policy, history = fit_base_policy(task.make_policy(), load_demonstrations(demos), settings, seed=seed,
                                          progress=progress, logger=logger, event_key=task.event_key,
                                          checkpoint_dir=path / CHECKPOINTS)
        _save_trained(path, "policy.pt", policy.state_dict())
        return {"final": history[-1], "seed": seed, **_world_summary()}

    return store.run("base_policy", {"cfg": dict(cfg), "seed": seed, "task": task.settings}, run, deps=[demos],
                     collective=True)


def stage_student(store: StageStore, task: Task, kind: str, demos: Stage, vla: Stage, banks: Stage | None, cfg: Mapping,
                  *, d_max: int, delay_law: str = "uniform", seed: int, progress: bool = True, logger=None,
                  bank_samples: int | None = None, name: str | None = None) -> Stage:
    """A TT-RTC, TSS or RFD student trained across delays ``0..d_max``.

    ``bank_samples`` limits the teacher bank to its first ``m`` chunks per observation and
    ``name`` renames the stage (studies that train several students of one kind).
    """

    settings = _settings(cfg, "students")

    def run(path: Path) -> dict:
        bank = None if banks is None else load_bank(banks, "rfd")
        student, history = fit_student(kind, load_policy(task, vla), load_demonstrations(demos), settings,
                                       delays=DelayDistribution.make(delay_law, d_max), bank=bank, seed=seed,
                                       progress=progress, logger=logger, event_key=task.event_key,
                                       bank_samples=bank_samples, checkpoint_dir=path / CHECKPOINTS)
        _save_trained(path, "policy.pt", student.state_dict())
        return {"final": history[-1], "seed": seed, **_world_summary()}

    deps = [demos, vla] + ([banks] if banks is not None and kind != "ttrtc" else [])
    config = {"cfg": dict(cfg), "d_max": d_max, "delay_law": delay_law, "seed": seed}
    if bank_samples is not None:
        config["bank_samples"] = bank_samples
    return store.run(name or f"student_{kind}", config, run, deps=deps, collective=True)


# (3) ---------------------------------------------------------------------------------
def stage_banks(store: StageStore, task: Task, demos: Stage, vla: Stage, *, rfd_samples: int, resolver_samples: int,
                resolver_observations: int, num_steps: int, batch_size: int, seed: int, progress: bool = True) -> Stage:
    """Teacher banks: ``M`` VLA chunks for every logged observation (RFD), ``M'`` for a subset (resolver)."""

    def run(path: Path) -> dict:
        policy = load_policy(task, vla)
        observations = load_demonstrations(demos).data[keys.OBSERVATION][:]
        t0 = time.perf_counter()
        rfd = TeacherBank.build(policy, observations, num_samples=rfd_samples, root=path / "rfd", num_steps=num_steps,
                                batch_size=batch_size, seed=seed, progress=progress)
        t1 = time.perf_counter()
        n = min(resolver_observations, len(observations))
        index = torch.randperm(len(observations), generator=torch.Generator().manual_seed(seed))[:n].sort().values
        if is_main():
            atomic_save(path / "resolver_index.pt", index)
        res = TeacherBank.build(policy, observations[index], num_samples=resolver_samples, root=path / "resolver",
                                num_steps=num_steps, batch_size=max(1, batch_size // 4), seed=seed + 1, progress=progress)
        return {"rfd_bank": str(rfd.path.relative_to(path)), "resolver_bank": str(res.path.relative_to(path)),
                "rfd_seconds": t1 - t0, "resolver_seconds": time.perf_counter() - t1, "observations": len(observations),
                "resolver_observations": n}

    # Banks resume on their own (per-batch completion flags), so an interrupted stage keeps its finished batches.
    return store.run("teacher_banks", {"rfd_samples": rfd_samples, "resolver_samples": resolver_samples,
                                       "resolver_observations": resolver_observations, "num_steps": num_steps,
                                       "batch_size": batch_size, "seed": seed}, run, deps=[demos, vla],
                     collective=True)  # data-parallel: the ranks share the batches of each bank


def load_bank(stage: Stage, which: str) -> TeacherBank:
    """The ``"rfd"`` or ``"resolver"`` bank of :func:`stage_banks`."""
    return TeacherBank(stage.path / stage.summary[f"{which}_bank"])


# (5) ---------------------------------------------------------------------------------
def stage_resolver(store: StageStore, task: Task, demos: Stage, vla: Stage, banks: Stage, cfg: Mapping, *, s: int,
                   seed: int, progress: bool = True, logger=None) -> Stage:
    """The resolver on frozen VLA features, selected by validation NLL per coordinate.

    ``cfg`` holds :class:`TrainSettings` fields and :data:`RESOLVER_KEYS`: ``hidden`` (the MLP's
    widths, required: the recipes' config states the paper's default once) and, optionally,
    ``validate_every``.
    """
    if "hidden" not in cfg:
        raise ValueError(f"the resolver's settings need 'hidden' (its MLP widths, e.g. [754, 512, 256]); got "
                         f"{sorted(cfg)}")
    settings = _settings(cfg, "resolver", consumed=RESOLVER_KEYS)

    def run(path: Path) -> dict:
        policy = load_policy(task, vla)
        index = torch.load(banks.path / "resolver_index.pt", weights_only=True)
        observations = load_demonstrations(demos).data[keys.OBSERVATION][:][index]
        resolver, info = fit_resolver(policy, observations, load_bank(banks, "resolver"), settings, s=s,
                                      hidden=tuple(cfg["hidden"]),
                                      validate_every=cfg.get("validate_every"), seed=seed, progress=progress,
                                      logger=logger, checkpoint_dir=path / CHECKPOINTS)
        _save_trained(path, "resolver.pt", resolver.state_dict())
        return {"val_nll_per_coordinate": info["val_nll"], "best_step": info["best_step"], "seed": seed,
                **_world_summary()}

    return store.run("resolver", {"cfg": dict(cfg), "s": s, "seed": seed}, run, deps=[vla, banks], collective=True)


def load_resolver(task: Task, stage: Stage, vla: FlowPolicy, *, s: int, hidden: Sequence[int]) -> Resolver:
    """The resolver saved by :func:`stage_resolver`, bound to the loaded VLA."""
    resolver = Resolver(vla, s=s, hidden=tuple(hidden))
    resolver.load_state_dict(torch.load(stage.path / "resolver.pt", weights_only=True))
    return resolver.eval()


# (5b) --------------------------------------------------------------------------------
def _nested(key) -> str | tuple[str, ...]:
    """A config's key (``"observation"``, ``"observation.state"`` or a list) as a tensordict key."""
    parts = tuple(key.split(".")) if isinstance(key, str) else tuple(str(k) for k in key)
    if not parts or not all(parts):
        raise ValueError(f"a2c2.observation_key must name an entry, e.g. 'observation' or 'observation.state'; "
                         f"got {key!r}")
    return parts[0] if len(parts) == 1 else parts


def stage_a2c2(store: StageStore, task: Task, demos: Stage, vla: Stage, cfg: Mapping, *, s: int, d_max: int,
               num_steps: int, seed: int, progress: bool = True, logger=None) -> Stage:
    """A2C2's correction head (``docs/baselines.md``) trained on the demonstrations and the frozen VLA's chunks.

    Pairs as :func:`~rfd_torchrl.training.a2c2.fit_a2c2` with positions ``k = d + j``
    (``d`` uniform on ``0..d_max``, ``j`` on ``0..s-1``: the positions a delay-``d`` handoff
    executes), the VLA's chunks sampled with ``num_steps`` Euler steps. ``cfg``: ``steps``,
    ``batch_size``, ``lr``, ``hidden`` (the MLP's widths) and optionally ``warmup_steps``,
    ``weight_decay``, ``grad_clip`` and ``observation_key`` (the head's observation: a
    vector entry of the demonstrations and of the env's steps; default ``"observation"``).
    """
    from rfd_torchrl.training.a2c2 import fit_a2c2

    unknown = sorted(set(cfg) - set(A2C2_KEYS))
    missing = sorted({"steps", "batch_size", "lr", "hidden"} - set(cfg))
    if unknown or missing:
        raise ValueError(f"the a2c2 settings have unknown keys {unknown} and lack {missing}; known: {list(A2C2_KEYS)}")
    obs_key = _nested(cfg.get("observation_key") or keys.OBSERVATION)
    optional = {k: cfg[k] for k in ("warmup_steps", "weight_decay", "grad_clip") if cfg.get(k) is not None}

    def run(path: Path) -> dict:
        data = load_demonstrations(demos)
        policy = load_policy(task, vla)
        obs = data.data.get(obs_key)
        if not isinstance(obs, torch.Tensor) or obs.dim() != 2:
            raise ValueError(f"a2c2.observation_key {obs_key!r} must be a vector entry of the demonstrations, got "
                             f"{type(obs).__name__} {tuple(getattr(obs, 'shape', ()))}")
        torch.manual_seed(seed)
        head = CorrectionHead(obs.shape[-1], data.actions.shape[-1], policy.horizon, hidden=tuple(cfg["hidden"]))
        head, history = fit_a2c2(head, policy, data, horizon=policy.horizon, steps=int(cfg["steps"]),
                                 batch_size=int(cfg["batch_size"]), lr=float(cfg["lr"]), seed=seed,
                                 delays=range(d_max + 1), s=s, num_steps=num_steps, head_key=obs_key,
                                 progress=progress, logger=logger, checkpoint_dir=path / CHECKPOINTS, **optional)
        _save_trained(path, "head.pt", head.state_dict())
        return {"final": history[-1], "seed": seed, "obs_dim": int(obs.shape[-1]),
                "action_dim": int(data.actions.shape[-1]), "horizon": int(policy.horizon)}

    return store.run("a2c2", {"cfg": dict(cfg), "s": s, "d_max": d_max, "num_steps": num_steps, "seed": seed}, run,
                     deps=[demos, vla])


def load_a2c2(stage: Stage, *, hidden: Sequence[int]) -> CorrectionHead:
    """The correction head saved by :func:`stage_a2c2` (eval mode, no gradients)."""
    summary = stage.summary
    head = CorrectionHead(summary["obs_dim"], summary["action_dim"], summary["horizon"], hidden=tuple(hidden))
    head.load_state_dict(torch.load(stage.path / "head.pt", weights_only=True))
    return head.requires_grad_(False).eval()


# (6) ---------------------------------------------------------------------------------
def stage_alignment(store: StageStore, task: Task, policies: Mapping[str, FlowPolicy], deps: Sequence[Stage],
                    demos: Stage, *, split: str, delay: int, methods: Sequence[str], num_states: int, num_samples: int,
                    k: int, s: int, horizon: int, num_steps: int, seed: int, keep_samples: int | None = None,
                    progress: bool = True) -> Stage:
    """Support precision / recall of each method against the VLA at ``o+`` (demonstration or rollout states).

    Every sampler (the rollouts' VLA, the VLA's support and query banks, each method's
    proposer) integrates with ``num_steps`` Euler steps (the config's ``chunk.N``).

    The normalised executed segments of the first ``keep_samples`` states (all of them by
    default) are saved too, for the one-handoff figure (its state is chosen by a rule in
    :func:`~rfd_torchrl.pipeline.results.assemble_results`).

    Under ``torchrun`` every rank runs a share of the samplers (the VLA's two banks and the
    methods' proposers, :func:`~rfd_torchrl.eval.alignment.support_alignment`'s
    ``distributed``), on states all ranks share (rank 0 plays the rollouts); the result is
    one process's.
    """
    keep_samples = num_states if keep_samples is None else keep_samples
    if split not in ("demo", "rollout"):
        raise ValueError(f"split must be 'demo' or 'rollout', got {split!r}")

    stage_name = f"alignment_{split}_d{delay}"

    def run(path: Path) -> dict:
        vla = policies["vla"]
        if split == "demo":
            states = demonstration_states(load_demonstrations(demos), delay=delay, horizon=horizon,
                                          num_states=num_states, seed=seed)
        else:  # rank 0 plays the rollouts; under torchrun the other ranks get its states
            states = None
            if is_main():
                states = rollout_states(functools.partial(task.eval_env, seed=seed), vla, delay=delay, s=s,
                                        horizon=horizon, num_states=num_states, seed=seed,
                                        num_envs=min(64, task.max_envs or 64), num_steps=num_steps)
            if sharded:
                states = rank0_value(None if states is None else states.cpu()).to(vla.action_loc.device)
        # One generator per method: a method's proposals do not depend on which others are listed.
        proposers = {m: make_proposer(m, policies, num_samples=num_samples, s=s, num_steps=num_steps,
                                      generator=_generator(vla, seed, stage_name, m)) for m in methods}
        out = support_alignment(proposers, vla, states, s=s, num_vla_samples=num_samples, k=k, seed=seed,
                                progress=progress, keep_samples=keep_samples, num_steps=num_steps,
                                distributed=sharded)
        samples, ran_on = out.pop("_samples", {}), out.pop("_ran_on", None)
        per_state = {m: {name: out[m][name].clone() for name in out[m].keys()} for m in methods}
        if is_main():  # under torchrun also which rank ran each sampler
            atomic_save(path / "alignment.pt", {"per_state": per_state, "samples": samples,
                                                **({"ran_on": ran_on} if ran_on else {})})
        summary = {}
        for m in methods:
            summary[m] = {name: {key: float(v) for key, v in stats.items()} for name, stats in summarize_support(out[m]).items()}
        return summary

    settings = {"methods": list(methods), "num_states": num_states, "num_samples": num_samples, "k": k,
                "seed": seed, "delay": delay, "s": s, "keep_samples": keep_samples, "num_steps": num_steps}
    if split == "rollout" and task.max_envs is not None:  # fewer rollout envs: other states
        settings["max_envs"] = task.max_envs
    sharded = world().distributed  # the samplers shared out among the ranks (support_alignment)
    return store.run(stage_name, settings, run, deps=list(deps), collective=sharded)


# (7) ---------------------------------------------------------------------------------
def stage_closed_loop(store: StageStore, task: Task, policies: Mapping[str, FlowPolicy], resolver: Resolver | None,
                      deps: Sequence[Stage], *, method: str, delay: int, num_samples: int, episodes: int, s: int,
                      horizon: int, num_steps: int, seed: int, progress: bool = True,
                      correction: CorrectionHead | None = None, correction_key=None,
                      bid: Mapping | None = None) -> Stage:
    """Closed-loop success of one (method, d, K); initial states and events shared through ``seed``.

    ``method`` is any of :data:`~.methods.ALL_METHODS` (:func:`~.methods.make_method_actor`):
    the A2C2 baselines need ``correction`` (:func:`load_a2c2`; its stage belongs in ``deps``)
    and read the step's observation at ``correction_key`` (``a2c2.observation_key``; default
    ``"observation"``); ``bid`` holds :class:`BIDActor`
    settings of the BID baselines (``decay``), recorded in the stage's settings.

    With ``task.max_envs`` the episodes run in waves of at most that many envs
    (:func:`~rfd_torchrl.eval.closed_loop.evaluate`'s ``batch_size``), the same for every method;
    each wave reseeds the proposals' generator (``evaluate``'s ``generators``), so a wave's
    outcomes do not depend on the waves before it. Each finished wave is written to
    ``waves/`` in the stage folder: an interrupted stage resumes wave by wave. Under
    ``torchrun`` the waves are sharded over the ranks (wave ``w`` on rank ``w mod W``, each
    rank with its own envs and device) and rank 0 writes the gathered outcomes, the same
    per episode as one process's (``docs/scale.md``).

    The proposals' noise comes from a generator of this stage alone (seeded with ``seed``
    and the stage's name); they integrate with ``num_steps`` Euler steps (``chunk.N``).
    """
    stage_name = f"closed_loop_{method}_d{delay}_K{num_samples}"

    def run(path: Path) -> dict:
        generator = _generator(policies["vla"], seed, stage_name)
        actor, extra = make_method_actor(method, policies, num_samples=num_samples, s=s, resolver=resolver,
                                         correction=correction,
                                         correction_key=None if correction_key is None else _nested(correction_key),
                                         num_steps=num_steps, generator=generator, **bid_kwargs)
        with torch.no_grad():
            result = evaluate(functools.partial(task.eval_env, seed=seed), actor, episodes=episodes,
                              delay=delay, s=s, H=horizon, seed=seed, progress=progress, batch_size=task.max_envs,
                              index_waves=task.index_waves, transform_kwargs=extra or None, generators=[generator],
                              distributed=sharded, wave_dir=path / "waves")
        out = result.as_dict()
        out.pop("per_episode", None)
        out["handoffs"] = int(result.per_episode["handoffs"].sum())
        if sharded:
            out["world_size"] = world().size
        if is_main():
            atomic_save(path / "per_episode.pt", result.per_episode)
        return out

    wrapper = BASELINES.get(method, (None, None))[1]
    bid_kwargs = dict(bid or {}) if wrapper == "bid" else {}
    settings = {"episodes": episodes, "seed": seed, "delay": delay, "K": num_samples, "s": s, "method": method,
                "num_steps": num_steps}
    if bid_kwargs:
        settings["bid"] = bid_kwargs
    if wrapper == "a2c2" and correction_key is not None:
        settings["correction_key"] = list(correction_key) if isinstance(correction_key, tuple) else correction_key
    if task.max_envs is not None:  # episodes in waves (other seeds): part of what the stage computed
        settings["max_envs"] = task.max_envs
        if episodes > task.max_envs:  # several waves, each reseeding the actor's noise (evaluate's generators)
            settings["waves"] = "reseeded"
    sharded = world().distributed  # every rank runs its waves (wave w on rank w mod world size)
    return store.run(stage_name, settings, run, deps=list(deps), collective=sharded)


# (8) ---------------------------------------------------------------------------------
def stage_latency(store: StageStore, task: Task, policies: Mapping[str, FlowPolicy], resolver: Resolver,
                  deps: Sequence[Stage], demos: Stage, *, method: str, ks: Sequence[int], delay: int, s: int,
                  horizon: int, num_steps: int, repeats: int, seed: int, warmup: int = 3) -> Stage:
    """Mean and p99 latency of one proposal (each ``K``) and of one resolution (paper App. E.4).

    Timed by :func:`~rfd_torchrl.eval.latency.measure_latency` after ``warmup`` calls:
    each call starts from the handoff tensordict of one demonstration state (a copy:
    preprocessing) and ends with a host read of the result (the proposals, or the
    resolved chunk), on the policies' device. Proposals integrate with ``num_steps`` Euler
    steps (``chunk.N``).

    Under ``torchrun`` the measurements (one per ``K``, then the resolution) are shared out
    among the ranks, measurement ``i`` on rank ``i mod W`` with that rank's device, at the
    same time; ``measured_on`` names the rank and device of each (ranks sharing CPU
    cores slow each other: time CPU latency in one process).
    """
    sharded = world().distributed

    def run(path: Path) -> dict:
        vla = policies["vla"]
        state = demonstration_states(load_demonstrations(demos), delay=delay, horizon=horizon, num_states=1, seed=seed)
        where = world()
        mine = {}
        with torch.no_grad():
            for i, K in enumerate([*ks, None]):  # None: the resolution of max(ks) proposals
                if i % where.size != where.rank:
                    continue
                if K is not None:
                    proposer = make_proposer(method, policies, num_samples=K, s=s, num_steps=num_steps,
                                             generator=_generator(vla, seed, "latency", K))
                    stats = measure_latency(lambda: proposer(state.copy()).get(keys.PROPOSALS),
                                            repeats=repeats, warmup=warmup)
                else:
                    actor = make_actor(method, policies, num_samples=max(ks), s=s, resolver=resolver,
                                       num_steps=num_steps, generator=_generator(vla, seed, "latency", "resolve"))
                    proposed = actor.proposer(state.copy())
                    stats = measure_latency(lambda: actor.resolve(proposed.copy()).get(keys.ACTION_CHUNK),
                                            repeats=repeats, warmup=warmup)
                mine["resolve" if K is None else f"propose K={K}"] = (stats.as_dict(), where.rank,
                                                                      str(vla.action_loc.device))
        measured = {name: m for part in gather_objects(mine) for name, m in part.items()}
        out: dict = {"propose": {str(K): measured[f"propose K={K}"][0] for K in ks},
                     "resolve": measured["resolve"][0], "device": str(vla.action_loc.device), "method": method}
        if sharded:
            out["measured_on"] = {name: {"rank": r, "device": dev} for name, (_, r, dev) in measured.items()}
        return out

    return store.run("latency", {"method": method, "ks": list(ks), "delay": delay, "repeats": repeats,
                                 "warmup": warmup, "seed": seed, "num_steps": num_steps}, run, deps=list(deps),
                     collective=sharded)
