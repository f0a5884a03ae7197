"""Scripted demonstrators and handoff-time events for the robosuite tier (no download needed).

The paper's analysis needs two properties of the demonstrations, each behind a switch
for the control experiments (as in the embedded env, ``docs/robomimic.md``):

* **a latent kept for the episode** (``non_markovian``): the demonstrator's approach
  route bends to one side, drawn once per episode from its seed, so the action at a
  state depends on which route the episode took (a non-Markovian behaviour a policy can
  only infer from its context). ``non_markovian=False`` approaches straight.
* **handoff-time events** (:class:`DisplaceObject`): the object is moved through its free
  joint shortly before the grasp, at a random moment. A policy that reacts at once
  re-approaches; one that executes a plan made before the event closes the gripper where
  the object was, and a missed grasp fails the episode (``RobosuiteEnv(miss_fails=True)``).

:meth:`RobosuiteDemonstrator.plan` gives the next actions the demonstrator would take if
nothing new happened, by running it in the real simulator from the current state and
restoring the state afterwards, so stale plans (chunked execution at delay ``d``,
:func:`~rfd_torchrl.tasks.embedded.diagnostics.demonstrator_success`) are exact.
:class:`RobosuiteDemonstrator` subclasses the tiers' one
:class:`~rfd_torchrl.tasks.demonstrator.ScriptedDemonstrator`, so the one
:class:`~rfd_torchrl.tasks.demonstrator.LateReactionRecorder` records its late reactions
to the events.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase

from rfd_torchrl import keys
from rfd_torchrl.tasks.demonstrator import ScriptedDemonstrator
from rfd_torchrl.tasks.robomimic.control import delta_to_absolute

__all__ = ["DisplaceObject", "LiftDemonstrator", "SquareDemonstrator", "RobosuiteDemonstrator", "SimSnapshot",
           "DEMONSTRATORS"]


class SimSnapshot:
    """Saves and restores a robosuite env exactly, so that a plan simulated from it can be undone.

    Saved: MuJoCo's full integration state (``mjSTATE_INTEGRATION``: positions, velocities,
    actuator controls, the solver's warm start), robosuite's step counters and its gripper
    commands, which ramp by 0.2 per step toward open or closed (``PandaGripper.format_action``).
    Without the last two, a plan across a close or a release changes the gripper's next steps
    and the solver's first iterations, so the env after :meth:`restore` would differ from the
    env before the plan (MuJoCo itself is deterministic).

    Example:
        >>> from rfd_torchrl.tasks.robomimic.env import make_robosuite
        >>> env = make_robosuite("Lift"); o = env.reset()
        >>> snap = SimSnapshot(env)
        >>> _ = env.step(np.ones(7)); snap.restore()
        >>> bool(np.allclose(env._get_observations(force_update=True)["robot0_eef_pos"], o["robot0_eef_pos"]))
        True
    """

    def __init__(self, env):
        import mujoco

        self.env, self._mujoco = env, mujoco
        self._spec = mujoco.mjtState.mjSTATE_INTEGRATION
        model, data = env.sim.model._model, env.sim.data._data
        self.state = np.empty(mujoco.mj_stateSize(model, self._spec))
        mujoco.mj_getState(model, data, self.state, self._spec)
        self.counters = (env.timestep, env.cur_time, env.done)
        self.grippers = [(g, np.array(g.current_action, copy=True)) for robot in env.robots
                         for g in robot.gripper.values()]

    def restore(self) -> None:
        """Puts the env back where it was when the snapshot was taken."""
        env = self.env
        model, data = env.sim.model._model, env.sim.data._data
        self._mujoco.mj_setState(model, data, self.state, self._spec)
        self._mujoco.mj_forward(model, data)
        env.timestep, env.cur_time, env.done = self.counters
        for gripper, action in self.grippers:
            gripper.current_action = action.copy()


@dataclass
class DisplaceObject:
    """Moves an object's free joint horizontally shortly before the grasp (a handoff-time event).

    Armed at reset with probability ``prob``; fires once, ``delay`` control steps (drawn in
    ``[0, max_delay]``) after the gripper is first just above the object (horizontal distance
    below ``trigger_distance``, between ``min_height`` and ``max_height`` higher: the last
    centimetres of the descent to the grasp), moving it by a distance in ``displacement`` in a random direction (clipped to
    ``bounds`` around the table centre).

    Example:
        >>> from rfd_torchrl.tasks.robomimic.env import make_robosuite
        >>> env = make_robosuite("Lift"); _ = env.reset()
        >>> ev = DisplaceObject(body="cube_main", joint="cube_joint0", prob=1.0, trigger_distance=10.0, max_height=10.0,
        ...                     max_delay=0)
        >>> ev.reset(np.random.default_rng(0)); before = env.sim.data.body_xpos[env.cube_body_id].copy()
        >>> ev(env, np.random.default_rng(1)), bool(np.linalg.norm(env.sim.data.body_xpos[env.cube_body_id] - before) > 0.03)
        (True, True)
    """

    body: str
    joint: str
    prob: float = 0.5
    trigger_distance: float = 0.02
    min_height: float = 0.012
    max_height: float = 0.025
    max_delay: int = 2
    displacement: tuple[float, float] = (0.05, 0.08)
    bounds: float = 0.12
    gripper_site: str = "gripper0_right_grip_site"
    trigger_site: str | None = None  # where the gripper must be above (default the body itself)
    centre: tuple[float, float] | None = None  # of the allowed region (default the table centre)

    def reset(self, rng: np.random.Generator) -> None:
        self.armed = bool(rng.uniform() < self.prob)
        self.delay = int(rng.integers(0, self.max_delay + 1))
        self.countdown = None

    def __call__(self, env, rng: np.random.Generator) -> bool:
        """Called before every control step; returns whether the event fired now."""
        if not getattr(self, "armed", False):
            return False
        sim = env.sim
        obj = (sim.data.body_xpos[sim.model.body_name2id(self.body)] if self.trigger_site is None
               else sim.data.site_xpos[sim.model.site_name2id(self.trigger_site)])
        grip = sim.data.site_xpos[sim.model.site_name2id(self.gripper_site)]
        gap = grip[2] - obj[2]
        above = np.linalg.norm((obj - grip)[:2]) < self.trigger_distance and self.min_height < gap < self.max_height
        if self.countdown is None and above:
            self.countdown = self.delay
        if self.countdown is None:
            return False
        if self.countdown > 0:
            self.countdown -= 1
            return False
        self.armed = False
        qpos = sim.data.get_joint_qpos(self.joint).copy()
        angle = rng.uniform(0, 2 * np.pi)
        dist = rng.uniform(*self.displacement)
        centre = np.asarray(self.centre if self.centre is not None else env.model.mujoco_arena.table_offset[:2])
        xy = qpos[:2] + dist * np.array([np.cos(angle), np.sin(angle)])
        qpos[:2] = centre + np.clip(xy - centre, -self.bounds, self.bounds)
        sim.data.set_joint_qpos(self.joint, qpos)
        sim.data.set_joint_qvel(self.joint, np.zeros(6))
        sim.forward()
        return True


class RobosuiteDemonstrator(ScriptedDemonstrator):
    """Base of the robosuite demonstrators: per-env numpy controllers on a :class:`RobosuiteEnv`.

    Reads ``"observation"`` ``[N, D]`` and ``"step_count"``, writes ``"action"`` ``[N, A]``.
    Subclasses implement :meth:`control` (one env, one step, from the parsed observation and
    the episode's memory ``mem``) and :meth:`new_episode` (the memory drawn from the
    episode's seed: the latent and the noise stream). ``control`` must not change ``mem``
    (beyond drawing noise): everything else is read from the observation, so that a plan
    simulated ahead and the chunk later executed from it agree.

    The hooks of :class:`~rfd_torchrl.tasks.demonstrator.ScriptedDemonstrator`, per env
    (:meth:`refresh_env`, :meth:`act_env`) and batched: an event is the env's
    ``("info", "event")`` flag (not on an episode's first step), and the stale route is
    the demonstrator's action for the observation with the object put back at its pose
    before the event (``object_pose``, set by the subclass), as a plan made before it
    would go on.

    Example:
        >>> from rfd_torchrl.tasks.robomimic.env import RobosuiteEnv
        >>> env = RobosuiteEnv("Lift", 2, seed=0); td = env.reset()
        >>> demo = LiftDemonstrator(env); demo.refresh()
        >>> demo.act(td).shape, demo.events(td).flatten().tolist(), demo.episode_index().flatten().tolist()
        (torch.Size([2, 7]), [False, False], [1, 1])
    """

    in_keys = ["observation", "step_count"]
    out_keys = ["action"]
    #: Where the object the events move sits in ``"object-state"`` (position and quaternion).
    object_pose: slice | None = None

    def __init__(self, env, *, non_markovian: bool = True, noise_std: float = 0.05, seed: int = 0):
        super().__init__()
        self.env = env
        self.non_markovian, self.noise_std, self.seed = bool(non_markovian), float(noise_std), int(seed)
        self.table_z = float(env.sims[0].model.mujoco_arena.table_offset[2])
        n = env.num_envs
        self.mem = [None] * n
        self._episode = [None] * n
        offsets, start = {}, 0
        for k in env.obs_keys:
            offsets[k] = (start, start + env.obs_sizes[k])
            start += env.obs_sizes[k]
        self.offsets = offsets
        # event tracking for late reactions: the object's pose at the previous step, before the event, kept
        self._last: list[np.ndarray | None] = [None] * n
        self._last_episode: list[tuple | None] = [None] * n
        self._before: list[np.ndarray | None] = [None] * n
        self.ghost: list[np.ndarray | None] = [None] * n

    def parse(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """The flat observation of one env as ``{obs key: values}``."""
        return {k: obs[a:b] for k, (a, b) in self.offsets.items()}

    def new_episode(self, rng: np.random.Generator) -> dict:
        """The memory of a new episode, drawn from ``rng`` (seeded by the demonstrator's and the episode's seeds)."""
        raise NotImplementedError

    def control(self, o: dict[str, np.ndarray], mem: dict) -> np.ndarray:
        """The noise-free action of one env (7 per arm, in ``[-1, 1]`` before clipping) from its parsed observation."""
        raise NotImplementedError

    gain = 10.0
    side_offset = 0.6
    descent_speed = 0.1  # action units (x 5 cm per step): the last 5 cm take about 10 steps

    def approach(self, a: np.ndarray, point: np.ndarray, eef: np.ndarray, mem: dict, *, near: float) -> np.ndarray:
        """Fills ``a`` (gripper open) to reach ``point``: down slowly once within ``near`` horizontally,
        otherwise above it along the route bent to the episode's side ``mem["side"]``.

        The target is raised by half the horizontal distance and shifted perpendicular to the
        eef-to-point direction by ``side_offset`` times it, so routes are arcs meeting above
        the point.
        """
        rel = point - eef
        xy = float(np.linalg.norm(rel[:2]))
        if xy < near:
            a[:3] = np.clip((point + np.array([0.0, 0.0, -0.005]) - eef) * self.gain, -1.0, 1.0)
            a[2] = max(a[2], -self.descent_speed)
        else:
            perp = np.array([-rel[1], rel[0], 0.0]) / max(xy, 1e-6)
            target = point + np.array([0.0, 0.0, 0.05 + 0.5 * min(xy, 0.1)]) \
                + mem["side"] * self.side_offset * min(xy, 0.15) * perp
            a[:3] = np.clip((target - eef) * self.gain, -1.0, 1.0)
        a[6] = -1.0
        return a

    def refresh_env(self, i: int) -> None:
        """Draws env ``i``'s episode memory when it started a new episode (an episode: its seed and reset count)."""
        seed = int(self.env.last_episode_seeds[i])
        key = (seed, int(self.env._reset_count[i]))
        if self._episode[i] != key:
            self._episode[i] = key
            self.mem[i] = self.new_episode(np.random.default_rng([self.seed, seed]))

    def act_env(self, i: int, obs: np.ndarray, noise: bool = True) -> np.ndarray:
        """Env ``i``'s action for the flat observation ``obs``: :meth:`control`, the episode's noise, clipped."""
        self.refresh_env(i)
        mem = self.mem[i]
        a = self.control(self.parse(obs), mem)
        if noise and self.noise_std > 0:
            a[:-1] = a[:-1] + self.noise_std * mem["noise"].standard_normal(len(a) - 1)
        a = np.clip(a, -1.0, 1.0)
        if self.env.control == "absolute":  # the goal this delta sets, as an absolute pose: the same motion
            a = delta_to_absolute(self.env.sims[i], a).astype(np.float32)
        return a

    # ------------------------------------------------ the batched hooks of ScriptedDemonstrator
    def episode_index(self) -> torch.Tensor:
        """The env's reset counts ``[N, 1]``."""
        return self.env._reset_count[:, None].clone()

    def refresh(self) -> None:
        """:meth:`refresh_env` for every env."""
        for i in range(self.env.num_envs):
            self.refresh_env(i)

    def act(self, tensordict: TensorDictBase, *, noise: bool = True) -> torch.Tensor:
        """The actions ``[N, A]`` (float32) for ``tensordict["observation"]`` (:meth:`act_env` per env)."""
        obs = tensordict.get("observation").numpy()
        return torch.as_tensor(np.stack([self.act_env(i, obs[i], noise) for i in range(obs.shape[0])]),
                               dtype=torch.float32)

    def check_late_reactions(self) -> None:
        """Refuses a demonstrator class that does not say where its object's pose is."""
        if self.object_pose is None:
            raise ValueError(f"{type(self).__name__} does not say where its object's pose is (object_pose); "
                             "set it to the object's slice of 'object-state' to record late reactions")

    def _pose_slice(self) -> slice:
        self.check_late_reactions()
        start = self.offsets["object-state"][0]
        return slice(start + self.object_pose.start, start + self.object_pose.stop)

    def events(self, tensordict: TensorDictBase) -> torch.Tensor:
        """``[N, 1]``: the env's ``("info", "event")`` fired in the step that led here (not on an episode's first step)."""
        pose = self._pose_slice()
        obs = tensordict.get("observation").numpy()
        event = tensordict.get(keys.EVENT, None)
        fired = np.zeros(obs.shape[0], dtype=bool) if event is None else event.reshape(-1).numpy()
        out = np.zeros(obs.shape[0], dtype=bool)
        for i in range(obs.shape[0]):
            self.refresh_env(i)
            if self._last_episode[i] != self._episode[i]:  # a new episode: no pose before it
                self._last_episode[i], self._last[i] = self._episode[i], None
            out[i] = bool(fired[i]) and self._last[i] is not None
            self._before[i] = self._last[i]
            self._last[i] = obs[i, pose].copy()
        return torch.from_numpy(out)[:, None]

    def freeze(self, started: torch.Tensor) -> None:
        """Keeps the object's pose before the event for the envs whose late reaction starts now."""
        for i in started.reshape(-1).nonzero().flatten().tolist():
            self.ghost[i] = self._before[i]

    def stale_act(self, tensordict: TensorDictBase, late: torch.Tensor) -> torch.Tensor:
        """For the envs in ``late``: the action for the observation with the object at its kept pose (noise drawn)."""
        pose = self._pose_slice()
        obs = tensordict.get("observation").numpy()
        out = np.zeros((obs.shape[0], self.env.action_spec.shape[-1]), dtype=np.float32)
        for i in late.reshape(-1).nonzero().flatten().tolist():
            stale_obs = obs[i].copy()
            stale_obs[pose] = self.ghost[i]
            out[i] = self.act_env(i, stale_obs)
        return torch.from_numpy(out)

    def plan(self, horizon: int, prefix: torch.Tensor | None = None, *, noise: bool = True) -> torch.Tensor:
        """The next ``horizon`` actions ``[N, horizon, A]`` if nothing new happened (simulated, then undone).

        With ``prefix`` ``[N, d, A]`` the first ``d`` actions are the prefix and the plan
        continues from where they lead. Events are not applied inside a plan.
        """
        n = self.env.num_envs
        d = 0 if prefix is None else prefix.shape[1]
        out = np.zeros((n, int(horizon), self.env.action_spec.shape[-1]), dtype=np.float32)
        for i, sim in enumerate(self.env.sims):
            self.refresh_env(i)
            snap, noise_state = SimSnapshot(sim), self.mem[i]["noise"].bit_generator.state
            obs = self.env._obs[i].numpy()
            for j in range(int(horizon)):
                a = prefix[i, j].numpy() if j < d else self.act_env(i, obs, noise)
                out[i, j] = a
                raw, *_ = sim.step(self.env.robosuite_action(a))
                obs = self.env.flat_observation(raw)
            snap.restore()
            self.mem[i]["noise"].bit_generator.state = noise_state  # a plan is what it would do next
        return torch.from_numpy(out)


class LiftDemonstrator(RobosuiteDemonstrator):
    """Lift: approach above the cube on a route bent to the episode's side, descend, close, lift.

    Route: the target is above the cube, raised and shifted sideways (perpendicular to the
    horizontal eef-to-cube direction, to the episode's side ``c = +-1``) in proportion to the
    remaining distance, so routes are arcs that bend left or right and meet above the cube.
    Everything but the side is a function of the observation (the demonstrator keeps no
    other memory), so after an event it re-approaches the cube where it now is, and its
    plans stay valid under chunked execution.

    Example:
        >>> from rfd_torchrl.tasks.robomimic.env import RobosuiteEnv
        >>> env = RobosuiteEnv("Lift", 2, seed=0)
        >>> demo = LiftDemonstrator(env)
        >>> td = env.rollout(120, demo, break_when_any_done=False, break_when_all_done=True)
        >>> bool(td["next", "success"].any(1).all())
        True
    """

    grasp_width = 0.046  # finger opening (m) once closed on the 4.0-4.4 cm cube
    yaw_gain = 2.0
    object_pose = slice(0, 7)  # the cube's position and quaternion in "object-state"

    def new_episode(self, rng):
        return {"side": (1.0 if rng.uniform() < 0.5 else -1.0) if self.non_markovian else 0.0, "noise": rng}

    def control(self, o, mem):
        cube, cube_yaw = o["object-state"][:3], _yaw(o["object-state"][3:7])
        eef = o["robot0_eef_pos"]
        width = _width(o["robot0_gripper_qpos"])
        a = np.zeros(7)
        turn = _wrap(cube_yaw - _yaw(o["robot0_eef_quat"]), np.pi / 2)  # fingers square to the cube's faces
        a[5] = np.clip(self.yaw_gain * turn, -1.0, 1.0)
        rel = cube - eef
        xy = float(np.linalg.norm(rel[:2]))
        between = xy < 0.012 and rel[2] > -0.015
        if cube[2] > self.table_z + 0.035 and width < 0.05:  # lifted: keep lifting
            a[2], a[5], a[6] = 1.0, 0.0, 1.0
            return a
        if between:  # the cube is between the fingers: close, and lift once they hold it
            a[5], a[6] = 0.0, 1.0
            if width < self.grasp_width:
                a[2] = 1.0
            return a
        return self.approach(a, cube, eef, mem, near=0.015)  # (fingers open again if the cube left them)


def _yaw(quat_xyzw: np.ndarray) -> float:
    """Heading of a frame's x axis in the world (robosuite quaternions are ``x, y, z, w``)."""
    x, y, z, w = quat_xyzw
    return float(np.arctan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z)))


