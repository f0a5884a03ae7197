"""What a recipe needs to know about an environment: a :class:`Task` bundles its factories.

The stages of :mod:`rfd_torchrl.pipeline.stages` take a task, so the same pipeline
runs on the embedded env (:func:`embedded_task`) and, through other task factories,
on simulators (robosuite, LIBERO) with any :class:`~rfd_torchrl.models.FlowPolicy`.
"""
from __future__ import annotations

import dataclasses  # noqa: F401  (doctest namespace)
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Mapping

import numpy as np  # noqa: F401  (doctest namespace)
import torch  # noqa: F401  (doctest namespace)

from torchrl.envs import EnvBase, Transform

from ..models.interface import FlowPolicy
from ..models.mixer import MixerFlowPolicy

__all__ = ["Task", "embedded_task", "robosuite_task", "robomimic_dataset_task"]


@dataclass
class Task:
    """An environment with its demonstrator and policy factory.

    Attributes:
        name: short name used in stage folders and the report.
        make_env: ``(num_envs, seed, first_index=0) -> EnvBase`` with ``batch_size [num_envs]``,
            its envs the ``first_index``-th onwards of a larger batch (their episodes are
            drawn from the seed and their global indices).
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
        max_envs: the most envs of this task built at once (``None``: no limit); simulators
            that hold much memory each (robosuite's ~140 MB) evaluate in waves of this size.
        load_demos: for a task whose demonstrations come from a file, ``(episodes) ->
            Demonstrations`` (the first ``episodes``); the demonstrations stage then loads
            instead of recording (``make_demonstrator`` is not called).
        eval_workers: processes that simulate the closed-loop and rollout-state envs
            (:meth:`eval_env`); the outcomes do not depend on it.
        eval_buffers: with ``eval_workers > 1``, steps go through TorchRL's shared-memory
            buffers (default) rather than as pickled tensordicts through the pipes
            (``docs/scale.md`` measures both); the outcomes do not depend on it.
        pretrained: for a task whose VLA is a released checkpoint, its name (hub id or
            directory): ``make_policy()`` returns it trained, and the base-policy stage
            records it instead of training (LIBERO's SmolVLA); ``None`` (default): the base
            policy is trained on the demonstrations.
        index_waves: evaluation waves continue the global env index (wave ``w`` builds its
            envs with ``first_index = w * max_envs``), for envs whose episodes are a fixed
            list (LIBERO's tasks x initial states); ``False`` (default): every wave is
            indexed from 0 and differs by its seed only.
    """

    name: str
    make_env: Callable[[int, int | None], EnvBase]
    make_demonstrator: Callable[[EnvBase, int], Callable]
    make_policy: Callable[[], FlowPolicy]
    max_steps: int
    settings: Mapping[str, Any] = field(default_factory=dict)
    event_key: Any = None
    action_key: Any = "action"
    max_envs: int | None = None
    load_demos: Callable[[int], Any] | None = None
    eval_workers: int = 1
    eval_buffers: bool = True
    pretrained: str | None = None
    index_waves: bool = False

    def eval_env(self, num_envs: int, seed: int | None = None, first_index: int = 0, *,
                 slice_transform: Callable[[int, int], Transform] | None = None) -> EnvBase:
        """The env of evaluation: ``make_env(num_envs, seed, first_index)``, simulated by up to :attr:`eval_workers` processes.

        TorchRL's ``ParallelEnv`` over slices of the batch
        (:func:`~rfd_torchrl.envs.parallel.sharded_env`); the policy stays batched in this
        process, and every episode is the one ``make_env(num_envs, seed)`` would give.
        ``slice_transform(first, num_envs)`` is appended to every slice inside its worker
        (to the env itself with one worker): :class:`~rfd_torchrl.eval.closed_loop.DelayedRollout`
        passes its delay transform this way, given a factory such as
        ``functools.partial(task.eval_env, seed=seed)``.

        Example:
            >>> task = dataclasses.replace(embedded_task({}, {"width": 8, "depth": 1, "patch": 5}, horizon=10),
            ...                            eval_workers=2)
            >>> env = task.eval_env(4, 0)
            >>> torch.equal(env.reset()["observation"], task.make_env(4, 0).reset()["observation"])
            True
            >>> env.close()
        """
        from ..envs.parallel import sharded_env

        start = int(first_index)
        workers = self.eval_workers
        if workers == 1:  # also for a make_env without first_index
            def make_slice(n, first_index):
                return self.make_env(n, seed) if start == 0 else self.make_env(n, seed, start)
        else:
            def make_slice(n, first_index):
                return self.make_env(n, seed, first_index=start + first_index)
        return sharded_env(make_slice, num_envs, workers=workers, use_buffers=self.eval_buffers,
                           slice_transform=slice_transform)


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
    recording, late = _recording(recording)
    policy_kwargs = dict(policy)
    features = policy_kwargs.pop("features", "raw")
    if features not in ("raw", "relative"):
        raise ValueError(f"policy features must be 'raw' or 'relative', got {features!r}")

    def make_env(num_envs: int, seed: int | None = None, first_index: int = 0) -> EnvBase:
        return EmbeddedEnv(env_config, num_envs=num_envs, seed=seed, first_index=first_index)

    def make_demonstrator(env_: EnvBase, seed: int = 0):
        return _late_reactions(LateReactionRecorder, ScriptedDemonstrator(env_, demo_config, seed=seed), recording,
                               seed)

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


