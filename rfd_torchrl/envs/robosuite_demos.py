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

:meth:`ScriptedDemonstrator.plan` gives the next actions the demonstrator would take if
nothing new happened, by running it in the real simulator from the current state and
restoring the state afterwards, so stale plans (chunked execution at delay ``d``,
:func:`~rfd_torchrl.eval.hazards.demonstrator_success`) are exact.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["DisplaceObject", "LiftDemonstrator", "SquareDemonstrator", "ScriptedDemonstrator", "SimSnapshot",
           "DEMONSTRATORS"]


class SimSnapshot:
    """Saves and restores a robosuite env's physics and step counters (exact: MuJoCo is deterministic).

    Example:
        >>> from rfd_torchrl.envs.robosuite import make_robosuite
        >>> env = make_robosuite("Lift"); o = env.reset()
        >>> snap = SimSnapshot(env)
        >>> _ = env.step(np.ones(7)); snap.restore()
        >>> bool(np.allclose(env._get_observations(force_update=True)["robot0_eef_pos"], o["robot0_eef_pos"]))
        True
    """

    def __init__(self, env):
        self.env = env
        self.state = env.sim.get_state().flatten().copy()
        self.counters = (env.timestep, env.cur_time, env.done)

    def restore(self) -> None:
        env = self.env
        env.sim.set_state_from_flattened(self.state)
        env.sim.forward()
        env.timestep, env.cur_time, env.done = self.counters


