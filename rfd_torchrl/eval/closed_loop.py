"""Closed-loop evaluation of an actor through the delay transform (paper Sec. 4.2; method.md, Execution timeline).

:func:`evaluate` builds one batch of ``E`` control-rate envs seeded with ``seed``, wraps
it in a :class:`~rfd_torchrl.envs.delay.DelayTransform` at delay ``d`` (also seeded with
``seed``), and collects macro-steps with TorchRL's :class:`~torchrl.collectors.Collector`
until every env has finished exactly one episode (later episodes of an env are ignored).
Because the envs draw their initial states and event sequences from their own seeded
generator at reset, every method, every delay and the synchronous reference (``d = 0``,
an actor reading :data:`keys.OBS_PLUS`) face the same initial states and events.

Reported per run (:class:`EvalResult`): success rate (an episode succeeds if
``"success"`` fired at any executed step) with its 95% Wilson interval, mean return (sum
of rewards), mean episode length in control steps, seam statistics per handoff (the
``("info", "seam")`` summed over a macro-step, i.e. the jump at the switch: mean, max,
violation rate from ``("info", "seam_violation")``) and counts of every other
``("info", *)`` entry, summed over the first episodes, plus the number of handoffs
whose window between ``o-`` and ``o+`` saw a boolean info entry fire
(``"handoff/window/<name>"``, e.g. hazards that appeared after inference started:
reactions no proposer could foresee).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Callable

import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, TransformedEnv
from tqdm.auto import tqdm

from rfd_torchrl import keys
from rfd_torchrl.envs.delay import EXECUTED_STEPS, DelayTransform
from rfd_torchrl.envs.latency import DelayStrategy
from rfd_torchrl.eval.stats import wilson_interval

__all__ = ["EvalResult", "evaluate"]

SEAM, SEAM_VIOLATION = ("info", "seam"), ("info", "seam_violation")


@dataclass
class EvalResult:
    """Summary of :func:`evaluate` (per-episode tensors in ``per_episode``)."""

    episodes: int
    delay: str
    success_rate: float
    success_ci: tuple[float, float]
    mean_return: float
    mean_length: float
    seam_mean: float
    seam_max: float
    seam_violation_rate: float
    event_counts: dict[str, float]
    unfinished: int
    per_episode: dict[str, torch.Tensor] = field(repr=False)

    def as_dict(self) -> dict:
        """A plain dict (per-episode tensors as lists)."""
        out = asdict(self)
        out["per_episode"] = {k: v.tolist() for k, v in self.per_episode.items()}
        return out


def _flat(value: torch.Tensor, n: int) -> torch.Tensor:
    return value.reshape(n, -1)


def evaluate(
    env: EnvBase | Callable[[int], EnvBase],
    actor: Callable[[TensorDictBase], TensorDictBase],
    *,
    episodes: int,
    delay: int | DelayStrategy,
    s: int,
    H: int,
    seed: int = 0,
    max_macro_steps: int = 1000,
    progress: bool = True,
    transform_kwargs: dict | None = None,
) -> EvalResult:
    """Runs ``actor`` for ``episodes`` episodes at delay ``delay`` and summarises them.

    Args:
        env: a control-rate env with ``batch_size [episodes]``, or a factory
            ``num_envs -> env``; it is seeded with ``seed`` here.
        actor: writes :data:`keys.ACTION_CHUNK` ``[E, H, A]`` from the handoff entries.

    Keyword Args:
        episodes: ``E``, one episode per env of the batch.
        delay, s, H: passed to :class:`~rfd_torchrl.envs.delay.DelayTransform`.
        seed: seeds the env and the transform's delay generator (shared by methods).
        max_macro_steps: stop after this many handoffs; unfinished episodes are
            counted in ``unfinished`` and scored as they stand.
        progress: show a tqdm bar over finished episodes.
        transform_kwargs: extra :class:`DelayTransform` keyword arguments.

    Example:
        >>> from rfd_torchrl import keys
        >>> from rfd_torchrl.envs.testing import IntegratorEnv
        >>> def still(td):  # zero actions: every episode is truncated at max_steps
        ...     return td.set(keys.ACTION_CHUNK, torch.zeros(*td.batch_size, 4, 1))
        >>> res = evaluate(lambda n: IntegratorEnv(n, 1, max_steps=5, success_tol=0.0), still,
        ...                episodes=3, delay=1, s=2, H=4, progress=False)
        >>> res.mean_length, res.success_rate
        (5.0, 0.0)
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    if isinstance(max_macro_steps, bool) or not isinstance(max_macro_steps, int) or max_macro_steps < 1:
        raise ValueError(f"max_macro_steps must be an integer >= 1, got {max_macro_steps!r}")
    base = env if isinstance(env, EnvBase) else env(episodes)
    if not isinstance(base, EnvBase):
        raise TypeError(f"env must be an EnvBase or a factory returning one, got {base!r}")
    if tuple(base.batch_size) != (episodes,):
        raise ValueError(f"the env batch must be [episodes]=[{episodes}], got {tuple(base.batch_size)}")
    base.set_seed(seed)
    transform = DelayTransform(delay, s=s, H=H, seed=seed, **(transform_kwargs or {}))
    tenv = TransformedEnv(base, transform)
    spec_keys = set(tenv.full_observation_spec.keys(True, True))
    info_keys = [k for k in spec_keys if isinstance(k, tuple) and k[0] == "info" and k not in (SEAM, SEAM_VIOLATION)]
    # ("handoff", "window", name): the entry fired between o- and o+ (unforeseeable by a generator)
    info_keys += sorted(k for k in spec_keys if isinstance(k, tuple) and k[:2] == (keys.HANDOFF, "window"))

    E = episodes
    finished = torch.zeros(E, dtype=torch.bool)
    ret, length, handoffs = torch.zeros(E), torch.zeros(E, dtype=torch.long), torch.zeros(E, dtype=torch.long)
    success = torch.zeros(E, dtype=torch.bool)
    seam_sum, seam_max, violations = torch.zeros(E), torch.zeros(E), torch.zeros(E)
    events = {k: torch.zeros(E) for k in info_keys}

    collector = Collector(tenv, actor, frames_per_batch=E, total_frames=-1)
    bar = tqdm(total=E, disable=not progress, desc=f"eval d={delay}")
    steps = 0
    try:
        for batch in collector:
            nxt = batch["next"].reshape(-1)  # one macro-step per batch: [E]
            live = ~finished
            ret += torch.where(live, _flat(nxt["reward"], E).sum(-1), 0.0)
            length += torch.where(live, nxt[EXECUTED_STEPS].reshape(E), 0)
            handoffs += live.long()
            if "success" in spec_keys:
                success |= live & _flat(nxt["success"], E).any(-1)
            if SEAM in spec_keys:
                seam = _flat(nxt[SEAM], E).float().sum(-1)
                seam_sum += torch.where(live, seam, 0.0)
                seam_max = torch.where(live, torch.maximum(seam_max, seam), seam_max)
            if SEAM_VIOLATION in spec_keys:
                violations += (live & _flat(nxt[SEAM_VIOLATION], E).any(-1)).float()
            for k in info_keys:
                events[k] += torch.where(live, _flat(nxt[k], E).float().sum(-1), 0.0)
            done = _flat(nxt["done"], E).any(-1)
            newly = live & done
            finished |= newly
            bar.update(int(newly.sum()))
            steps += 1
            if bool(finished.all()) or steps >= max_macro_steps:
                break
    finally:
        bar.close()
        collector.shutdown()

    n_handoffs = handoffs.clamp_min(1).float()
    k = int(success.sum())
    per_episode = dict(success=success, ret=ret, length=length, handoffs=handoffs, seam_mean=seam_sum / n_handoffs,
                       seam_max=seam_max, violation_rate=violations / n_handoffs, finished=finished)
    return EvalResult(
        episodes=E,
        delay=repr(delay),
        success_rate=k / E,
        success_ci=wilson_interval(k, E),
        mean_return=float(ret.mean()),
        mean_length=float(length.float().mean()),
        seam_mean=float(seam_sum.sum() / handoffs.sum().clamp_min(1)),
        seam_max=float(seam_max.max()),
        seam_violation_rate=float(violations.sum() / handoffs.sum().clamp_min(1)),
        event_counts={"/".join(k): float(v.sum()) for k, v in events.items()},
        unfinished=int((~finished).sum()),
        per_episode=per_episode,
    )
