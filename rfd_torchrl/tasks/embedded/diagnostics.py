"""How a chunking policy reacts to events: reaction lags, swerves, failure timing, feature probes.

These are the measurements behind ``docs/embedded_env.md`` ("The fix: why the learned VLA
is competent"; the diagnosis itself is in ``docs/results.md``): they explain a closed-loop success rate by what happens between a hazard's
appearance and the policy's first avoiding command. They work on any env whose
observation and ``("info", "event" | "failure")`` entries are those of
:class:`~rfd_torchrl.tasks.embedded.env.EmbeddedEnv` (position at ``obs[..., 0:2]``, hazard
centre at ``obs[..., 4:6]``), for any chunk source: a :class:`~rfd_torchrl.models.FlowPolicy`
sampled from the current observation, or the scripted demonstrator's plan.

* :func:`chunked_rollout` runs one episode per env, executing ``s`` actions of every
  chunk (synchronous chunking, ``d = 0``; ``s = 1`` replans every step).
* :func:`ray_misses` is the avoidance test: the straight ray along a command misses
  the hazard disc.
* :func:`event_table` turns a rollout into one row per event: the steps the chunk
  still ran blind, the reaction lag (steps until the first command whose ray misses
  the hazard), whether the hazard was hit and when.
* :func:`signed_angle` measures a swerve against the direction to the hazard.
* :func:`probe_r2` fits a ridge probe from features to a target (held-out R²).
* :func:`demonstrator_success` is the scripted demonstrator's success synchronously,
  chunked, and with stale plans at delay ``d`` (the env table of ``docs/embedded_env.md``).
"""
from __future__ import annotations

from typing import Callable

import torch
from tensordict import TensorDict
from torch import Tensor
from rfd_torchrl import keys

__all__ = ["chunked_rollout", "ray_misses", "event_table", "signed_angle", "probe_r2", "summarize_events",
           "demonstrator_success"]

POSITION, HAZARD = slice(0, 2), slice(4, 6)


def chunked_rollout(env, chunk_fn: Callable[[Tensor], Tensor], *, s: int, max_steps: int) -> TensorDict:
    """One episode per env with ``s`` actions executed per chunk (synchronous chunking).

    ``chunk_fn(observation [N, obs]) -> [N, H, A]`` is called at steps ``0, s, 2s, ...``
    on the current observation. Returns a tensordict ``[N, T]`` (``T = max_steps``) with
    ``"observation"`` (before the step), ``"action"``, ``"event"``, ``"failure"``,
    ``"success"`` and ``"alive"`` (the step belongs to the env's first episode) and
    ``"phase"`` (the step's index within its chunk). Steps after an env's episode ended
    are recorded with ``alive = False``.

    Example:
        >>> from rfd_torchrl.tasks.embedded.env import EmbeddedEnv
        >>> env = EmbeddedEnv(num_envs=2, seed=0)
        >>> traj = chunked_rollout(env, lambda o: torch.zeros(2, 4, 2), s=2, max_steps=5)
        >>> traj["phase"][0].tolist(), traj.batch_size
        ([0, 1, 0, 1, 0], torch.Size([2, 5]))
    """
    if s < 1:
        raise ValueError(f"s must be >= 1, got {s!r}")
    td = env.reset()
    n = env.batch_size[0]
    alive = torch.ones(n, dtype=torch.bool)
    rows, chunk = [], None
    for t in range(max_steps):
        obs = td["observation"]
        if t % s == 0:
            chunk = chunk_fn(obs)
            if chunk.shape[1] < s:
                raise ValueError(f"chunk_fn returned {chunk.shape[1]} actions, fewer than s={s}")
        action = chunk[:, t % s]
        td["action"] = action
        nxt = env.step(td)["next"]
        rows.append(TensorDict({
            "observation": obs, "action": action, "alive": alive.clone(),
            "phase": torch.full((n,), t % s, dtype=torch.long),
            "event": nxt[keys.EVENT].reshape(n) & alive,
            "failure": nxt["info", "failure"].reshape(n) & alive,
            "success": nxt["success"].reshape(n) & alive,
        }, [n]))
        alive = alive & ~nxt["done"].reshape(n)
        td = nxt.clone()
        if not bool(alive.any()):
            break
    traj = torch.stack(rows, 1)
    if traj.shape[1] < max_steps:  # pad to a static length
        pad = traj[:, -1:].expand(n, max_steps - traj.shape[1]).clone()
        pad["alive"].zero_(), pad["event"].zero_(), pad["failure"].zero_(), pad["success"].zero_()
        traj = torch.cat([traj, pad], 1)
    return traj


