"""What a recipe needs to know about an environment: a :class:`Task` bundles its factories.

The stages of :mod:`rfd_torchrl.pipeline.stages` take a task, so the same pipeline
runs on the embedded env (:func:`embedded_task`) and, through other task factories,
on simulators (robosuite, LIBERO) with any :class:`~rfd_torchrl.models.FlowPolicy`.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Mapping

from torchrl.envs import EnvBase

from ..models.interface import FlowPolicy
from ..models.mixer import MixerFlowPolicy

__all__ = ["Task", "embedded_task"]


@dataclass
class Task:
    """An environment with its demonstrator and policy factory.

    Attributes:
        name: short name used in stage folders and the report.
        make_env: ``(num_envs, seed) -> EnvBase`` with ``batch_size [num_envs]``.
        make_demonstrator: ``(env, seed) -> policy`` writing ``"action"`` (a scripted
            expert; for dataset-based tasks, the recorder is replaced by a loader).
        make_policy: ``() -> FlowPolicy`` (fresh, untrained).
        max_steps: episode length cap at control rate.
        settings: the task's own settings (recorded with every stage).
        event_key: the env's boolean entry that fires when an event happens (recorded
            with the demonstrations, read by the event-window sampling weights), or
            ``None`` when the env has no events.
        action_key: the demonstrator's entry recorded as the demonstrated action (its
            label, which may differ from the executed ``"action"``).
    """

    name: str
    make_env: Callable[[int, int | None], EnvBase]
    make_demonstrator: Callable[[EnvBase, int], Callable]
    make_policy: Callable[[], FlowPolicy]
    max_steps: int
    settings: Mapping[str, Any] = field(default_factory=dict)
    event_key: Any = None
    action_key: Any = "action"


def embedded_task(env: Mapping[str, Any], policy: Mapping[str, Any], *, horizon: int,
                  demonstrator: Mapping[str, Any] | None = None, recording: Mapping[str, Any] | None = None) -> Task:
    """The embedded benchmark env (:class:`~rfd_torchrl.envs.embedded.EmbeddedEnv`) with its scripted demonstrator.

    ``env`` holds :class:`~rfd_torchrl.envs.embedded.EmbeddedEnvConfig` fields (the two
    switches ``non_markovian`` and ``events`` above all); ``policy`` holds
    :class:`~rfd_torchrl.models.MixerFlowPolicy` keyword arguments.

    Example:
        >>> task = embedded_task({"events": False}, {"width": 16, "depth": 1, "patch": 5}, horizon=10)
        >>> env = task.make_env(3, 0)
        >>> tuple(env.batch_size), task.make_policy().horizon
        ((3,), 10)
    """
    from ..envs.demonstrator import LABEL_KEY, DemonstratorConfig, LateReactionRecorder, ScriptedDemonstrator
    from ..envs.embedded import OBS_DIM, EmbeddedEnv, EmbeddedEnvConfig, RelativeFeatures

    env_config = EmbeddedEnvConfig(**dict(env))
    demo_config = DemonstratorConfig(**dict(demonstrator or {}))
    recording = {"late_lag": 0, "late_prob": 0.5, **dict(recording or {})}
    unknown = set(recording) - {"late_lag", "late_prob"}
    if unknown:
        raise ValueError(f"unknown recording settings {sorted(unknown)}; expected late_lag, late_prob")
    late = int(recording["late_lag"]) > 0
    policy_kwargs = dict(policy)
    features = policy_kwargs.pop("features", "raw")
    if features not in ("raw", "relative"):
        raise ValueError(f"policy features must be 'raw' or 'relative', got {features!r}")

    def make_env(num_envs: int, seed: int | None = None) -> EnvBase:
        return EmbeddedEnv(env_config, num_envs=num_envs, seed=seed)

    def make_demonstrator(env_: EnvBase, seed: int = 0):
        demo = ScriptedDemonstrator(env_, demo_config, seed=seed)
        if late:
            return LateReactionRecorder(demo, max_lag=int(recording["late_lag"]), prob=float(recording["late_prob"]),
                                        seed=seed + 1)
        return demo

    def make_policy() -> FlowPolicy:
        obs_features = RelativeFeatures(env_config.hazard_radius) if features == "relative" else None
        return MixerFlowPolicy(obs_dim=OBS_DIM, action_dim=2, horizon=horizon, obs_features=obs_features,
                               **policy_kwargs)

    return Task(
        name="embedded",
        make_env=make_env,
        make_demonstrator=make_demonstrator,
        make_policy=make_policy,
        max_steps=env_config.max_steps,
        settings={"env": _plain(asdict(env_config)), "demonstrator": asdict(demo_config), "recording": recording,
                  "policy": dict(policy), "horizon": horizon},
        event_key=("info", "event"),
        action_key=LABEL_KEY if late else "action",
    )


def _plain(config: dict) -> dict:
    """Tuples as lists, so settings compare equal to their JSON round trip."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in config.items()}
