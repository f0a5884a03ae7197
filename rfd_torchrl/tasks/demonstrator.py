"""What every tier's scripted expert provides: :class:`ScriptedDemonstrator`, and :class:`LateReactionRecorder`.

A scripted demonstrator is a TorchRL policy (``env.rollout(T, policy=demo)``) that reads
its env's true state, keeps a latent per episode (the route it takes) and writes
``"action"``. Besides acting, it exposes the public hooks that the late-reaction recorder
and the diagnostics need:

* :meth:`~ScriptedDemonstrator.episode_index` and :meth:`~ScriptedDemonstrator.refresh`:
  which episode every env is in, and the latent redrawn for envs that started a new one;
* :meth:`~ScriptedDemonstrator.act`: its action for the current state;
* :meth:`~ScriptedDemonstrator.plan`: the next ``H`` actions if nothing new happened;
* :meth:`~ScriptedDemonstrator.events`, :meth:`~ScriptedDemonstrator.freeze` and
  :meth:`~ScriptedDemonstrator.stale_act`: which envs just saw a handoff-time event, and
  the action of the route it would still follow had the event not happened.

The tiers subclass it: :class:`~rfd_torchrl.tasks.embedded.demonstrator.EmbeddedDemonstrator`
(batched torch) and :class:`~rfd_torchrl.tasks.robomimic.demonstrators.RobosuiteDemonstrator`
(per-env numpy controllers in MuJoCo).
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from rfd_torchrl import keys
from rfd_torchrl.utils.checks import check_int

__all__ = ["ScriptedDemonstrator", "LateReactionRecorder", "check_late_reaction"]


class ScriptedDemonstrator(TensorDictModuleBase):
    """Base of the tiers' scripted experts: a policy writing ``"action"``, with public hooks for recorders.

    Subclasses set :attr:`env` (with ``num_envs`` and ``device``) and implement
    :meth:`episode_index`, :meth:`refresh`, :meth:`act` and :meth:`plan`; those that
    support late-reaction recording also implement :meth:`events` and :meth:`stale_act`
    (and :meth:`freeze` when the stale route needs the state before the event).
    :meth:`forward` is ``refresh()`` then ``act``.

    Example:
        >>> from rfd_torchrl.tasks.embedded import EmbeddedEnv, EmbeddedDemonstrator
        >>> demo = EmbeddedDemonstrator(EmbeddedEnv(num_envs=2, seed=0), seed=0)
        >>> isinstance(demo, ScriptedDemonstrator), demo.episode_index().shape
        (True, torch.Size([2, 1]))
    """

    in_keys: list = []
    out_keys: list = ["action"]

    def episode_index(self) -> Tensor:
        """``[N, 1]`` long: a number per env that changes whenever that env starts a new episode."""
        raise NotImplementedError(f"{type(self).__name__} must implement episode_index()")

    def refresh(self) -> None:
        """Redraws the episode latent of the envs that started a new episode since the last call."""
        raise NotImplementedError(f"{type(self).__name__} must implement refresh()")

    def act(self, tensordict: TensorDictBase, *, noise: bool = True) -> Tensor:
        """Its action ``[N, A]`` for the env's current state (the latent as :meth:`refresh` left it)."""
        raise NotImplementedError(f"{type(self).__name__} must implement act()")

    def plan(self, horizon: int, prefix: Tensor | None = None, *, noise: bool = True) -> Tensor:
        """The next ``horizon`` actions ``[N, horizon, A]`` if nothing new happened (the env unchanged).

        With ``prefix`` ``[N, d, A]`` the first ``d`` are the prefix (committed actions) and
        the plan continues from the state they lead to.
        """
        raise NotImplementedError(f"{type(self).__name__} must implement plan()")

    def events(self, tensordict: TensorDictBase) -> Tensor:
        """``[N, 1]`` bool: the envs where an event appeared since the previous call (called once per step)."""
        raise NotImplementedError(f"{type(self).__name__} cannot tell events apart (events()); "
                                  "it cannot record late reactions")

    def freeze(self, started: Tensor) -> None:
        """Keeps the state before the event for the envs ``started`` ``[N, 1]`` whose late reaction starts now.

        The default keeps nothing (a stale route that ignores the event needs no memory).
        """

    def stale_act(self, tensordict: TensorDictBase, late: Tensor) -> Tensor:
        """Its action ``[N, A]`` on the route it would follow had the last event not happened.

        Needed for the envs in ``late`` ``[N, 1]`` only; the rows of the others are unused.
        """
        raise NotImplementedError(f"{type(self).__name__} has no stale route (stale_act()); "
                                  "it cannot record late reactions")

    def check_late_reactions(self) -> None:
        """Raises a ``ValueError`` when this demonstrator cannot record late reactions (default: it can)."""

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the demonstrator's ``"action"`` for the env's current state."""
        self.refresh()
        return tensordict.set("action", self.act(tensordict))


def check_late_reaction(max_lag, prob) -> None:
    """Refuses a late-reaction length below 1 (or not an integer) and a probability outside ``[0, 1]``.

    Example:
        >>> check_late_reaction(9, 1.0)
        >>> check_late_reaction(0, 0.5)
        Traceback (most recent call last):
        ...
        ValueError: max_lag must be an integer >= 1, got 0
    """
    check_int("max_lag", max_lag, 1)
    if not 0 <= prob <= 1:
        raise ValueError(f"prob must be in [0, 1], got {prob!r}; give the share of events reacted to late")


class LateReactionRecorder(TensorDictModuleBase):
    """Records a demonstrator's labels along trajectories that react late to events (DART-style coverage).

    A chunking policy sees an event only at its next chunk boundary, up to ``s - 1`` steps
    after it appeared, so it acts from states the synchronous demonstrator never visits
    (still on its way to where things were). This wrapper executes, after each event and
    with probability ``prob``, ``k ~ U{1, ..., max_lag}`` more steps of the route the
    demonstrator would follow had the event not happened (:meth:`ScriptedDemonstrator.stale_act`:
    what a stale chunk does), while it writes the demonstrator's own reaction
    (:meth:`ScriptedDemonstrator.act`) at every visited state as the label
    :data:`~rfd_torchrl.keys.LABEL`. Recording the labels (``record_demonstrations(...,
    action_key=keys.LABEL)``) trains policies to recover from late reactions; the executed
    ``"action"`` is what moved the robot. Outside those steps both are equal.

    One RNG rule, whatever the tier: a generator seeded with ``seed`` (on the env's device)
    draws, at every step and for every env, ``u ~ U[0, 1)`` ``[N, 1]`` and then
    ``k ~ U{1..max_lag}`` ``[N, 1]``; a late reaction starts where an event appeared and
    ``u < prob``. The demonstrator's own noise comes from its own generators. The recorder
    uses the demonstrator's public hooks only.

    Args:
        demo: a :class:`ScriptedDemonstrator` that supports late reactions.

    Keyword Args:
        max_lag: the largest late-reaction length ``>= 1`` (``s - 1`` matches a
            synchronous chunking policy's blind steps).
        prob: the probability that an event is reacted to late.
        seed: seed of the lag draws.

    Example:
        >>> from rfd_torchrl.tasks.embedded import EmbeddedEnv, EmbeddedDemonstrator
        >>> env = EmbeddedEnv(num_envs=8, seed=0)
        >>> rec = LateReactionRecorder(EmbeddedDemonstrator(env, seed=0), max_lag=9, prob=1.0, seed=0)
        >>> traj = env.rollout(60, policy=rec, break_when_any_done=False)
        >>> differs = (traj["action"] - traj[keys.LABEL]).norm(dim=-1) > 1e-6
        >>> bool(differs.any()), bool(differs[:, :8].any())  # late steps exist, never before the first event
        (True, False)
    """

    def __init__(self, demo: ScriptedDemonstrator, *, max_lag: int, prob: float = 0.5, seed: int = 0):
        super().__init__()
        if not isinstance(demo, ScriptedDemonstrator):
            raise TypeError(f"demo must be a ScriptedDemonstrator (rfd_torchrl.tasks.demonstrator), "
                            f"got {type(demo).__name__}")
        check_late_reaction(max_lag, prob)
        demo.check_late_reactions()
        self.demo, self.env = demo, demo.env
        self.max_lag, self.prob = int(max_lag), float(prob)
        self.in_keys, self.out_keys = list(demo.in_keys), ["action", keys.LABEL]
        n, dev = self.env.num_envs, self.env.device
        self.generator = torch.Generator(device=dev).manual_seed(int(seed))
        self.register_buffer("remaining", torch.zeros(n, 1, dtype=torch.long, device=dev))
        self.register_buffer("episode_seen", torch.full((n, 1), -2, dtype=torch.long, device=dev))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Writes the executed ``"action"`` and the demonstrator's label :data:`~rfd_torchrl.keys.LABEL`."""
        demo = self.demo
        demo.refresh()
        episode = demo.episode_index().to(self.remaining.device)
        new_episode = episode != self.episode_seen
        self.episode_seen = episode.clone()
        self.remaining = torch.where(new_episode, torch.zeros_like(self.remaining), self.remaining)
        fresh = demo.events(tensordict).to(self.remaining.device)
        shape, dev = self.remaining.shape, self.remaining.device
        late = torch.rand(shape, generator=self.generator, device=dev) < self.prob
        lag = torch.randint(1, self.max_lag + 1, shape, generator=self.generator, device=dev)
        started = fresh & late
        self.remaining = torch.where(started, lag, self.remaining)
        demo.freeze(started)
        label = demo.act(tensordict)
        stale = demo.stale_act(tensordict, self.remaining > 0)
        executed = torch.where(self.remaining > 0, stale, label)
        self.remaining = (self.remaining - 1).clamp_min(0)
        tensordict.set(keys.LABEL, label.clone())
        tensordict.set("action", executed)
        return tensordict