def ray_misses(position: Tensor, command: Tensor, hazard: Tensor, radius: float) -> Tensor:
    """``True`` where the ray ``position + l * command`` (``l >= 0``) keeps at least ``radius`` from ``hazard``.

    All inputs ``[..., 2]``; a zero command counts as missing (the robot does not move
    toward the hazard).

    Example:
        >>> p, h = torch.zeros(2, 2), torch.tensor([[1.0, 0.0], [1.0, 0.0]])
        >>> ray_misses(p, torch.tensor([[1.0, 0.0], [0.0, 1.0]]), h, 0.2).tolist()
        [False, True]
    """
    to_h = hazard - position
    speed = command.norm(dim=-1).clamp_min(1e-9)
    along = (to_h * command).sum(-1) / speed
    perp = (to_h[..., 0] * command[..., 1] - to_h[..., 1] * command[..., 0]).abs() / speed
    inside = to_h.norm(dim=-1) < radius
    return ~inside & ((along <= 0) | (perp >= radius))


def signed_angle(direction: Tensor, reference: Tensor) -> Tensor:
    """The angle in degrees from ``reference`` to ``direction`` (counter-clockwise positive), ``[...]``.

    Example:
        >>> signed_angle(torch.tensor([[0.0, 1.0]]), torch.tensor([[1.0, 0.0]])).tolist()
        [90.0]
    """
    cross = reference[..., 0] * direction[..., 1] - reference[..., 1] * direction[..., 0]
    dot = (reference * direction).sum(-1)
    return torch.rad2deg(torch.atan2(cross, dot))


def event_table(traj: TensorDict, *, hazard_radius: float, s: int) -> dict[str, Tensor]:
    """One row per event of :func:`chunked_rollout`'s output.

    An event at step ``t`` (its hazard is in the observations from ``t + 1`` on) has:

    * ``"blind"``: steps from ``t + 1`` to the first chunk boundary that sees it, i.e.
      the commands that were decided before the hazard existed;
    * ``"lag"``: steps from ``t + 1`` to the first command whose ray misses the hazard
      disc (:func:`ray_misses`), ``-1`` if none before the episode or the hazard ended;
    * ``"failed"``: the hazard was hit; ``"to_failure"``: steps from ``t + 1`` to the hit
      (``-1`` if none); ``"before_replan"``: the hit came before the first chunk that
      saw the hazard started executing.

    Example:
        >>> from rfd_torchrl.tasks.embedded.env import EmbeddedEnv
        >>> env = EmbeddedEnv(num_envs=4, seed=0)
        >>> traj = chunked_rollout(env, lambda o: torch.zeros(4, 10, 2), s=10, max_steps=60)
        >>> table = event_table(traj, hazard_radius=0.15, s=10)  # a robot that stands still
        >>> len(table["lag"]) > 0, bool((table["lag"] == 0).all()), bool(table["failed"].any())
        (True, True, False)
    """
    n, T = traj.batch_size
    obs, act, alive = traj["observation"], traj["action"], traj["alive"]
    cols = {k: [] for k in ("env", "step", "blind", "lag", "failed", "to_failure", "before_replan")}
    events = traj["event"].nonzero().tolist()
    for i, t in events:
        later = traj["event"][i, t + 1:].nonzero()
        end = t + 1 + int(later[0]) + 1 if len(later) else T  # the next event replaces this hazard
        steps = range(t + 1, end)
        visible = [u for u in steps if bool(alive[i, u])]
        hazard = obs[i, t + 1, HAZARD] if t + 1 < T else obs[i, t, HAZARD]
        boundary = next((u for u in range(t + 1, T) if int(traj["phase"][i, u]) == 0), T)
        lag = -1
        for u in visible:
            if bool(ray_misses(obs[i, u, POSITION], act[i, u], hazard, hazard_radius)):
                lag = u - (t + 1)
                break
        hit = traj["failure"][i, t:end].nonzero()
        failed = len(hit) > 0
        to_fail = int(hit[0]) - 1 if failed else -1  # the hit happened at step t + hit[0]
        cols["env"].append(i), cols["step"].append(t), cols["blind"].append(boundary - (t + 1))
        cols["lag"].append(lag), cols["failed"].append(failed), cols["to_failure"].append(to_fail)
        cols["before_replan"].append(failed and t + to_fail + 1 < boundary)
    out = {k: torch.tensor(v, dtype=torch.bool if k in ("failed", "before_replan") else torch.long)
           for k, v in cols.items()}
    return out


