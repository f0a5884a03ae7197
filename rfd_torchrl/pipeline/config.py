"""The recipes' config checked before anything runs: every key known, the chunk geometry valid.

A recipe's composed config (hydra: ``recipes/config/<tier>/`` with the shared groups of
``recipes/config/common/``) is plain containers after
``OmegaConf.to_container(cfg, resolve=True)``. :func:`validate_config` walks it against a
schema, so a misspelt or unknown key anywhere (``students.stepz=5``, ``+chunk.M=3``, a
typo in a size file, a per-task override) is a :class:`ConfigError` that names the key
and its section instead of being dropped. :func:`job_schema` is what
:func:`~rfd_torchrl.pipeline.job.submit_job` reads (the same for every tier); a tier adds
its own sections (:class:`~rfd_torchrl.pipeline.recipe.Tier`).

A schema is a mapping from key to its rule: ``ANY`` (any value), a set of keys (a section
whose values are free), a nested mapping (a section with its own schema) or
:class:`EachOf` (a mapping from free names, e.g. task names, to one schema) or :class:`Check`
(a leaf whose value a function checks, e.g. ``closed_loop.preregistered``).
"""
from __future__ import annotations

import functools
import inspect
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

from rfd_torchrl.utils.checks import check_chunk_geometry

__all__ = ["ConfigError", "ANY", "EachOf", "Check", "validate_config", "train_keys", "policy_keys", "job_schema",
           "check_geometry", "register_common", "share_common", "compose_recipe"]

#: Any value (a leaf of a schema).
ANY = None


class ConfigError(ValueError):
    """A recipe config with an unknown key (or a section that is not a mapping); the message names it."""


@dataclass(frozen=True)
class EachOf:
    """A section whose keys are free names (e.g. task names), each value checked against ``schema``.

    Example:
        >>> validate_config({"tasks": {"Lift": {"max_steps": 3}}}, {"tasks": EachOf({"max_steps"})})
    """

    schema: Any


@dataclass(frozen=True)
class Check:
    """A leaf whose value ``check(value)`` validates: a ``ValueError`` it raises becomes a :class:`ConfigError`.

    Example:
        >>> def positive(v):
        ...     if v <= 0:
        ...         raise ValueError(f"need a positive number, got {v!r}")
        >>> validate_config({"loop": {"episodes": -2}}, {"loop": {"episodes": Check(positive)}})
        Traceback (most recent call last):
        ...
        rfd_torchrl.pipeline.config.ConfigError: loop.episodes: need a positive number, got -2
    """

    check: Callable[[Any], Any]


def _preregistered(names) -> None:
    """``closed_loop.preregistered``: a list of :data:`~.comparisons.PREREGISTERED` names."""
    from rfd_torchrl.pipeline.comparisons import check_preregistered

    check_preregistered(names)


def _known(schema) -> list[str]:
    return sorted(schema)


def validate_config(cfg: Mapping[str, Any], schema: Mapping[str, Any], *, section: str = "") -> None:
    """Raises :class:`ConfigError` for the first key of ``cfg`` that ``schema`` does not know (recursively).

    The message names the key, its section (dotted path, ``<top level>`` for the root) and
    the keys that section knows.

    Example:
        >>> schema = {"seed": ANY, "chunk": {"H", "s", "N"}}
        >>> validate_config({"seed": 0, "chunk": {"H": 50, "s": 10, "N": 10}}, schema)
        >>> validate_config({"seed": 0, "chunk": {"H": 50, "M": 3}}, schema)
        Traceback (most recent call last):
        ...
        rfd_torchrl.pipeline.config.ConfigError: unknown key 'M' in section 'chunk' (known: ['H', 'N', 's']); check its spelling or remove it
    """
    if not isinstance(cfg, Mapping):
        raise ConfigError(f"section {section or '<top level>'!r} must be a mapping, got {cfg!r}")
    rules = {key: ANY for key in schema} if isinstance(schema, (set, frozenset, list, tuple)) else schema
    for key, value in cfg.items():
        where = f"{section}.{key}" if section else str(key)
        if key not in rules:
            raise ConfigError(f"unknown key {key!r} in section {section or '<top level>'!r} "
                              f"(known: {_known(rules)}); check its spelling or remove it")
        rule = rules[key]
        if rule is ANY or value is None:
            continue
        if isinstance(rule, Check):
            try:
                rule.check(value)
            except ValueError as err:
                raise ConfigError(f"{where}: {err}") from None
            continue
        if isinstance(rule, EachOf):
            if not isinstance(value, Mapping):
                raise ConfigError(f"section {where!r} must be a mapping of names to settings, got {value!r}")
            for name, sub in value.items():
                validate_config(sub if sub is not None else {}, rule.schema, section=f"{where}.{name}")
        else:
            validate_config(value, rule, section=where)


def train_keys(*extra: str) -> frozenset[str]:
    """The keys of a training section: :class:`~rfd_torchrl.training.fit.TrainSettings` fields and ``extra``.

    Example:
        >>> {"steps", "lr", "hidden"} <= train_keys("hidden")
        True
    """
    from rfd_torchrl.training.fit import TrainSettings

    return frozenset(TrainSettings.__dataclass_fields__) | frozenset(extra)


def policy_keys(*extra: str) -> frozenset[str]:
    """The keys of a ``policy`` section: :class:`~rfd_torchrl.models.MixerFlowPolicy`'s keyword arguments and ``extra``.

    Example:
        >>> {"width", "depth", "patch", "time_dim"} <= policy_keys()
        True
    """
    from rfd_torchrl.models.mixer import MixerFlowPolicy

    params = inspect.signature(MixerFlowPolicy.__init__).parameters.values()
    own = {p.name for p in params if p.kind is p.KEYWORD_ONLY} - {"obs_features"}
    return frozenset(own) | frozenset(extra)