def robosuite_task(name: str, env: Mapping[str, Any], policy: Mapping[str, Any], *, horizon: int,
                   max_steps: int, event_prob: float | None = None, miss_width: float = 0.01,
                   noise_std: float = 0.05, max_envs: int | None = 16, features: str = "raw",
                   recording: Mapping[str, Any] | None = None, control: str = "delta") -> Task:
    """A RoboMimic task in robosuite (:class:`~rfd_torchrl.envs.robosuite.RobosuiteEnv`) with its scripted demonstrator.

    ``name`` is a task of :data:`~rfd_torchrl.envs.robosuite_demos.DEMONSTRATORS` (Lift,
    NutAssemblySquare); ``env`` holds the two switches of the control experiments,
    ``non_markovian`` (the demonstrator's route latent) and ``events`` (its handoff-time
    event, armed with probability ``event_prob``, the event's default when ``None``);
    ``policy`` holds :class:`~rfd_torchrl.models.MixerFlowPolicy` keyword arguments (the
    low-dimensional observation, raw). Episodes end at success, at a missed grasp (the
    fingers closed below ``miss_width`` metres with nothing between them) or after
    ``max_steps`` control steps; at most ``max_envs`` simulators
    (about 140 MB each) are built at once (``docs/robomimic.md``). ``features`` names the
    policy's observation feature map (:func:`~rfd_torchrl.envs.robosuite_features.make_features`:
    ``"raw"``, or ``"square"`` for NutAssemblySquare). ``control`` is the arms' action space,
    ``"delta"`` or ``"absolute"`` goal poses (:mod:`~rfd_torchrl.envs.robosuite_control`: the
    demonstrator moves the same way in both). ``recording`` (``late_lag``,
    ``late_prob``) records the demonstrations with late reactions to the events
    (:class:`~rfd_torchrl.envs.robosuite_demos.LateReactionRecorder`; ``late_lag: 0``, the
    default, records the demonstrator as it is).

    Example:
        >>> task = robosuite_task("Lift", {"events": False}, {"width": 16, "depth": 1, "patch": 5}, horizon=10,
        ...                       max_steps=20)
        >>> env = task.make_env(2, 0)
        >>> tuple(env.batch_size), task.make_policy().obs_dim
        ((2,), 19)
    """
    import dataclasses

    from ..envs.demonstrator import LABEL_KEY
    from ..envs.robosuite import TASKS, RobosuiteEnv
    from ..envs.robosuite_control import ARM_ACTION_DIM, check_control
    from ..envs.robosuite_demos import DEMONSTRATORS, LateReactionRecorder
    from ..envs.robosuite_features import make_features

    if name not in DEMONSTRATORS:
        raise ValueError(f"no scripted demonstrator for robosuite task {name!r}; expected one of {sorted(DEMONSTRATORS)}")
    unknown = set(env) - {"non_markovian", "events"}
    if unknown:
        raise ValueError(f"unknown robosuite env settings {sorted(unknown)}; expected non_markovian, events")
    if event_prob is not None and not 0.0 <= float(event_prob) <= 1.0:
        raise ValueError(f"event_prob must be in [0, 1], got {event_prob!r}")
    non_markovian, events = bool(env.get("non_markovian", True)), bool(env.get("events", True))
    recording, late = _recording(recording)
    demo_cls, event_factory = DEMONSTRATORS[name]
    event = event_factory() if event_prob is None else dataclasses.replace(event_factory(), prob=float(event_prob))

    check_control(control)

    def make_env(num_envs: int, seed: int | None = None, first_index: int = 0) -> EnvBase:
        return RobosuiteEnv(name, num_envs, seed=0 if seed is None else seed, first_index=first_index,
                            horizon=max_steps, miss_fails=True, control=control,
                            miss_width=miss_width, events=(lambda: dataclasses.replace(event)) if events else None)

    def make_demonstrator(env_: EnvBase, seed: int = 0):
        return _late_reactions(LateReactionRecorder, demo_cls(env_, non_markovian=non_markovian, noise_std=noise_std,
                                                              seed=seed), recording, seed)

    obs_dim = _robosuite_obs_dim(name)
    action_dim = ARM_ACTION_DIM[control] * len(TASKS[name].robots)
    make_features(features, name)  # an unknown name, or another task's map: an error now

    def make_policy() -> FlowPolicy:
        return MixerFlowPolicy(obs_dim=obs_dim, action_dim=action_dim, horizon=horizon,
                               obs_features=make_features(features, name), **dict(policy))

    return Task(
        name=name,
        make_env=make_env,
        make_demonstrator=make_demonstrator,
        make_policy=make_policy,
        max_steps=int(max_steps),
        settings={"task": name, "env": {"non_markovian": non_markovian, "events": events},
                  "event": _plain(dataclasses.asdict(event)), "noise_std": noise_std, "max_steps": int(max_steps),
                  "miss_width": float(miss_width),
                  "policy": dict(policy), "horizon": horizon, **({"features": features} if features != "raw" else {}),
                  **({"control": control} if control != "delta" else {}),
                  **({"recording": recording} if late else {})},
        event_key=("info", "event"),
        max_envs=max_envs,
        action_key=LABEL_KEY if late else "action",
    )


