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

__all__ = ["DisplaceObject", "LiftDemonstrator", "ScriptedDemonstrator", "SimSnapshot", "DEMONSTRATORS"]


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
    ``[0, max_delay]``) after the gripper is first above the object (horizontal distance
    below ``trigger_distance``, at least ``min_height`` higher: the descent to the grasp has
    begun), moving it by a distance in ``displacement`` in a random direction (clipped to
    ``bounds`` around the table centre).

    Example:
        >>> from rfd_torchrl.envs.robosuite import make_robosuite
        >>> env = make_robosuite("Lift"); _ = env.reset()
        >>> ev = DisplaceObject(body="cube_main", joint="cube_joint0", prob=1.0, trigger_distance=10.0, max_delay=0)
        >>> ev.reset(np.random.default_rng(0)); before = env.sim.data.body_xpos[env.cube_body_id].copy()
        >>> ev(env, np.random.default_rng(1)), bool(np.linalg.norm(env.sim.data.body_xpos[env.cube_body_id] - before) > 0.03)
        (True, True)
    """

    body: str
    joint: str
    prob: float = 0.5
    trigger_distance: float = 0.02
    min_height: float = 0.02
    max_delay: int = 2
    displacement: tuple[float, float] = (0.05, 0.08)
    bounds: float = 0.12
    gripper_site: str = "gripper0_right_grip_site"

    def reset(self, rng: np.random.Generator) -> None:
        self.armed = bool(rng.uniform() < self.prob)
        self.delay = int(rng.integers(0, self.max_delay + 1))
        self.countdown = None

    def __call__(self, env, rng: np.random.Generator) -> bool:
        """Called before every control step; returns whether the event fired now."""
        if not getattr(self, "armed", False):
            return False
        sim = env.sim
        obj = sim.data.body_xpos[sim.model.body_name2id(self.body)]
        grip = sim.data.site_xpos[sim.model.site_name2id(self.gripper_site)]
        above = np.linalg.norm((obj - grip)[:2]) < self.trigger_distance and grip[2] - obj[2] > self.min_height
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
        centre = np.asarray(env.model.mujoco_arena.table_offset[:2])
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
    seed: the latent and the noise stream).
    """

    in_keys = ["observation", "step_count"]
    out_keys = ["action"]

    def __init__(self, env, *, non_markovian: bool = True, noise_std: float = 0.05, seed: int = 0):
        super().__init__()
        self.env = env
        self.non_markovian, self.noise_std, self.seed = bool(non_markovian), float(noise_std), int(seed)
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

    def _refresh(self, i: int) -> None:
        seed = int(self.env.last_episode_seeds[i])
        key = (seed, int(self.env._reset_count[i]))
        if self._episode[i] != key:
            self._episode[i] = key
            self.mem[i] = self.new_episode(np.random.default_rng([self.seed, seed]))

    def _action(self, i: int, obs: np.ndarray) -> np.ndarray:
        self._refresh(i)
        mem = self.mem[i]
        a = self.act(self.parse(obs), mem)
        if self.noise_std > 0:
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
        import copy

        n = self.env.num_envs
        d = 0 if prefix is None else prefix.shape[1]
        out = np.zeros((n, int(horizon), self.env.action_spec.shape[-1]), dtype=np.float32)
        std = self.noise_std
        for i, sim in enumerate(self.env.sims):
            self._refresh(i)
            snap, mem = SimSnapshot(sim), self.mem[i]
            saved = copy.deepcopy(mem)
            if not noise:
                self.noise_std = 0.0
            obs = self.env._obs[i].numpy()
            for j in range(int(horizon)):
                a = prefix[i, j].numpy() if j < d else self._action(i, obs)
                out[i, j] = a
                raw, *_ = sim.step(a)
                obs = np.concatenate([np.asarray(raw[k], dtype=np.float32).reshape(-1) for k in self.env.obs_keys])
            self.noise_std = std
            snap.restore()
            self.mem[i] = saved
        return torch.from_numpy(out)


class LiftDemonstrator(ScriptedDemonstrator):
    """Lift: approach above the cube on a route bent to the episode's side, descend, close, lift.

    Route: the target is above the cube, raised and shifted sideways (perpendicular to the
    horizontal eef-to-cube direction, to the episode's side ``c = +-1``) in proportion to the
    remaining distance, so routes are arcs that bend left or right and meet above the cube.
    Everything but the side and the closing counter is a function of the observation, so
    after an event the demonstrator re-approaches the cube where it now is (if the cube
    leaves the fingers while they close, it opens again).

    Example:
        >>> from rfd_torchrl.envs.robosuite import RobosuiteEnv
        >>> env = RobosuiteEnv("Lift", 2, seed=0)
        >>> demo = LiftDemonstrator(env)
        >>> td = env.rollout(120, demo, break_when_any_done=False, break_when_all_done=True)
        >>> bool(td["next", "success"].any(1).all())
        True
    """

    gain = 10.0
    side_offset = 0.6
    descent_speed = 0.1  # action units (x 5 cm per step): the last 5 cm take about 10 steps

    def new_episode(self, rng):
        return {"side": (1.0 if rng.uniform() < 0.5 else -1.0) if self.non_markovian else 0.0,
                "closing": 0, "rest_z": None, "noise": rng}

    def act(self, o, mem):
        cube = o["object-state"][:3]
        eef = o["robot0_eef_pos"]
        a = np.zeros(7)
        rel = cube - eef
        xy = float(np.linalg.norm(rel[:2]))
        if mem["rest_z"] is None:
            mem["rest_z"] = float(cube[2])  # the cube's resting height
        if mem["closing"] >= 8 or cube[2] > mem["rest_z"] + 0.01:  # grasped: lift straight up
            a[2], a[6] = 1.0, 1.0
            mem["closing"] += 1
            return a
        if xy < 0.012 and rel[2] > -0.015:  # the cube is between the fingers: close and hold still
            a[6] = 1.0
            mem["closing"] += 1
            return a
        mem["closing"] = 0  # (the cube moved away while closing: open and re-approach)
        if xy < 0.015:
            target = cube + np.array([0.0, 0.0, -0.005])
            a[:3] = np.clip((target - eef) * self.gain, -1.0, 1.0)
            a[2] = max(a[2], -self.descent_speed)
            a[6] = -1.0
            return a
        else:
            perp = np.array([-rel[1], rel[0], 0.0]) / max(xy, 1e-6)
            target = cube + np.array([0.0, 0.0, 0.05 + 0.5 * min(xy, 0.1)]) \
                + mem["side"] * self.side_offset * min(xy, 0.15) * perp
        a[:3] = np.clip((target - eef) * self.gain, -1.0, 1.0)
        a[6] = -1.0
        return a


#: Task -> (demonstrator class, event factory).
DEMONSTRATORS = {
    "Lift": (LiftDemonstrator, lambda: DisplaceObject(body="cube_main", joint="cube_joint0")),
}