def _width(gripper_qpos: np.ndarray) -> float:
    """Finger opening in metres from the two finger joints."""
    return float(abs(gripper_qpos[0] - gripper_qpos[1]))


def _wrap(angle: float, period: float = 2 * np.pi) -> float:
    """``angle`` wrapped to ``[-period / 2, period / 2)``."""
    return float((angle + period / 2) % period - period / 2)


def _rotation(quat_xyzw: np.ndarray) -> np.ndarray:
    """Rotation matrix (columns: the frame's axes in the world) of an ``x, y, z, w`` quaternion."""
    x, y, z, w = np.asarray(quat_xyzw, dtype=np.float64) / max(float(np.linalg.norm(quat_xyzw)), 1e-9)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


class SquareDemonstrator(RobosuiteDemonstrator):
    """NutAssemblySquare (RoboMimic's Square): grasp the nut's handle, carry the nut over the square peg, let go.

    Approach: the grasp point lies ``grasp_offset`` along the nut's own x axis, on the handle's outer half (the
    fingers clear the ring). The gripper turns so that its fingers close across the handle (its yaw = the nut's,
    modulo a half turn) and comes down on a cone over the grasp point (lower as it gets nearer), along a route
    bent to the episode's side; it starts closing in the last ``close_height`` of the descent (the fingers take
    7 steps to reach the handle). Carry: holding the handle, it lifts the nut ``clearance`` above the peg's top
    (keeping ``keep_off`` away from the peg until then), turns it so that the handle points to -x or -y (square
    to the peg, where the arm reaches), brings the nut's centre (the hole's) within ``align_tol`` of the peg
    just above its top, lowers it and lets go once the peg is in the hole: the nut slides to the table
    (robosuite's success: its centre within 3 cm of the peg, below table + 5 cm, the gripper away). The
    gripper is kept vertical (robosuite's delta controller lets a tilt add up, and a nut held tilted jams on
    the peg). Far moves saturate (about 1.25 cm per step); a successful episode takes about 100 steps.

    The two properties the analysis needs, as for :class:`LiftDemonstrator`:

    * **the latent**: the approach bends to the episode's side ``mem["side"]``, drawn once from its seed (the
      only memory besides the noise stream; ``non_markovian=False``: straight). Everything else is read from
      the observation, so after an event it approaches the nut where it now is, and :meth:`plan` is exact
      (:class:`SimSnapshot` restores the gripper's command ramp, which the grasp and the release span).
    * **the event** (:data:`DEMONSTRATORS`): the nut is moved 5-8 cm when the gripper is 2-3 cm above the
      handle, just before the fingers start closing. Reacting at once, the demonstrator re-approaches and
      succeeds; a plan made before the event closes the gripper where the handle was, and the fingers close
      on nothing within 11 steps: a missed grasp (``RobosuiteEnv(miss_fails=True)``) at delay ``d = 10``.

    Example:
        >>> from rfd_torchrl.tasks.robomimic.env import RobosuiteEnv
        >>> env = RobosuiteEnv("NutAssemblySquare", 1, seed=0)
        >>> demo = SquareDemonstrator(env)
        >>> td = env.reset()
        >>> plan = demo.plan(3)  # what it does next, simulated and undone
        >>> actions = []
        >>> for _ in range(3):
        ...     td = demo(td)
        ...     actions.append(td["action"])
        ...     td = env.step(td)["next"]
        >>> bool(torch.allclose(torch.stack(actions, 1), plan)), demo.mem[0]["side"] in (-1.0, 1.0)
        (True, True)
    """

    object_pose = slice(7, 14)  # the nut's position and quaternion in "object-state"
    gain = 10.0  # far moves (saturated beyond 10 cm)
    near_gain = 25.0  # the last 3 cm to the handle and over the peg
    lift_gain = 25.0
    yaw_gain = 2.0
    level_gain = 2.0  # keeps the gripper's axis vertical
    grasp_offset = 0.062  # grasp point along the nut's x axis: the handle's outer half (ring edge 0.044, end 0.079)
    grasp_height = 0.002  # grip site above the grasp point when closing
    close_height = 0.012  # the fingers start closing this high above the grasp point, still going down
    grasp_width = 0.04  # finger opening (m) below which the fingers hold the 3.2 cm handle (0.031 measured)
    cone = 2.0  # approach: height above the grasp point per metre of horizontal distance
    peg = np.array([0.23, 0.10])  # robosuite's square peg (peg1), fixed
    peg_top = 0.13  # the peg's top above the table (peg1 spans table - 0.07 .. table + 0.13)
    nut_half = 0.01  # half the nut's thickness
    clearance = 0.03  # the nut's bottom above the peg top while it is carried over
    keep_off = 0.09  # horizontal nut-to-peg distance kept until the nut is that high
    hover = 0.006  # the nut's bottom above the peg top while it is aligned over it
    align_tol = 0.004  # horizontal nut-to-peg error (m) below which the nut goes down (the hole leaves 6.75 mm)
    descent_max = 0.6  # action units: the nut goes down at up to 7 mm per step
    sink = 0.02  # target of the nut's centre above the table when going down the peg
    release_depth = 0.003  # the nut is let go once its bottom is this far below the peg's top
    rise_speed = 0.3
    handle_yaws = (np.pi, -np.pi / 2)  # the handle's heading over the peg: -x or -y (the arm reaches there)

    def new_episode(self, rng):
        return {"side": (1.0 if rng.uniform() < 0.5 else -1.0) if self.non_markovian else 0.0, "noise": rng}

    def control(self, o, mem):
        obj = o["object-state"]  # robosuite's order: nut-to-eef position and quaternion, nut position and quaternion
        nut, rot = obj[7:10].astype(np.float64), _rotation(obj[10:14])
        nut_yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
        eef, eef_rot = o["robot0_eef_pos"].astype(np.float64), _rotation(o["robot0_eef_quat"])
        width = _width(o["robot0_gripper_qpos"])
        grasp = nut + self.grasp_offset * rot[:, 0]  # on the handle, tilt included
        a = np.zeros(7)
        held = width < self.grasp_width and np.linalg.norm(grasp - eef) < 0.025  # holding the handle
        # keep the gripper's axis vertical (robosuite's delta control lets a tilt add up)
        a[3:5] = np.clip(self.level_gain * np.array([-eef_rot[1, 2], eef_rot[0, 2]]), -1.0, 1.0)
        top = self.table_z + self.peg_top  # of the peg
        if np.linalg.norm(nut[:2] - self.peg) < 0.015 and nut[2] - self.nut_half < top - self.release_depth:
            a[6] = -1.0  # around the peg: let go (it slides down); down with it while the fingers open, then up
            a[2] = self.rise_speed if width > self.grasp_width + 0.008 else -self.descent_max
            return a
        if held:
            return self._carry(a, nut, nut_yaw, top)
        yaw_err = _wrap(nut_yaw - _yaw(o["robot0_eef_quat"]), np.pi)  # fingers across the handle (closing along
        a[5] = np.clip(self.yaw_gain * yaw_err, -1.0, 1.0)  # the nut's y axis)
        point = grasp + np.array([0.0, 0.0, self.grasp_height])
        # the lower finger (they sit along the gripper's y axis) stays above the table when the gripper tilts
        point[2] = max(point[2], self.table_z + 0.011 + (width / 2 + 0.01) * abs(eef_rot[2, 1]))
        rel = point - eef
        xy = float(np.linalg.norm(rel[:2]))
        along, across = float(rel[:2] @ rot[:2, 0]), abs(float(rel[:2] @ rot[:2, 1]))  # > 0: eef nearer the ring
        # at the handle (within the last 1.2 cm of the descent: the fingers take 7 steps to close on it)
        at = -0.01 < along < 0.005 and across < 0.012 and -self.close_height < rel[2] < 0.004 and abs(yaw_err) < 0.1
        closing = (width < 0.0775 and -0.013 < along < 0.0075 and across < 0.016
                   and rel[2] > -self.close_height - 0.003)  # closing began: go on while the handle stays there
        if at or closing:  # at the handle: close
            a[:3] = np.clip(rel * self.near_gain, -1.0, 1.0)
            a[5], a[6] = 0.0, 1.0
            return a
        perp = np.array([-rel[1], rel[0], 0.0]) / max(xy, 1e-6)
        up = min(0.1, self.cone * max(xy - 0.004, 0.0) + 0.15 * max(abs(yaw_err) - 0.05, 0.0))
        bend = self.side_offset * min(xy, 0.15) * min(1.0, max(0.0, xy - 0.03) / 0.05)  # straight in the last 3 cm
        target = point + np.array([0.0, 0.0, up]) + mem["side"] * bend * perp
        gain = self.near_gain if xy < 0.03 else self.gain
        a[:3] = np.clip((target - eef) * gain, -1.0, 1.0)
        a[6] = -1.0
        return a

    def _carry(self, a, nut, nut_yaw, top):
        """Holding the handle: nut over the peg (its hole square to the peg) above the peg's top, then down."""
        a[6] = 1.0
        turn = min((_wrap(f - nut_yaw) for f in self.handle_yaws), key=abs)  # to the nearest allowed heading
        a[5] = np.clip(self.yaw_gain * turn, -1.0, 1.0)  # (the peg's faces are along the world axes)
        off = nut[:2] - self.peg
        e = float(np.linalg.norm(off))
        high = top + self.nut_half + self.clearance  # nut centre height to pass over the peg
        goal = self.peg
        if e < self.align_tol and abs(turn) < 0.1:  # over the peg and square to it: down
            z = self.table_z + self.sink
        elif e < 0.015:  # nearly over it: align just above its top (or where it is, if already around it)
            z = top + self.nut_half + self.hover if nut[2] - self.nut_half > top - 0.002 else float(nut[2])
        else:
            z = high
            if nut[2] < high - 0.01 and e < self.keep_off:  # too low to pass over the peg yet
                goal = self.peg + off / e * self.keep_off
        err = goal - nut[:2]
        gain = self.near_gain if e < 0.03 else self.gain
        a[:2] = np.clip(err * gain, -1.0, 1.0)
        a[2] = np.clip((z - nut[2]) * self.lift_gain, -self.descent_max, 1.0)
        return a


#: Task -> (demonstrator class, event factory).
DEMONSTRATORS = {
    "Lift": (LiftDemonstrator, lambda: DisplaceObject(body="cube_main", joint="cube_joint0")),
    "NutAssemblySquare": (SquareDemonstrator, lambda: DisplaceObject(
        body="SquareNut_main", joint="SquareNut_joint0", trigger_site="SquareNut_handle_site", prob=0.75,
        trigger_distance=0.03, min_height=0.02, max_height=0.03, max_delay=0, centre=(-0.08, 0.16), bounds=0.08)),
}