def robomimic_dataset_task(path: str, policy: Mapping[str, Any], *, horizon: int, max_steps: int,
                           max_envs: int | None = 16) -> Task:
    """A downloaded RoboMimic HDF5 file as a task: its demonstrations, and the env it was recorded in.

    The env is built from the file's ``env_args`` and checked against its observation keys
    (:func:`~rfd_torchrl.data.robomimic.env_from_robomimic`: a mismatched key is named);
    the demonstrations stage loads the file's first ``episodes`` demos
    (:func:`~rfd_torchrl.data.robomimic.load_robomimic`). Such data has no scripted
    events, so the env has none.

    Example:
        >>> import tempfile
        >>> from rfd_torchrl.data.robomimic import write_robomimic
        >>> ep = {"obs": {"object": np.ones((4, 10)), "robot0_eef_pos": np.zeros((4, 3)),
        ...               "robot0_eef_quat": np.zeros((4, 4)), "robot0_gripper_qpos": np.zeros((4, 2))},
        ...       "actions": np.zeros((4, 7))}
        >>> p = write_robomimic(tempfile.mkdtemp() + "/d.hdf5", [ep, ep], {"env_name": "Lift", "type": 1, "env_kwargs": {}})
        >>> task = robomimic_dataset_task(str(p), {"width": 8, "depth": 1, "patch": 5}, horizon=10, max_steps=50)
        >>> task.name, task.load_demos(1).num_episodes
        ('Lift', 1)
    """
    from ..data.robomimic import env_from_robomimic, load_robomimic, read_env_args

    path = str(path)
    name = read_env_args(path).get("env_name")
    probe = env_from_robomimic(path, 1, horizon=max_steps)  # the file's keys match its env, or a named error
    action_dim = probe.action_spec.shape[-1]  # 7 per arm
    probe.close()

    def make_env(num_envs: int, seed: int | None = None, first_index: int = 0) -> EnvBase:
        return env_from_robomimic(path, num_envs, seed=0 if seed is None else seed, first_index=first_index,
                                  horizon=max_steps)

    def make_demonstrator(env_: EnvBase, seed: int = 0):
        raise RuntimeError(f"task {name!r} from {path} has recorded demonstrations, no demonstrator")

    obs_dim = _robosuite_obs_dim(name)

    def make_policy() -> FlowPolicy:
        return MixerFlowPolicy(obs_dim=obs_dim, action_dim=action_dim, horizon=horizon, **dict(policy))

    return Task(name=name, make_env=make_env, make_demonstrator=make_demonstrator, make_policy=make_policy,
                max_steps=int(max_steps),
                settings={"task": name, "dataset": path, "max_steps": int(max_steps), "policy": dict(policy),
                          "horizon": horizon},
                max_envs=max_envs, load_demos=lambda episodes: load_robomimic(path, max_episodes=episodes))


def _robosuite_obs_dim(name: str) -> int:
    """The size of a robosuite task's low-dim ``"observation"`` (from one simulator, built once per process)."""
    if name not in _OBS_DIMS:
        from ..envs.robosuite import RobosuiteEnv

        env = RobosuiteEnv(name, 1)
        _OBS_DIMS[name] = int(env.observation_spec["observation"].shape[-1])
        env.close()
    return _OBS_DIMS[name]


_OBS_DIMS: dict[str, int] = {}


def _recording(recording: Mapping[str, Any] | None) -> tuple[dict, bool]:
    """The recording settings with their defaults, and whether they ask for late reactions."""
    recording = {"late_lag": 0, "late_prob": 0.5, **dict(recording or {})}
    unknown = set(recording) - {"late_lag", "late_prob"}
    if unknown:
        raise ValueError(f"unknown recording settings {sorted(unknown)}; expected late_lag, late_prob")
    return recording, _asks_late(recording)


def _asks_late(recording: Mapping[str, Any]) -> bool:
    return int(recording["late_lag"]) > 0


def _late_reactions(recorder, demo, recording: dict, seed: int):
    """``demo`` itself, or wrapped in its env's late-reaction ``recorder`` when ``recording`` asks for it."""
    if not _asks_late(recording):
        return demo
    return recorder(demo, max_lag=int(recording["late_lag"]), prob=float(recording["late_prob"]), seed=seed + 1)


def _plain(config: dict) -> dict:
    """Tuples as lists, so settings compare equal to their JSON round trip."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in config.items()}