@dataclass
class DisplaceObject:
    """Moves an object's free joint horizontally shortly before the grasp (a handoff-time event).

    Armed at reset with probability ``prob``; fires once, ``delay`` control steps (drawn in
    ``[0, max_delay]``) after the gripper is first just above the object (horizontal distance
    below ``trigger_distance``, between ``min_height`` and ``max_height`` higher: the last
    centimetres of the descent to the grasp), moving it by a distance in ``displacement`` in a random direction (clipped to
    ``bounds`` around the table centre).

    Example:
        >>> from rfd_torchrl.envs.robosuite import make_robosuite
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


class ScriptedDemonstrator(TensorDictModuleBase):
    """Base of the robosuite demonstrators: per-env numpy controllers on a :class:`RobosuiteEnv`.

    Reads ``"observation"`` ``[N, D]`` and ``"step_count"``, writes ``"action"`` ``[N, A]``.
    Subclasses implement :meth:`act` (one env, one step, from the parsed observation and the
    episode's memory ``mem``) and :meth:`new_episode` (the memory drawn from the episode's
    seed: the latent and the noise stream). ``act`` must not change ``mem`` (beyond drawing
    noise): everything else is read from the observation, so that a plan simulated ahead
    and the chunk later executed from it agree.
    """

    in_keys = ["observation", "step_count"]
    out_keys = ["action"]

    def __init__(self, env, *, non_markovian: bool = True, noise_std: float = 0.05, seed: int = 0):
        super().__init__()
        self.env = env
        self.non_markovian, self.noise_std, self.seed = bool(non_markovian), float(noise_std), int(seed)
        self.table_z = float(env.sims[0].model.mujoco_arena.table_offset[2])
        self.mem = [None] * env.num_envs
        self._episode = [None] * env.num_envs
        offsets, start = {}, 0
        for k in env.obs_keys:
            offsets[k] = (start, start + env.obs_sizes[k])
            start += env.obs_sizes[k]
        self.offsets = offsets

    def parse(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        return {k: obs[a:b] for k, (a, b) in self.offsets.items()}

    def new_episode(self, rng: np.random.Generator) -> dict:
        raise NotImplementedError

    def act(self, o: dict[str, np.ndarray], mem: dict) -> np.ndarray:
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

    def _refresh(self, i: int) -> None:
        seed = int(self.env.last_episode_seeds[i])
        key = (seed, int(self.env._reset_count[i]))
        if self._episode[i] != key:
            self._episode[i] = key
            self.mem[i] = self.new_episode(np.random.default_rng([self.seed, seed]))

    def _action(self, i: int, obs: np.ndarray, noise: bool = True) -> np.ndarray:
        self._refresh(i)
        mem = self.mem[i]
        a = self.act(self.parse(obs), mem)
        if noise and self.noise_std > 0:
            a[:-1] = a[:-1] + self.noise_std * mem["noise"].standard_normal(len(a) - 1)
        return np.clip(a, -1.0, 1.0)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation").numpy()
        actions = np.stack([self._action(i, obs[i]) for i in range(obs.shape[0])])
        return tensordict.set("action", torch.as_tensor(actions, dtype=torch.float32))

    def plan(self, horizon: int, prefix: torch.Tensor | None = None, *, noise: bool = True) -> torch.Tensor:
        """The next ``horizon`` actions ``[N, horizon, A]`` if nothing new happened (simulated, then undone).

        With ``prefix`` ``[N, d, A]`` the first ``d`` actions are the prefix and the plan
        continues from where they lead. Events are not applied inside a plan.
        """
        n = self.env.num_envs
        d = 0 if prefix is None else prefix.shape[1]
        out = np.zeros((n, int(horizon), self.env.action_spec.shape[-1]), dtype=np.float32)
        for i, sim in enumerate(self.env.sims):
            self._refresh(i)
            snap, noise_state = SimSnapshot(sim), self.mem[i]["noise"].bit_generator.state
            obs = self.env._obs[i].numpy()
            for j in range(int(horizon)):
                a = prefix[i, j].numpy() if j < d else self._action(i, obs, noise)
                out[i, j] = a
                raw, *_ = sim.step(a)
                obs = self.env.flat_observation(raw)
            snap.restore()
            self.mem[i]["noise"].bit_generator.state = noise_state  # a plan is what it would do next
        return torch.from_numpy(out)


class LiftDemonstrator(ScriptedDemonstrator):
    """Lift: approach above the cube on a route bent to the episode's side, descend, close, lift.

    Route: the target is above the cube, raised and shifted sideways (perpendicular to the
    horizontal eef-to-cube direction, to the episode's side ``c = +-1``) in proportion to the
    remaining distance, so routes are arcs that bend left or right and meet above the cube.
    Everything but the side is a function of the observation (the demonstrator keeps no
    other memory), so after an event it re-approaches the cube where it now is, and its
    plans stay valid under chunked execution.

    Example:
        >>> from rfd_torchrl.envs.robosuite import RobosuiteEnv
        >>> env = RobosuiteEnv("Lift", 2, seed=0)
        >>> demo = LiftDemonstrator(env)
        >>> td = env.rollout(120, demo, break_when_any_done=False, break_when_all_done=True)
        >>> bool(td["next", "success"].any(1).all())
        True
    """

    grasp_width = 0.046  # finger opening (m) once closed on the 4.0-4.4 cm cube
    yaw_gain = 2.0

    def new_episode(self, rng):
        return {"side": (1.0 if rng.uniform() < 0.5 else -1.0) if self.non_markovian else 0.0, "noise": rng}

    def act(self, o, mem):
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


class SquareDemonstrator(ScriptedDemonstrator):
    """NutAssemblySquare (**unfinished**): grasp the handle, carry the nut over the square peg, lower, release.

    Status (2026-12-15): it approaches, turns to the handle, grasps, lifts and carries the
    nut square over the peg, but the nut comes to rest on the peg's top instead of sliding
    down it (0 of 8 episodes succeed), so it is not registered in :data:`DEMONSTRATORS`
    and the robosuite tier's Square task is still open (``docs/robomimic.md``).

    The handle lies ``handle_offset`` along the nut's own x axis; the gripper turns so its
    fingers close across it (yaw = the nut's, modulo a half turn), descends, closes and
    lifts; it then carries the nut so that its centre is over the peg while turning it to
    the peg's square (the nut's yaw to a multiple of a quarter turn), lowers it onto the peg
    and releases. The approach route bends to the episode's side (the latent), as in
    :class:`LiftDemonstrator`; a nut that is dropped or moved is approached again. As for
    Lift, the side is its only memory.

    Example:
        >>> from rfd_torchrl.envs.robosuite import RobosuiteEnv
        >>> env = RobosuiteEnv("NutAssemblySquare", 1, seed=0)
        >>> td = env.rollout(5, SquareDemonstrator(env))
        >>> td["action"].shape
        torch.Size([1, 5, 7])
    """

    yaw_gain = 2.0
    handle_offset = 0.054  # metres along the nut's x axis (robosuite's square nut model)
    peg = np.array([0.23, 0.10])  # robosuite's square peg (peg1), fixed
    carry_height = 0.12  # above the resting height of the nut
    nut_rest_height = 0.01  # the nut's centre above the table top when it lies flat
    release_height = 0.115  # the nut is let go this high above the table, over the peg
    grasp_width = 0.035  # finger opening (m) once closed on the handle

    def new_episode(self, rng):
        return {"side": (1.0 if rng.uniform() < 0.5 else -1.0) if self.non_markovian else 0.0, "noise": rng}

    def act(self, o, mem):
        obj = o["object-state"]  # robosuite's order: nut-to-eef position and quaternion, nut position and quaternion
        nut, nut_yaw = obj[7:10], _yaw(obj[10:14])
        eef, eef_yaw = o["robot0_eef_pos"], _yaw(o["robot0_eef_quat"])
        width = _width(o["robot0_gripper_qpos"])
        handle = nut + self.handle_offset * np.array([np.cos(nut_yaw), np.sin(nut_yaw), 0.0])
        rest_z = self.table_z + self.nut_rest_height
        a = np.zeros(7)
        rel = handle - eef
        xy = float(np.linalg.norm(rel[:2]))
        if np.linalg.norm(nut[:2] - self.peg) < 0.012 and nut[2] < self.table_z + self.release_height:
            # over the peg and low enough to slide down it: open and rise
            a[2], a[6] = 0.5, -1.0
            return a
        if width < self.grasp_width and np.linalg.norm(rel) < 0.03:  # holding the handle: carry, align, lower
            a[6] = 1.0
            quarter = _wrap(-nut_yaw, np.pi / 2)
            a[5] = np.clip(self.yaw_gain * quarter, -1.0, 1.0)
            target = eef + np.r_[self.peg - nut[:2], 0.0]
            aligned = np.linalg.norm(self.peg - nut[:2]) < 0.004 and abs(quarter) < 0.03
            target[2] = rest_z + (0.0 if aligned else self.carry_height) + (eef[2] - nut[2])
            a[:3] = np.clip((target - eef) * self.gain, -1.0, 1.0)
            if aligned:
                a[2] = max(a[2], -self.descent_speed)
            return a
        a[5] = np.clip(self.yaw_gain * _wrap(nut_yaw - eef_yaw, np.pi), -1.0, 1.0)
        if xy < 0.008 and rel[2] > -0.01 and abs(_wrap(nut_yaw - eef_yaw, np.pi)) < 0.1:
            a[5], a[6] = 0.0, 1.0  # at the handle: close and hold still
            return a
        return self.approach(a, handle, eef, mem, near=0.012)


#: Task -> (demonstrator class, event factory).
DEMONSTRATORS = {
    "Lift": (LiftDemonstrator, lambda: DisplaceObject(body="cube_main", joint="cube_joint0")),
}
# NutAssemblySquare joins when SquareDemonstrator completes the task, with
# DisplaceObject(body="SquareNut_main", joint="SquareNut_joint0", trigger_site="SquareNut_handle_site",
#                centre=(-0.11, 0.17), bounds=0.06).