def summarize_events(table: dict[str, Tensor], traj: TensorDict) -> dict[str, float]:
    """Headline numbers of :func:`event_table`: success, hits per event, lags, where the hits fall.

    Example:
        >>> t = {"lag": torch.tensor([0, 3, -1]), "blind": torch.tensor([0, 2, 9]),
        ...      "failed": torch.tensor([False, False, True]), "before_replan": torch.tensor([False, False, True]),
        ...      "to_failure": torch.tensor([-1, -1, 8])}
        >>> traj = TensorDict({"success": torch.tensor([[True], [False]])}, [2, 1])
        >>> round(summarize_events(t, traj)["hit_rate"], 4), summarize_events(t, traj)["mean_lag"]
        (0.3333, 1.5)
    """
    events = len(table["lag"])
    reacted = table["lag"] >= 0
    out = {
        "episodes": int(traj.batch_size[0]),
        "success_rate": float(traj["success"].any(-1).float().mean()),
        "events": events,
        "hit_rate": float(table["failed"].float().mean()) if events else float("nan"),
        "no_reaction_rate": float((~reacted).float().mean()) if events else float("nan"),
        "mean_lag": float(table["lag"][reacted].float().mean()) if bool(reacted.any()) else float("nan"),
        "mean_lag_after_replan": float((table["lag"] - table["blind"])[reacted].float().mean())
        if bool(reacted.any()) else float("nan"),
        "mean_blind": float(table["blind"].float().mean()) if events else float("nan"),
    }
    hits = table["failed"]
    out["hits_before_replan_share"] = float(table["before_replan"][hits].float().mean()) if bool(hits.any()) else 0.0
    out["mean_steps_to_hit"] = float(table["to_failure"][hits].float().mean()) if bool(hits.any()) else float("nan")
    # hit rate by how long the chunk ran blind (short: 0-3 steps, long: >= 4 steps)
    for name, sel in (("hit_rate_blind_short", table["blind"] < 4), ("hit_rate_blind_long", table["blind"] >= 4)):
        out[name] = float(hits[sel].float().mean()) if bool(sel.any()) else float("nan")
    return out


