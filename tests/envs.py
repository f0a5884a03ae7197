"""Test envs and fixed policies (not part of the library): the integrator ``o_{t+1} = o_t + a_t`` and two helpers.

Tests import them as ``from envs import IntegratorEnv`` (``tests/`` is on the path, as for
:mod:`policies`); a benchmark adds ``tests/`` to ``sys.path`` first.

:class:`IntegratorEnv` is a batch-locked TorchRL env with ``batch_size [N]`` that
supports per-env partial resets and the ``"_step"`` partial-step mask (envs with
``_step = False`` are left untouched). Per step it writes the entries a benchmark env
writes (so the delay transform's aggregation can be tested):

* ``"observation"`` ``[N, A]``: ``o_{t+1} = o_t + a_t`` (plus a kick at the event step);
* ``"reward"`` ``[N, 1]``: ``-sum_j |o_{t+1, j}|``;
* ``"success"`` ``[N, 1]`` bool: ``max_j |o_{t+1, j}| <= success_tol``; terminates the
  episode when ``terminate_on_success``;
* ``"terminated"`` also fires when ``max_j |o_{t+1, j}| >= fail_bound`` (a failure);
  ``"truncated"`` after ``max_steps`` steps;
* ``("info", "seam")`` ``[N, 1]`` float: ``max_j |a_t - a_{t-1}|`` (0 on the first step);
  ``("info", "seam_violation")`` bool: ``seam > seam_tol``;
  ``("info", "event")`` bool: the per-episode event fired at this step (its step is
  drawn at reset); ``("info", "failure")`` bool: the failure bound was crossed;
* ``"step_count"`` ``[N, 1]`` long.

Initial states, event steps and event kicks are drawn at reset from the env's own
seeded generator for all ``N`` envs (masked by the reset mask), so a fixed seed fixes
the initial states and event sequences whatever the actor does.
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded, Categorical
from torchrl.envs import EnvBase, Transform

from rfd_torchrl import keys

__all__ = ["IntegratorEnv", "StateImage", "lateral_offset", "lift_servo"]


class IntegratorEnv(EnvBase):
    """Batched integrator ``o_{t+1} = o_t + a_t`` with episode ends and events (test env).

    Args:
        num_envs: batch size ``N``.
        action_dim: ``A`` (observation and action dimension).

    Keyword Args:
        max_steps: truncation after this many steps.
        init_scale: initial states are uniform in ``[-init_scale, init_scale]^A``.
        success_tol: success when ``max |o| <= success_tol``.
        terminate_on_success: end the episode at success.
        fail_bound: terminate (failure) when ``max |o| >= fail_bound``.
        event_kick: magnitude of the state kick at the event step (0 disables kicks;
            the event still fires).
        seam_tol: threshold of ``("info", "seam_violation")``.
        action_bound: actions are bounded in ``[-action_bound, action_bound]``.
        seed: seed of the env's generator.

    Example:
        >>> env = IntegratorEnv(2, 1, max_steps=3, init_scale=0.0, seed=0)
        >>> td = env.reset()
        >>> td["action"] = torch.tensor([[0.5], [-1.0]])
        >>> out = env.step(td)["next"]
        >>> out["observation"].squeeze(-1).tolist(), out["reward"].squeeze(-1).tolist()
        ([0.5, -1.0], [-0.5, -1.0])
    """

    batch_locked = True

    def __init__(
        self,
        num_envs: int = 4,
        action_dim: int = 2,
        *,
        max_steps: int = 20,
        init_scale: float = 1.0,
        success_tol: float = 0.05,
        terminate_on_success: bool = True,
        fail_bound: float = 10.0,
        event_kick: float = 0.0,
        seam_tol: float = 0.5,
        action_bound: float = 2.0,
        seed: int = 0,
        device=None,
    ):
        for name, value in (("num_envs", num_envs), ("action_dim", action_dim), ("max_steps", max_steps)):
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        for name, value in (("init_scale", init_scale), ("success_tol", success_tol), ("event_kick", event_kick),
                            ("seam_tol", seam_tol)):
            if not value >= 0:
                raise ValueError(f"{name} must be >= 0, got {value!r}")
        if not fail_bound > 0 or not action_bound > 0:
            raise ValueError(f"fail_bound and action_bound must be > 0, got {fail_bound!r}, {action_bound!r}")
        super().__init__(batch_size=torch.Size([int(num_envs)]), device=device)
        self.num_envs, self.action_dim, self.max_steps = int(num_envs), int(action_dim), int(max_steps)
        self.init_scale, self.success_tol, self.fail_bound = float(init_scale), float(success_tol), float(fail_bound)
        self.terminate_on_success, self.event_kick, self.seam_tol = bool(terminate_on_success), float(event_kick), float(seam_tol)
        n, a = self.num_envs, self.action_dim
        flag = lambda: Categorical(2, shape=(n, 1), dtype=torch.bool)  # noqa: E731
        self.observation_spec = Composite(
            observation=Unbounded((n, a)),
            success=flag(),
            step_count=Unbounded((n, 1), dtype=torch.long),
            info=Composite(
                seam=Unbounded((n, 1)),
                seam_violation=flag(),
                event=flag(),
                failure=flag(),
                shape=(n,),
            ),
            shape=(n,),
        )
        self.action_spec = Bounded(-action_bound, action_bound, shape=(n, a))
        self.reward_spec = Unbounded((n, 1))
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=(n,))
        self.state = torch.zeros(n, a)
        self.last_action = torch.zeros(n, a)
        self.steps = torch.zeros(n, 1, dtype=torch.long)
        self.event_step = torch.zeros(n, 1, dtype=torch.long)
        self.kick = torch.zeros(n, a)
        self.done_state = torch.zeros(n, 1, dtype=torch.bool)
        self._generator = torch.Generator()
        self._set_seed(seed)

    def _set_seed(self, seed: int | None) -> None:
        self._generator.manual_seed(0 if seed is None else int(seed))

    def _flags(self) -> dict:
        n = self.num_envs
        false = torch.zeros(n, 1, dtype=torch.bool)
        return {"success": false.clone(), "info": {"seam": torch.zeros(n, 1), "seam_violation": false.clone(),
                                                   "event": false.clone(), "failure": false.clone()}}

    def _reset(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        n, a = self.num_envs, self.action_dim
        mask = torch.ones(n, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(n)
        # draw for every env so the stream does not depend on which envs reset
        init = (torch.rand(n, a, generator=self._generator) * 2 - 1) * self.init_scale
        event_step = torch.randint(1, self.max_steps + 1, (n, 1), generator=self._generator)
        kick = (torch.rand(n, a, generator=self._generator) * 2 - 1) * self.event_kick
        m = mask[:, None]
        self.state = torch.where(m, init, self.state)
        self.last_action = torch.where(m, torch.zeros(n, a), self.last_action)
        self.steps = torch.where(m, torch.zeros_like(self.steps), self.steps)
        self.event_step = torch.where(m, event_step, self.event_step)
        self.kick = torch.where(m, kick, self.kick)
        self.done_state = self.done_state & ~m
        false = torch.zeros(n, 1, dtype=torch.bool)
        return TensorDict(
            {"observation": self.state.clone(), "step_count": self.steps.clone(), **self._flags(),
             "done": self.done_state.clone(), "terminated": self.done_state.clone(), "truncated": false},
            batch_size=self.batch_size,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self.num_envs
        live = tensordict.get("_step", None)
        live = torch.ones(n, dtype=torch.bool) if live is None else live.reshape(n)
        m = live[:, None]
        action = tensordict.get("action").to(self.state.dtype)
        steps = self.steps + 1
        event = steps == self.event_step
        state = self.state + action + torch.where(event, self.kick, torch.zeros_like(self.kick))
        seam = torch.where(steps > 1, (action - self.last_action).abs().amax(-1, keepdim=True), torch.zeros(n, 1))
        size = state.abs().amax(-1, keepdim=True)
        success = size <= self.success_tol
        failure = size >= self.fail_bound
        terminated = failure | (success & self.terminate_on_success)
        truncated = (steps >= self.max_steps) & ~terminated
        false = torch.zeros(n, 1, dtype=torch.bool)
        # envs outside the partial-step mask keep their state and report nothing new
        self.state = torch.where(m, state, self.state)
        self.last_action = torch.where(m, action, self.last_action)
        self.steps = torch.where(m, steps, self.steps)
        done = terminated | truncated
        self.done_state = torch.where(m, done, self.done_state)
        return TensorDict(
            {
                "observation": self.state.clone(),
                "reward": torch.where(m, -state.abs().sum(-1, keepdim=True), torch.zeros(n, 1)),
                "step_count": self.steps.clone(),
                "success": success & m,
                "info": {"seam": torch.where(m, seam, torch.zeros(n, 1)), "seam_violation": (seam > self.seam_tol) & m,
                         "event": event & m, "failure": failure & m},
                "done": torch.where(m, done, self.done_state),
                "terminated": torch.where(m, terminated, self.done_state),
                "truncated": torch.where(m, truncated, false),
            },
            batch_size=self.batch_size,
        )


def lateral_offset(path: torch.Tensor, start: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean signed sideways offset ``[N]`` of planar paths ``[N, T, 2]`` from the lines ``start -> target`` ``[N, 2]``.

    Positive to the left of the direction of travel; used to check that a demonstrator's
    route latent bends its approach to the side it drew.

    Example:
        >>> path = torch.tensor([[[0.5, 0.1], [1.0, 0.1]]])
        >>> lateral_offset(path, torch.zeros(1, 2), torch.tensor([[2.0, 0.0]])).tolist()
        [0.10000000149011612]
    """
    along = target - start
    across = torch.stack([-along[:, 1], along[:, 0]], -1) / along.norm(dim=-1, keepdim=True)
    return ((path - start[:, None]) * across[:, None]).sum(-1).mean(1)


