"""RoboMimic tasks in robosuite (MuJoCo) as a batched TorchRL env.

:class:`RobosuiteEnv` steps ``N`` robosuite environments of one task in one process
(``batch_size [N]``, partial resets and the ``"_step"`` mask supported, like the embedded
env), with RoboMimic's low-dimensional observations concatenated into ``"observation"``
and, optionally, camera images. Every episode's initial state and events come from its
own seed, a function of the env seed, the env's global index and the episode's number
(:meth:`RobosuiteEnv.episode_seed`), so they do not depend on how envs are spread over
processes: for multi-process evaluation, :func:`~rfd_torchrl.envs.parallel.sharded_env`
puts slices ``RobosuiteEnv(task, n, first_index=...)`` of one batch into TorchRL's
``ParallelEnv`` workers.

Per step it writes ``"observation"`` ``[N, D]``, ``"reward"`` (robosuite's sparse reward:
1 on success), ``"success"`` (the task's ``_check_success``; terminates the episode when
``terminate_on_success``), ``"truncated"`` after ``horizon`` steps, ``("info", "event")``
(a handoff-time event fired, see ``events``), ``("info", "seam")`` (largest action jump)
and ``"step_count"``.

Why a direct :class:`~torchrl.envs.EnvBase` rather than TorchRL's ``GymWrapper`` around
robosuite's gymnasium wrapper (both pass ``check_env_specs``): the direct env steps ``N``
simulators without a vectorised-gym layer, reseeds robosuite's placement RNG per episode,
reads success and applies events between steps.

Versions: robosuite 1.5.2 needs MuJoCo 3.9.0 exactly (``requirements/robosuite.txt``). robosuite
and MuJoCo are imported when an env is built; without them that raises an ``ImportError``
naming the install step (:mod:`rfd_torchrl.utils.optional`).
"""
from __future__ import annotations

import contextlib
import gc
import types
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from rfd_torchrl.tasks._sim import quiet
from rfd_torchrl.utils.checks import check_int
from rfd_torchrl.utils.optional import optional_stack
from rfd_torchrl.tasks.robomimic.control import absolute_to_robosuite, action_bounds, check_control, controller_config
from rfd_torchrl.tasks.robomimic.fast_control import accelerate, share_compiled_models

__all__ = ["TASKS", "TaskSpec", "RobosuiteEnv", "make_robosuite", "one_collection", "release_simulators", "reseed"]


@dataclass(frozen=True)
class TaskSpec:
    """A RoboMimic task: robosuite env name, robots, low-dim observation keys, episode length.

    Example:
        >>> TASKS["TwoArmTransport"].low_dim_keys[:4]
        ('object-state', 'robot0_eef_pos', 'robot0_eef_quat', 'robot0_gripper_qpos')
        >>> TaskSpec("Lift", ("Panda",), horizon=200).low_dim_keys[1:]
        ('robot0_eef_pos', 'robot0_eef_quat', 'robot0_gripper_qpos')
    """

    env_name: str
    robots: tuple[str, ...]
    object_key: str = "object-state"
    horizon: int = 400
    #: The task draws nothing into its model: every reset builds the same XML, so after a reseed a soft
    #: reset gives the hard reset's initial state (tested bit for bit for NutAssemblySquare; Lift draws its
    #: cube's size). :class:`RobosuiteEnv` with ``fast_control`` then resets softly after the first reset.
    fixed_model: bool = False

    @property
    def low_dim_keys(self) -> tuple[str, ...]:
        """RoboMimic's low-dim keys: object state, then each arm's eef position, eef quaternion, gripper."""
        arms = tuple(k for i in range(len(self.robots)) for k in (
            f"robot{i}_eef_pos", f"robot{i}_eef_quat", f"robot{i}_gripper_qpos"))
        return (self.object_key, *arms)


#: The RoboMimic tasks (robomimic's env names map to these robosuite environments).
TASKS = {
    "Lift": TaskSpec("Lift", ("Panda",), horizon=200),
    "PickPlaceCan": TaskSpec("PickPlaceCan", ("Panda",), horizon=400),
    "NutAssemblySquare": TaskSpec("NutAssemblySquare", ("Panda",), horizon=400, fixed_model=True),
    "ToolHang": TaskSpec("ToolHang", ("Panda",), horizon=700),
    "TwoArmTransport": TaskSpec("TwoArmTransport", ("Panda", "Panda"), horizon=700),
}