def probe_r2(features: Tensor, target: Tensor, *, ridge: float = 1e-3, test_fraction: float = 0.25,
             seed: int = 0) -> float:
    """Held-out R² of a ridge-regression probe ``features -> target`` (features standardised, bias fitted).

    Example:
        >>> x = torch.randn(400, 5)
        >>> y = x @ torch.randn(5, 2)
        >>> probe_r2(x, y) > 0.99
        True
    """
    n = len(features)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
    n_test = max(1, int(test_fraction * n))
    te, tr = perm[:n_test], perm[n_test:]
    x, y = features.double(), target.double().reshape(n, -1)
    mu, sd = x[tr].mean(0), x[tr].std(0).clamp_min(1e-9)
    x = torch.cat([(x - mu) / sd, torch.ones(n, 1, dtype=x.dtype)], -1)
    a = x[tr].T @ x[tr] + ridge * len(tr) * torch.eye(x.shape[1], dtype=x.dtype)
    w = torch.linalg.solve(a, x[tr].T @ y[tr])
    resid = y[te] - x[te] @ w
    total = y[te] - y[tr].mean(0)
    return float(1 - resid.pow(2).sum() / total.pow(2).sum())


def demonstrator_success(env, demo, *, d: int | None, s: int = 10, horizon: int = 50,
                         max_steps: int | None = None) -> tuple[Tensor, Tensor]:
    """Success and failure ``[N]`` of each env's first episode under the demonstrator, with stale plans.

    ``d=None``: the demonstrator acts every step (synchronous). Otherwise chunked
    execution at delay ``d``: the first chunk is planned at step 0 (the robot waits for
    it); the plan for the handoff at ``t`` is made at ``t - d`` from the state then, with
    the ``d`` actions still to run as its committed prefix (``demo.plan(horizon,
    prefix)``), and its positions ``d : d + s`` run over ``[t, t + s)``. ``d = 0`` is
    synchronous chunking. A hazard that appears after ``t - d`` is unknown to the plan.
    ``max_steps`` defaults to the env's ``config.max_steps`` (the embedded env); any env
    whose demonstrator has ``plan(horizon, prefix)`` works (the robosuite demonstrators
    plan in the simulator). Failures are read from ``("info", "failure")`` when the env
    writes it.

    Example:
        >>> from rfd_torchrl.tasks.embedded.demonstrator import EmbeddedDemonstrator
        >>> from rfd_torchrl.tasks.embedded.env import EmbeddedEnv, EmbeddedEnvConfig
        >>> env = EmbeddedEnv(EmbeddedEnvConfig(events=False), num_envs=16, seed=0)
        >>> ok, failed = demonstrator_success(env, EmbeddedDemonstrator(env, seed=0), d=10)
        >>> bool(ok.all()), bool(failed.any())
        (True, False)
    """
    if d is not None and not 0 <= d <= s or s + (d or 0) > horizon:
        raise ValueError(f"need 0 <= d <= s and s + d <= horizon, got d={d!r}, s={s!r}, horizon={horizon!r}")
    n = env.batch_size[0]
    td = env.reset()
    over = torch.zeros(n, dtype=torch.bool)
    success, failure = torch.zeros(n, dtype=torch.bool), torch.zeros(n, dtype=torch.bool)
    chunk = pending = None
    max_steps = env.config.max_steps if max_steps is None else int(max_steps)
    for t in range(max_steps):
        if d is None:
            action = demo(td)["action"]
        else:
            handoff = t > 0 and t % s == 0
            if t == 0:
                chunk = demo.plan(horizon)[:, :s]
            if handoff and d > 0:  # (with d = s the next inference starts now, from this chunk)
                chunk = pending[:, d:d + s]
            if (t + d) % s == 0 and t + d >= s:  # inference for the handoff at t + d starts now
                j = t % s
                pending = demo.plan(horizon, chunk[:, j:j + d] if d > 0 else None)
            if handoff and d == 0:
                chunk = pending[:, :s]
            action = chunk[:, t % s]
        td["action"] = action
        nxt = env.step(td)["next"]
        success |= nxt["success"].reshape(n) & ~over
        if ("info", "failure") in nxt.keys(True):
            failure |= nxt["info", "failure"].reshape(n) & ~over
        over |= nxt["done"].reshape(n)
        td = nxt
        if bool(over.all()):
            break
    return success, failure