@functools.lru_cache(maxsize=None)
def job_schema() -> Mapping[str, Any]:
    """The keys :func:`~rfd_torchrl.pipeline.job.submit_job` and the recipe body read, for every tier.

    Example:
        >>> sorted(job_schema()["chunk"])
        ['H', 'N', 's']
    """
    from rfd_torchrl.pipeline.stages import A2C2_KEYS, RESOLVER_KEYS

    return {
        # the run itself
        "seed": ANY, "progress": ANY, "out_root": ANY, "threads": ANY, "workers": ANY, "eval_workers": ANY,
        "plan": ANY, "plan_ranks": ANY, "plan_costs": ANY,  # plan=true: print the stages' work and time, run nothing
        # the stages (rfd_torchrl/pipeline/job.py)
        "chunk": {"H", "s", "N"},
        "demos": {"episodes", "num_envs"},
        "base": train_keys(),
        "sampling": {"event_window", "event_boost"},
        "banks": {"rfd_samples", "resolver_samples", "resolver_observations", "batch_size"},
        "students": train_keys(),
        "delays": {"train_max", "law"},
        "resolver": train_keys(*RESOLVER_KEYS),
        "alignment": {"delays", "states", "rollout_states", "samples", "k"},
        "closed_loop": {**dict.fromkeys(("delays", "episodes", "K", "pr_every_delay", "ablation_delay"), ANY),
                        "preregistered": Check(_preregistered)},  # rfd_torchrl/pipeline/comparisons.py
        "methods": {"alignment", "closed_loop", "latency", "students", "baselines"},
        # the baselines (docs/baselines.md; rfd_torchrl/pipeline/methods.py)
        "bid": {"K", "decay"},
        "a2c2": set(A2C2_KEYS),
        "latency": {"ks", "repeats", "warmup"},
    }


def check_geometry(cfg: Mapping[str, Any]) -> None:
    """The chunk geometry ``0 <= d <= s``, ``s + d <= H`` for the largest delay the config uses.

    The delays are ``delays.train_max`` and those of ``alignment`` and ``closed_loop``
    (:func:`~rfd_torchrl.utils.checks.check_chunk_geometry`).

    Example:
        >>> check_geometry({"chunk": {"H": 10, "s": 4}, "delays": {"train_max": 3},
        ...                 "alignment": {"delays": [3]}, "closed_loop": {"delays": [7]}})
        Traceback (most recent call last):
        ...
        ValueError: need 0 <= d <= s (a chunk is planned while at most s actions run), got d_max=7 with s=4 (chunk.H, chunk.s and the largest of delays.train_max, alignment.delays, closed_loop.delays); use d_max <= s
    """
    delays: Sequence[int] = [cfg["delays"]["train_max"], *cfg["alignment"]["delays"], *cfg["closed_loop"]["delays"]]
    check_chunk_geometry(cfg["chunk"]["H"], cfg["chunk"]["s"], max(delays),
                         what="chunk.H, chunk.s and the largest of delays.train_max, alignment.delays, "
                              "closed_loop.delays")


def register_common(common_dir: str | Path) -> None:
    """Registers every ``<common_dir>/<name>.yaml`` in hydra's ConfigStore as ``common/<name>``.

    Each recipe's defaults list pulls them (``- /common/chunk@chunk``) whatever its own
    config folder: the shared groups are stated once, in ``recipes/config/common/``.

    Example:
        >>> import tempfile
        >>> from hydra.core.config_store import ConfigStore
        >>> d = Path(tempfile.mkdtemp()); _ = (d / "chunk.yaml").write_text("H: 50\\n")
        >>> register_common(d); ConfigStore.instance().load("common/chunk.yaml").node.H
        50
    """
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    files = sorted(Path(common_dir).glob("*.yaml"))
    if not files:
        raise FileNotFoundError(f"no shared config groups (*.yaml) in {str(common_dir)!r}")
    store = ConfigStore.instance()
    for file in files:
        store.store(group="common", name=file.stem, node=OmegaConf.load(file))


def compose_recipe(config_dir: str | Path, config_name: str, overrides: Sequence[str] = ()):
    """A recipe's composed config (hydra's compose API), with the shared groups of ``<config_dir>/../common``.

    For tests and notebooks: the config the recipe would run with these ``overrides``.

    Example:
        >>> root = Path(__file__).resolve().parents[2] / "recipes" / "config"
        >>> compose_recipe(root / "robomimic", "rfd_pr_robomimic", ["chunk.N=4"]).chunk.N
        4
    """
    from hydra import compose, initialize_config_dir

    config_dir = Path(config_dir).resolve()
    share_common(config_dir)
    with initialize_config_dir(config_dir=str(config_dir), version_base=None):
        return compose(config_name=config_name, overrides=list(overrides))


def share_common(config_dir: str | Path) -> None:
    """Makes ``recipes/config/common`` visible to the recipe whose config folder is ``config_dir``.

    A folder that holds ``common/`` itself (``recipes/config``, the embedded recipe's) finds
    the groups on hydra's search path; a tier's folder (``recipes/config/<tier>``) gets them
    through :func:`register_common` from ``<config_dir>/../common``.

    Example:
        >>> share_common(Path(__file__).resolve().parents[2] / "recipes" / "config" / "libero")
    """
    config_dir = Path(config_dir).resolve()
    if not (config_dir / "common").is_dir():
        register_common(config_dir.parent / "common")