def lift_servo(td: TensorDictBase, horizon: int = 10) -> TensorDictBase:
    """A fixed observation-feedback chunk policy for robosuite Lift (low-dim observation): to the cube, close, lift.

    Writes :data:`~rfd_torchrl.keys.ACTION_CHUNK` ``[N, horizon, 7]``: the OSC delta
    ``8 * (cube - eef)`` (clipped), the gripper open until the grip site is within
    1.2 cm of the cube, then closed, and up once the fingers hold it (opening below
    4.5 cm), repeated over the chunk. Some episodes succeed and some do not (events,
    missed grasps): a cheap policy whose outcomes depend on each episode's initial state,
    for evaluation tests and benchmarks.

    Example:
        >>> td = lift_servo(TensorDict({"observation": torch.zeros(2, 19)}, [2]), horizon=4)
        >>> td["vla_action", "chunk"].shape
        torch.Size([2, 4, 7])
    """
    obs = td["observation"]
    rel = obs[:, 7:10]  # object-state: cube position, quaternion, cube - eef
    near = (rel[:, :2].norm(dim=-1) < 0.012) & (rel[:, 2].abs() < 0.012)
    action = torch.zeros(obs.shape[0], 7)
    action[:, :3] = (8 * rel).clamp(-1, 1)
    action[:, 6] = torch.where(near, 1.0, -1.0)
    action[near, :3] = 0.0
    action[near & (obs[:, -2:].abs().sum(-1) < 0.045), 2] = 0.8
    return td.set(keys.ACTION_CHUNK, action[:, None].expand(-1, horizon, -1).clone())