@contextlib.contextmanager
def one_collection():
    """Frees any number of robosuite simulators with one ``gc.collect()`` instead of one each.

    robosuite's ``MjSim.free`` (called by ``env.close()``) ends with a full garbage
    collection, which walks every object of the process: 0.2-0.3 s in a process that has
    imported torch, paid once per simulator (about 4 s for a 16-env batch). Inside this
    context those collections are skipped; one runs on leaving it, so the simulators'
    memory is released as before.

    Example:
        >>> env = RobosuiteEnv("Lift", 2)
        >>> with one_collection():
        ...     for sim in env.sims:
        ...         sim.close()
    """
    from robosuite.utils import binding_utils

    real = getattr(binding_utils, "gc", None)  # robosuite 1.5.2's module-level `import gc`
    if real is not None:
        binding_utils.gc = types.SimpleNamespace(collect=lambda *args, **kwargs: 0)
    try:
        yield
    finally:
        if real is not None:
            binding_utils.gc = real
        gc.collect()


#: Closed simulators kept for reuse (``RobosuiteEnv(reuse_simulators=True)``): settings -> (simulators, observation).
_POOL: dict[tuple, list] = {}
_POOL_OBSERVATION: dict[tuple, dict] = {}


def _take_simulators(key: tuple, n: int, build) -> tuple[list, dict]:
    """``n`` simulators of the setting ``key`` (pooled ones first, then new), and a reset observation of one.

    Simulators pooled under other settings are freed first, so the pool holds one setting.
    """
    others = [k for k in _POOL if k != key]
    if others:
        with one_collection():
            for k in others:
                for sim in _POOL.pop(k):
                    sim.close()
                _POOL_OBSERVATION.pop(k, None)
    pooled = _POOL.get(key, [])
    sims, _POOL[key] = pooled[:n], pooled[n:]
    sims += [build(i) for i in range(len(sims), n)]
    if key not in _POOL_OBSERVATION:
        _POOL_OBSERVATION[key] = sims[0].reset()
    return sims, _POOL_OBSERVATION[key]


def release_simulators() -> int:
    """Frees every simulator of this process's reuse pool (``RobosuiteEnv(reuse_simulators=True)``); returns how many.

    Example:
        >>> env = RobosuiteEnv("Lift", 2, reuse_simulators=True)
        >>> env.close(); release_simulators()
        2
    """
    sims = [sim for key in list(_POOL) for sim in _POOL.pop(key)]
    _POOL_OBSERVATION.clear()
    with one_collection():
        for sim in sims:
            sim.close()
    return len(sims)


def make_robosuite(task: str, *, seed: int = 0, control_freq: int = 20, horizon: int | None = None,
                   cameras: tuple[str, ...] = (), image_size: int = 84, hard_reset: bool = True, control: str = "delta",
                   **kwargs):
    """One robosuite environment of a RoboMimic ``task`` (low-dim; cameras optional), seeded.

    ``hard_reset=True`` (robosuite's default) rebuilds the model at every reset, about
    300 ms here; ``False`` resets it in place (3 ms) but keeps what the model draws when it
    is built, e.g. Lift's cube size (2.0-2.2 cm half-width, drawn per episode otherwise),
    so it changes the initial-state distribution.
    ``control``: the arms' action space, ``"delta"`` (robosuite's default) or ``"absolute"``
    (:mod:`~rfd_torchrl.tasks.robomimic.control`; robosuite then reads its own absolute
    poses: step it with :func:`~rfd_torchrl.tasks.robomimic.control.absolute_to_robosuite`).
    ``kwargs`` go to ``robosuite.make`` (e.g. ``env_configuration`` for Transport).

    Example:
        >>> env = make_robosuite("Lift", seed=0)
        >>> sorted(env.reset())[:2]
        ['cube_pos', 'cube_quat']
    """
    if task not in TASKS:
        raise ValueError(f"unknown RoboMimic task {task!r}; expected one of {sorted(TASKS)}")
    spec = TASKS[task]
    with optional_stack("robomimic", f"the robosuite env {task!r}"):
        import robosuite

    options = dict(robots=list(spec.robots) if len(spec.robots) > 1 else spec.robots[0], has_renderer=False,
                   has_offscreen_renderer=bool(cameras), use_camera_obs=bool(cameras), use_object_obs=True,
                   reward_shaping=False, control_freq=control_freq, horizon=horizon or spec.horizon, ignore_done=True,
                   hard_reset=bool(hard_reset), seed=int(seed))
    if cameras:
        options.update(camera_names=list(cameras), camera_heights=image_size, camera_widths=image_size)
    if task == "TwoArmTransport":
        options.setdefault("env_configuration", "opposed")
    config = controller_config(spec.robots[0], control)
    if config is not None:
        options["controller_configs"] = config
    options.update(kwargs)
    with quiet():
        return robosuite.make(spec.env_name, **options)


