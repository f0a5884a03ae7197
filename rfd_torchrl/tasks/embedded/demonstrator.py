"""The scripted demonstrator of :class:`~rfd_torchrl.tasks.embedded.env.EmbeddedEnv`.

It commands a velocity toward the goal, rotated by a *route curvature* ``c * theta``
that it keeps, hidden, for the whole episode (``c in {-1, +1}`` drawn at the episode's
start; ``theta`` shrinks to 0 near the goal, so routes are spiral arcs that bend left
or right). An active hazard that the route would cut is passed on the tangent of a
safety circle around it, on the side of the goal (``pass_side="goal"``, the default; or,
as first built, on the side the route already leans to, ``pass_side="route"``). With the env's
``non_markovian=False`` there is no curvature (``c = 0``): the action is then a
function of the current observation plus fresh independent noise, with no memory and
no filtering of its own past actions.

Nominal action (``g`` goal, ``p`` position, ``rho = ||g - p||``):

.. code-block:: text

    dir   = R(c * theta_max * min(1, rho / straight_radius)) (g - p) / rho
    dir   = R(sigma * alpha) h_hat     if the ray along dir passes within r_safe of the hazard
            (sigma = sign(h_hat x g_hat): the goal's side; "route": sign(h_hat x dir))
    a     = speed * min(1, max(min_speed, rho / slow_radius)) * dir + noise_std * xi
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import Tensor

from rfd_torchrl.tasks.demonstrator import ScriptedDemonstrator
from rfd_torchrl.tasks.embedded.env import EmbeddedEnv, EmbeddedEnvConfig, controller_step, integrate_position
from rfd_torchrl.utils.checks import check_int

__all__ = ["DemonstratorConfig", "EmbeddedDemonstrator"]


@dataclass(frozen=True)
class DemonstratorConfig:
    """Fixed parameters of :class:`EmbeddedDemonstrator` (see ``docs/embedded_env.md``).

    Args:
        speed: commanded speed far from the goal (action units, <= the env's bound).
        curvature: ``theta_max`` in radians, the route's heading offset from the goal.
        straight_radius: the offset shrinks linearly to 0 within this goal distance.
        slow_radius: the speed shrinks linearly within this goal distance ...
        min_speed: ... down to this fraction of ``speed``.
        safety_margin: hazards are passed at ``hazard_radius + safety_margin``.
        noise_std: std of the fresh Gaussian noise added to each action coordinate.
        pass_side: ``"goal"``: a hazard is passed on the side of the goal (a smooth
            function of the observation); ``"route"``: on the side the current route
            leans to, which for a hazard placed on the route is decided by its few-degree
            lateral offset and the heading's noise (``docs/embedded_env.md``, "The demonstrator").

    Example:
        >>> DemonstratorConfig().speed
        0.6
        >>> DemonstratorConfig(curvature=2.0)
        Traceback (most recent call last):
        ...
        ValueError: curvature must be in [0, pi/2), got 2.0
    """

    speed: float = 0.6
    curvature: float = math.pi / 4
    straight_radius: float = 0.3
    slow_radius: float = 0.25
    min_speed: float = 0.25
    safety_margin: float = 0.08
    noise_std: float = 0.05
    pass_side: str = "goal"

    def __post_init__(self):
        if self.pass_side not in ("goal", "route"):
            raise ValueError(f"pass_side must be 'goal' or 'route', got {self.pass_side!r}")
        for name in ("speed", "straight_radius", "slow_radius", "min_speed", "safety_margin"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v!r}")
        if not 0 <= self.curvature < math.pi / 2:
            raise ValueError(f"curvature must be in [0, pi/2), got {self.curvature!r}")
        if not self.min_speed <= 1:
            raise ValueError(f"min_speed must be <= 1, got {self.min_speed!r}")
        if not self.noise_std >= 0:
            raise ValueError(f"noise_std must be >= 0, got {self.noise_std!r}")


def _rotate(v: Tensor, angle: Tensor) -> Tensor:
    c, s = angle.cos(), angle.sin()
    return torch.cat([c * v[..., :1] - s * v[..., 1:], s * v[..., :1] + c * v[..., 1:]], -1)


class EmbeddedDemonstrator(ScriptedDemonstrator):
    """The embedded env's scripted expert, usable as a policy: ``env.rollout(T, policy=demo)``.

    It reads the env's :meth:`~EmbeddedEnv.privileged_state` (the observation never
    holds its latent), keeps its curvature ``c`` per env (redrawn for the envs that
    started a new episode, i.e. after a full or partial reset) and writes
    ``"action"`` ``[N, 2]``. :meth:`plan` returns the next ``H`` actions it would take
    if nothing new happened (the env's dynamics simulated forward, hazards frozen).
    The hooks of :class:`~rfd_torchrl.tasks.demonstrator.ScriptedDemonstrator`: an event
    is a new active hazard (:meth:`events`), and the stale route is the one that ignores
    the hazard (:meth:`stale_act`), as a chunk planned before it would.

    Args:
        env: the :class:`EmbeddedEnv` it demonstrates (not a ``SerialEnv``; use the
            env's own batch instead).
        config: its :class:`DemonstratorConfig`.

    Keyword Args:
        seed: seed of its generator (latents and noise).

    Example:
        >>> from rfd_torchrl.tasks.embedded.env import EmbeddedEnv
        >>> env = EmbeddedEnv(num_envs=4, seed=0)
        >>> demo = EmbeddedDemonstrator(env, seed=0)
        >>> traj = env.rollout(20, policy=demo, break_when_any_done=False)
        >>> traj["action"].shape, demo.plan(10).shape
        (torch.Size([4, 20, 2]), torch.Size([4, 10, 2]))
    """

    def __init__(self, env: EmbeddedEnv, config: DemonstratorConfig | None = None, *, seed: int = 0):
        super().__init__()
        config = DemonstratorConfig() if config is None else config
        if not isinstance(config, DemonstratorConfig):
            raise TypeError(f"config must be a DemonstratorConfig, got {type(config).__name__}")
        if not hasattr(env, "privileged_state") or not hasattr(env, "config"):
            raise TypeError(f"env must be an EmbeddedEnv (with privileged_state()), got {type(env).__name__}")
        if config.speed > env.config.action_bound:
            raise ValueError(f"speed {config.speed!r} exceeds the env's action_bound {env.config.action_bound!r}")
        self.env = env
        self.config = config
        self.in_keys = []
        self.out_keys = ["action"]
        self.generator = torch.Generator(device=env.device).manual_seed(int(seed))
        self.register_buffer("curvature_sign", torch.zeros(env.num_envs, 1, device=env.device))
        self.register_buffer("episode_seen", torch.full((env.num_envs, 1), -2, dtype=torch.long, device=env.device))
        self.register_buffer("hazard_seen", torch.zeros(env.num_envs, 2, device=env.device))

    # ----------------------------------------------------------------- latent
    def episode_index(self) -> Tensor:
        """The env's ``reset_count`` ``[N, 1]`` (it changes at every full or partial reset)."""
        return self.env.privileged_state()["reset_count"]

    def refresh(self) -> None:
        """Redraws ``c`` for envs that started a new episode (one draw per env and call; static shapes)."""
        self._refresh_latent(self.episode_index())

    def _refresh_latent(self, episode: Tensor) -> None:
        draw = torch.rand(self.curvature_sign.shape, generator=self.generator, device=self.curvature_sign.device)
        sign = torch.where(draw < 0.5, -1.0, 1.0)
        if not self.env.config.non_markovian:
            sign = torch.zeros_like(sign)
        self.curvature_sign = torch.where(episode != self.episode_seen, sign, self.curvature_sign)
        self.episode_seen = episode.clone()

    # ----------------------------------------------------------------- policy
    def nominal(self, position: Tensor, goal: Tensor, hazard: Tensor, hazard_active: Tensor,
                sign: Tensor) -> Tensor:
        """The noise-free action for given state and curvature sign (all ``[N, .]``).

        Example:
            >>> env = EmbeddedEnv(num_envs=1, seed=0)
            >>> demo = EmbeddedDemonstrator(env)
            >>> z = torch.zeros(1, 2)
            >>> demo.nominal(z, torch.tensor([[1.0, 0.0]]), z, torch.zeros(1, 1, dtype=torch.bool),
            ...              torch.zeros(1, 1)).tolist()
            [[0.6000000238418579, 0.0]]
        """
        cfg, r_h = self.config, self.env.config.hazard_radius
        to_goal = goal - position
        rho = to_goal.norm(dim=-1, keepdim=True)
        g_hat = to_goal / rho.clamp_min(1e-6)
        theta = sign * cfg.curvature * (rho / cfg.straight_radius).clamp(max=1.0)
        direction = _rotate(g_hat, theta)
        # hazard: follow the tangent of the safety circle when the route would cut it
        to_h = hazard - position
        rho_h = to_h.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        h_hat = to_h / rho_h
        r_safe = r_h + cfg.safety_margin
        alpha = torch.asin((r_safe / rho_h).clamp(max=1.0))
        cos_dh = (direction * h_hat).sum(-1, keepdim=True)
        cross = h_hat[:, :1] * direction[:, 1:] - h_hat[:, 1:] * direction[:, :1]
        if cfg.pass_side == "goal":
            cross = h_hat[:, :1] * g_hat[:, 1:] - h_hat[:, 1:] * g_hat[:, :1]
        side = torch.where(cross != 0, cross.sign(), torch.where(sign != 0, sign, torch.ones_like(sign)))
        blocked = hazard_active & (cos_dh > alpha.cos()) & (rho_h < rho + r_h)
        # inside the safety circle, also push outward in proportion to the intrusion
        push = ((r_safe - rho_h) / cfg.safety_margin).clamp(0.0, 1.0)
        tangent = _rotate(h_hat, side * (alpha + push * 0.5))
        direction = torch.where(blocked, tangent, direction)
        scale = (rho / cfg.slow_radius).clamp(min=cfg.min_speed, max=1.0)
        return cfg.speed * scale * direction

    def _noise(self, shape) -> Tensor:
        if self.config.noise_std == 0:
            return torch.zeros(shape, device=self.curvature_sign.device)
        return self.config.noise_std * torch.randn(shape, generator=self.generator, device=self.curvature_sign.device)

    def act(self, tensordict: TensorDictBase | None = None, *, noise: bool = True,
            ignore_hazard: bool = False) -> Tensor:
        """Its action ``[N, 2]`` for the env's current state: :meth:`nominal` plus fresh noise, clipped.

        ``ignore_hazard=True``: the route that ignores the hazard (as if it were inactive).
        The observation in ``tensordict`` is not read.

        Example:
            >>> env = EmbeddedEnv(num_envs=3, seed=0); td = env.reset()
            >>> demo = EmbeddedDemonstrator(env, seed=0); demo.refresh()
            >>> demo.act(td).shape
            torch.Size([3, 2])
        """
        return self._act(self.env.privileged_state(), noise, ignore_hazard)

    def _act(self, state: TensorDictBase, noise: bool, ignore_hazard: bool) -> Tensor:
        active = torch.zeros_like(state["hazard_active"]) if ignore_hazard else state["hazard_active"]
        action = self.nominal(state["position"], state["goal"], state["hazard"], active, self.curvature_sign)
        if noise:
            action = action + self._noise(action.shape)
        b = self.env.config.action_bound
        return action.clamp(-b, b)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the demonstrator's ``"action"`` (:meth:`refresh`, then :meth:`act`, reading the env's state once)."""
        state = self.env.privileged_state()
        self._refresh_latent(state["reset_count"])
        return tensordict.set("action", self._act(state, True, False))

    def events(self, tensordict: TensorDictBase | None = None) -> Tensor:
        """``[N, 1]``: a new hazard appeared (active, at other coordinates than at the previous call).

        A reset clears the hazard, so a hazard of the new episode counts as new.
        """
        state = self.env.privileged_state()
        hazard, active = state["hazard"], state["hazard_active"]
        fresh = active & ((hazard - self.hazard_seen).abs().sum(-1, keepdim=True) > 0)
        self.hazard_seen = torch.where(active, hazard, torch.zeros_like(hazard))
        return fresh

    def stale_act(self, tensordict: TensorDictBase | None = None, late: Tensor | None = None) -> Tensor:
        """The action on the route that ignores the hazard, with fresh noise (for every env)."""
        return self.act(tensordict, ignore_hazard=True)

    def plan(self, horizon: int, prefix: Tensor | None = None, *, noise: bool = True) -> Tensor:
        """The next ``horizon`` actions ``[N, horizon, 2]`` it would take if no new event happened.

        The env's controller and dynamics are simulated from the current state with the
        current hazard frozen. With ``prefix`` ``[N, d, 2]`` (the committed actions that
        will run first), positions ``0:d`` are the prefix and the plan continues from the
        state the prefix leads to. ``noise=False`` gives the nominal plan. The env is not
        changed; the latent is refreshed as :meth:`forward` would.

        Example:
            >>> env = EmbeddedEnv(EmbeddedEnvConfig(events=False), num_envs=2, seed=1)
            >>> td = env.reset()
            >>> demo = EmbeddedDemonstrator(env, DemonstratorConfig(noise_std=0.0))
            >>> plan = demo.plan(5)
            >>> bool(torch.allclose(demo(td)["action"], plan[:, 0]))
            True
            >>> demo.plan(5, torch.zeros(2, 2, 2))[:, :2].abs().sum().item()
            0.0
        """
        check_int("horizon", horizon, 1)
        n = self.env.num_envs
        d = 0
        if prefix is not None:
            if prefix.dim() != 3 or prefix.shape[0] != n or prefix.shape[-1] != 2 or prefix.shape[1] > horizon:
                raise ValueError(f"prefix must have shape [{n}, d <= {horizon}, 2], got {tuple(prefix.shape)}")
            d = prefix.shape[1]
        env_cfg = self.env.config
        state = self.env.privileged_state()
        self._refresh_latent(state["reset_count"])
        pos, cmd, first = state["position"], state["command"], state["step_count"] == 0
        goal, hazard, active = state["goal"], state["hazard"], state["hazard_active"]
        actions = []
        for i in range(int(horizon)):
            if i < d:
                a = prefix[:, i].to(pos.dtype)
            else:
                a = self.nominal(pos, goal, hazard, active, self.curvature_sign)
                if noise:
                    a = a + self._noise(a.shape)
            a = a.clamp(-env_cfg.action_bound, env_cfg.action_bound)
            actions.append(a)
            cmd, _, _ = controller_step(cmd, a, env_cfg.rate_limit, first=first)
            first = torch.zeros_like(first)
            pos = integrate_position(pos, cmd, env_cfg.dt, env_cfg.arena)
        return torch.stack(actions, 1)