class StateImage(Transform):
    """Adds a camera ``"image"`` rendered from the integrator's state: channel ``c`` is ``sigmoid(o_c)``, c < 3.

    An image-conditioned VLA adapter (SmolVLA, π0) sees a picture that changes with the state.

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> env = TransformedEnv(IntegratorEnv(2, 4), StateImage(8))
        >>> env.reset()["image"].shape
        torch.Size([2, 3, 8, 8])
    """

    def __init__(self, size: int = 64):
        super().__init__(in_keys=["observation"], out_keys=["image"])
        self.size = size

    def _apply_transform(self, obs):
        return torch.sigmoid(obs[..., :3])[..., None, None].expand(*obs.shape[:-1], 3, self.size, self.size).clone()

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, spec):
        lead = spec["observation"].shape[:-1]
        spec["image"] = Bounded(0.0, 1.0, shape=(*lead, 3, self.size, self.size), dtype=torch.float32)
        return spec


#: Per-episode statistics that are float sums over a macro-step's seams. Their summation order can follow where
#: a tensor happens to sit in memory (vectorised reductions treat an unaligned head apart), so two processes, or
#: two placements of the delay transform, agree on them to rounding (measured 4.8e-7 on seams near 5), not to the bit.
FLOAT_SUMS = ("seam_mean", "seam_max")


def assert_same_outcomes(a: dict, b: dict) -> None:
    """Per-episode outcomes equal: success, return, length, handoffs, violations exactly; seam sums to rounding.

    Example:
        >>> assert_same_outcomes({"success": torch.tensor([True]), "seam_mean": torch.tensor([5.0])},
        ...                      {"success": torch.tensor([True]), "seam_mean": torch.tensor([5.0000005])})
    """
    assert a.keys() == b.keys(), (sorted(a), sorted(b))
    for k in a:
        if k in FLOAT_SUMS:
            torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=lambda m, k=k: f"{k}: {m}")
        else:
            assert torch.equal(a[k], b[k]), (k, a[k], b[k])