def _reset_observation(env) -> dict:
    """``env.reset()``'s observation, with the object-to-gripper poses robosuite leaves at zero filled in.

    robosuite 1.5's reset observation holds zeros for the observables that read other
    observables' values of the same update from a cache filled after them:
    NutAssemblySquare's ``SquareNut_to_robot0_eef_pos`` and ``_quat``, seven entries of
    ``object-state``. This computes them as robosuite's sensors do (the object's pose in
    the gripper's frame, from the same observation's poses) and rebuilds the modality
    vectors that hold them; everything else is returned as robosuite gave it. The
    observables themselves are left alone: a second forced update would shift when they
    sample later observations (by up to 2 mm, in Lift too).
    """
    from robosuite.utils import transform_utils as T

    raw = env.reset()
    filled = []
    for key in [k for k in raw if k.endswith("eef_pos") and "_to_" in k]:
        obj, prefix = key[: -len("eef_pos")].rsplit("_to_", 1)
        quat_key = f"{obj}_to_{prefix}eef_quat"
        needed = (quat_key, f"{obj}_pos", f"{obj}_quat", f"{prefix}eef_pos", f"{prefix}eef_quat")
        if np.any(raw[key]) or any(k not in raw for k in needed) or np.any(raw[quat_key]):
            continue
        gripper_in_world = T.pose2mat((raw[f"{prefix}eef_pos"], raw[f"{prefix}eef_quat"]))
        pose = T.pose_in_A_to_pose_in_B(T.pose2mat((raw[f"{obj}_pos"], raw[f"{obj}_quat"])), T.pose_inv(gripper_in_world))
        raw[key], raw[quat_key] = T.mat2pose(pose)
        filled += [key, quat_key]
    for modality in {env._observables[k].modality for k in filled}:  # rebuild the vectors that hold them
        raw[modality + "-state"] = np.concatenate([np.asarray(raw[name]).reshape(-1)
                                                   for name, o in env._observables.items()
                                                   if o.modality == modality and o.is_enabled() and o.is_active()])
    return raw


def reseed(env, seed: int) -> None:
    """Reseeds robosuite's own RNG in place (its placement samplers hold a reference to it).

    Example:
        >>> env = make_robosuite("Lift")
        >>> reseed(env, 3); a = env.reset()["cube_pos"]
        >>> reseed(env, 3); bool(np.allclose(a, env.reset()["cube_pos"]))
        True
    """
    env.rng.bit_generator.state = np.random.default_rng(int(seed)).bit_generator.state


class RobosuiteEnv(EnvBase):
    """``N`` robosuite environments of one RoboMimic task as one batched TorchRL env.

    Args:
        task: a key of :data:`TASKS`.
        num_envs: ``N``.

    Keyword Args:
        obs_keys: robosuite observation keys concatenated into ``"observation"`` (default
            the task's RoboMimic low-dim keys).
        cameras: camera names whose images are added as ``("pixels", name)`` uint8
            ``[N, 3, S, S]`` (off by default; needs a GL backend: ``MUJOCO_GL=egl``).
        image_size: ``S``.
        horizon: episode length (default the task's).
        terminate_on_success: end the episode at success (RoboMimic's evaluation).
        events: optional factory of per-env event models (e.g.
            :class:`~rfd_torchrl.tasks.robomimic.demonstrators.DisplaceObject`): ``reset(rng)`` at each
            reset, then ``event(sim_env, rng) -> bool`` before every step; it may perturb the
            scene and says whether it did (``("info", "event")``). ``rng`` is seeded by the
            episode's seed.
        miss_fails: a grasp that closes the gripper on nothing (finger opening below
            ``miss_width`` metres) fails the episode (``("info", "failure")``, terminated).
        control: the arms' action space: ``"delta"`` (robosuite's default: pose changes,
            ``[-1, 1]`` for 5 cm and 0.5 rad; 7 entries per arm) or ``"absolute"`` (goal poses in
            the robot's base frame, the rotation in 6D; 10 entries per arm:
            :mod:`~rfd_torchrl.tasks.robomimic.control`).
        seed: seeds the episode seeds (:meth:`episode_seed`).
        fast_control: swap robosuite's controllers for their exact fast paths after every
            reset (:mod:`~rfd_torchrl.tasks.robomimic.fast_control`: the same simulation to the
            bit: a few percent less time per control step; hard resets that copy an earlier
            compile of the same model instead of recompiling it,
            :func:`~rfd_torchrl.tasks.robomimic.fast_control.share_compiled_models`; and soft resets
            after the first for a task whose model is fixed, ``TaskSpec.fixed_model``); ``False`` runs
            robosuite's own.
        reuse_simulators: take the simulators from this process's pool of closed ones built with
            the same settings, and give them back to it at :meth:`close` instead of freeing them
            (:func:`release_simulators` frees the pool). Every episode starts with a reseed and a
            hard reset, which rebuild the model, the robots and the controllers, so an episode is
            the same on a reused simulator as on a new one (tested); building one costs about
            0.2 s. The pool keeps the simulators of one setting (another setting frees them).
        first_index: the global index of this batch's first env (a slice of a larger
            batch in another process, :func:`~rfd_torchrl.envs.parallel.sharded_env`).

    Example:
        >>> env = RobosuiteEnv("Lift", 2, horizon=5, seed=0)
        >>> td = env.rollout(5, break_when_any_done=False)
        >>> td["next", "observation"].shape, bool(td["next", "truncated"][:, -1].all())
        (torch.Size([2, 5, 19]), True)
    """

    batch_locked = True

    def __init__(self, task: str, num_envs: int = 1, *, obs_keys: tuple[str, ...] | None = None,
                 cameras: tuple[str, ...] = (), image_size: int = 84, horizon: int | None = None,
                 terminate_on_success: bool = True, events=None, miss_fails: bool = False, miss_width: float = 0.01,
                 control: str = "delta", control_freq: int = 20, seed: int = 0, first_index: int = 0, device=None,
                 fast_control: bool = True, reuse_simulators: bool = False, **robosuite_kwargs):
        check_int("num_envs", num_envs, 1)
        if task not in TASKS:
            raise ValueError(f"unknown RoboMimic task {task!r}; expected one of {sorted(TASKS)}")
        super().__init__(batch_size=torch.Size([int(num_envs)]), device=device)
        self.task, self.spec = task, TASKS[task]
        self.num_envs = int(num_envs)
        self.first_index = check_int("first_index", first_index, 0)
        self.first_index = int(first_index)
        self.horizon = int(horizon or self.spec.horizon)
        self.terminate_on_success = bool(terminate_on_success)
        self.cameras, self.image_size = tuple(cameras), int(image_size)
        self.miss_fails, self.miss_width = bool(miss_fails), float(miss_width)
        self.control = check_control(control)
        self.fast_control = bool(fast_control)
        self.events = None if events is None else [events() for _ in range(int(num_envs))]
        self.reuse_simulators = bool(reuse_simulators)
        self._pool_key = (task, int(control_freq), self.horizon + 1, self.cameras, self.image_size, self.control,
                          repr(sorted(robosuite_kwargs.items())))
        build = lambda i: make_robosuite(task, seed=i, control_freq=control_freq, horizon=self.horizon + 1,  # noqa: E731
                                         cameras=self.cameras, image_size=self.image_size, control=control,
                                         **robosuite_kwargs)
        if self.reuse_simulators:
            self.sims, raw = _take_simulators(self._pool_key, self.num_envs, build)
        else:
            self.sims = [build(i) for i in range(self.num_envs)]
            raw = self.sims[0].reset()
        if self.fast_control:
            for sim in self.sims:
                share_compiled_models(sim)
        self.obs_keys = tuple(obs_keys or self.spec.low_dim_keys)
        missing = [k for k in self.obs_keys if k not in raw]
        if missing:
            raise KeyError(f"robosuite {task} has no observation {missing}; it has {sorted(raw)}")
        self.obs_sizes = {k: int(np.asarray(raw[k]).size) for k in self.obs_keys}
        low, high = self.sims[0].action_spec if control == "delta" else action_bounds(len(self.spec.robots), control)
        n, dim = self.num_envs, sum(self.obs_sizes.values())
        flag = lambda: Categorical(2, shape=(n, 1), dtype=torch.bool)  # noqa: E731
        obs = dict(observation=Unbounded((n, dim)), success=flag(), step_count=Unbounded((n, 1), dtype=torch.long),
                   info=Composite(event=flag(), failure=flag(), seam=Unbounded((n, 1)), shape=(n,)))
        if self.cameras:
            obs["pixels"] = Composite({c: Bounded(0, 255, (n, 3, self.image_size, self.image_size), dtype=torch.uint8)
                                       for c in self.cameras}, shape=(n,))
        self.observation_spec = Composite(**obs, shape=(n,))
        self.action_spec = Bounded(torch.as_tensor(low, dtype=torch.float32).expand(n, -1),
                                   torch.as_tensor(high, dtype=torch.float32).expand(n, -1), shape=(n, low.shape[0]))
        self.reward_spec = Unbounded((n, 1))
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=(n,))
        self._episode_index = torch.zeros(n, dtype=torch.long)  # episodes started since seeding, per env
        self._set_seed(seed)
        self._obs = torch.zeros(n, dim)
        self._pixels = {c: torch.zeros(n, 3, self.image_size, self.image_size, dtype=torch.uint8) for c in self.cameras}
        self._steps = torch.zeros(n, 1, dtype=torch.long)
        self._reset_count = torch.zeros(n, dtype=torch.long)
        self._done = torch.zeros(n, 1, dtype=torch.bool)
        self._last_action = torch.zeros(n, low.shape[0])
        self._rngs = [np.random.default_rng(0) for _ in range(n)]
        self.last_episode_seeds = torch.zeros(n, dtype=torch.long)

    # ------------------------------------------------------------------ seeding
    def _set_seed(self, seed: int | None) -> None:
        self._seed = 0 if seed is None else int(seed)
        end = self.first_index + self.num_envs
        first = torch.randint(0, 2**31 - 1, (end,), generator=torch.Generator().manual_seed(self._seed))
        self._first_seeds = first[self.first_index:]  # a prefix of one stream: the same for any slicing
        self._episode_index.zero_()

    def episode_seed(self, env: int, episode: int) -> int:
        """The seed of episode ``episode`` (0 = the first since seeding) of this batch's env ``env``.

        A function of the env seed, the env's global index ``first_index + env`` and
        ``episode`` only, whatever the actions, the reset order or the other envs: episode 0
        is the global index's draw of one ``torch.randint`` stream of the env seed, later
        episodes come from ``numpy.random.SeedSequence([seed, global index, episode])``.

        Example:
            >>> a, b = RobosuiteEnv("Lift", 3, seed=4), RobosuiteEnv("Lift", 1, seed=4, first_index=2)
            >>> a.episode_seed(2, 0) == b.episode_seed(0, 0), a.episode_seed(2, 5) == b.episode_seed(0, 5)
            (True, True)
        """
        if episode == 0:
            return int(self._first_seeds[env])
        state = np.random.SeedSequence([self._seed, self.first_index + int(env), int(episode)]).generate_state(1)
        return int(state[0] & 0x7FFFFFFF)

    # ------------------------------------------------------------------ observations
    def robosuite_action(self, action: np.ndarray) -> np.ndarray:
        """One env's action as its robosuite simulator takes it (``absolute_to_robosuite`` under absolute control)."""
        return absolute_to_robosuite(action) if self.control == "absolute" else action

    def flat_observation(self, raw: dict) -> np.ndarray:
        """robosuite's observation dict as this env's ``"observation"`` vector (``obs_keys`` concatenated)."""
        return np.concatenate([np.asarray(raw[k], dtype=np.float32).reshape(-1) for k in self.obs_keys])

    def _read(self, i: int, raw: dict) -> None:
        self._obs[i] = torch.from_numpy(self.flat_observation(raw))
        for c in self.cameras:  # robosuite renders upside down (OpenGL); flip to the usual orientation
            img = np.ascontiguousarray(raw[f"{c}_image"][::-1])
            self._pixels[c][i] = torch.from_numpy(img).permute(2, 0, 1)

    def _out(self, extra: dict) -> TensorDict:
        td = {"observation": self._obs.clone(), "step_count": self._steps.clone(), **extra}
        if self.cameras:
            td["pixels"] = {c: v.clone() for c, v in self._pixels.items()}
        return TensorDict(td, batch_size=self.batch_size)

    # ------------------------------------------------------------------ reset / step
    def _reset(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        n = self.num_envs
        mask = torch.ones(n, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(n)
        with quiet():
            for i in torch.nonzero(mask).flatten().tolist():
                seed = self.episode_seed(i, int(self._episode_index[i]))
                self._episode_index[i] += 1
                sim = self.sims[i]
                reseed(sim, seed)
                self._rngs[i] = np.random.default_rng([seed, 1])
                hard = sim.hard_reset
                soft = self.fast_control and self.spec.fixed_model and getattr(sim, "_rfd_was_reset", False)
                sim.hard_reset = hard and not soft  # the same model: a soft reset rebuilds nothing, starts the same
                self._read(i, _reset_observation(sim))
                sim.hard_reset, sim._rfd_was_reset = hard, True
                if self.fast_control:  # robosuite built new robots and controllers: swap in the exact fast paths
                    accelerate(self.sims[i])
                if self.events is not None:
                    self.events[i].reset(self._rngs[i])
                self.last_episode_seeds[i] = seed
                self._reset_count[i] += 1
        m = mask[:, None]
        self._steps = torch.where(m, 0, self._steps)
        self._done = self._done & ~m
        self._last_action = torch.where(m, 0.0, self._last_action)
        false = torch.zeros(n, 1, dtype=torch.bool)
        return self._out({"success": false.clone(),
                          "info": {"event": false.clone(), "failure": false.clone(), "seam": torch.zeros(n, 1)},
                          "done": self._done.clone(), "terminated": self._done.clone(), "truncated": false.clone()})

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self.num_envs
        live = tensordict.get("_step", None)
        live = torch.ones(n, dtype=torch.bool) if live is None else live.reshape(n)
        action = tensordict.get("action").to(torch.float32)
        success = torch.zeros(n, 1, dtype=torch.bool)
        event = torch.zeros(n, 1, dtype=torch.bool)
        failure = torch.zeros(n, 1, dtype=torch.bool)
        seam = torch.zeros(n, 1)
        actions = action.clamp(self.action_spec.space.low, self.action_spec.space.high).numpy()
        with quiet():
            for i in torch.nonzero(live).flatten().tolist():
                sim = self.sims[i]
                step = int(self._steps[i]) + 1
                if self.events is not None:
                    event[i] = bool(self.events[i](sim, self._rngs[i]))
                raw, _, _, _ = sim.step(self.robosuite_action(actions[i]))
                self._read(i, raw)
                success[i] = bool(sim._check_success())
                if self.miss_fails and not success[i]:
                    failure[i] = bool(self._missed_grasp(raw))
                if step > 1:
                    seam[i] = (action[i] - self._last_action[i]).abs().max()
        m = live[:, None]
        self._steps = torch.where(m, self._steps + 1, self._steps)
        self._last_action = torch.where(m, action, self._last_action)
        terminated = ((success & self.terminate_on_success) | failure) & m
        truncated = (self._steps >= self.horizon) & ~terminated & m
        self._done = torch.where(m, terminated | truncated, self._done)
        return self._out({"reward": success.float(), "success": success,
                          "info": {"event": event, "failure": failure, "seam": seam},
                          "done": self._done.clone(), "terminated": torch.where(m, terminated, self._done),
                          "truncated": truncated})

    def _missed_grasp(self, raw: dict) -> bool:
        """Every gripper closed to below ``miss_width`` (nothing between its fingers)."""
        widths = [float(np.abs(np.diff(np.asarray(raw[f"robot{i}_gripper_qpos"])))[0])
                  for i in range(len(self.spec.robots))]
        return min(widths) < self.miss_width

    def close(self, *, raise_if_closed: bool = True):
        sims, self.sims = getattr(self, "sims", []), []
        if getattr(self, "reuse_simulators", False) and sims:
            _POOL.setdefault(self._pool_key, []).extend(sims)
        else:
            with one_collection():
                for sim in sims:
                    sim.close()
        return super().close(raise_if_closed=raise_if_closed)
