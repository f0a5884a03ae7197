"""The waves of an evaluation: which episodes run together, and the seeds that make each wave independent.

:func:`~rfd_torchrl.eval.closed_loop.evaluate` (and the real-time runtime,
:func:`rfd_torchrl.runtime.realtime_evaluate`) plays its episodes in consecutive waves of
at most ``batch_size`` envs (:func:`episode_waves`). Wave ``w`` seeds its env and delay
transform with :func:`wave_seed` and, through :class:`WaveSeeds`, reseeds the actor's
generators and the global torch RNG, so a wave's outcomes depend on its seeds alone: waves
can run on other ranks or be reloaded from disk (``docs/scale.md``).
"""
from __future__ import annotations

import functools
from typing import Callable, Sequence

import torch
from torchrl.envs import EnvBase

from rfd_torchrl.utils.checks import check_int

__all__ = ["episode_waves", "wave_count", "wave_seed", "WaveSeeds"]


def wave_count(episodes: int, batch_size: int | None = None) -> int:
    """How many waves :func:`episode_waves` makes of ``episodes`` at ``batch_size`` envs (one without a size).

    Example:
        >>> wave_count(5, 2), wave_count(5), wave_count(4, 2)
        (3, 1, 2)
    """
    return 1 if batch_size is None else -(-int(episodes) // check_int("batch_size", batch_size))


def episode_waves(env, episodes: int, *, batch_size: int | None = None, index_waves: bool = False
                  ) -> list[tuple[int, Callable | EnvBase, int]]:
    """The waves of :func:`evaluate`: ``(wave, env factory or env, number of envs)`` per wave.

    ``batch_size`` envs at once (the last wave smaller); with ``index_waves`` wave ``w``'s
    factory is ``env(n, first_index=start)``. Seed wave ``w`` with :func:`wave_seed`.
    Shared with the real-time runtime (:func:`rfd_torchrl.runtime.realtime_evaluate`), so
    both play the same episodes.

    Example:
        >>> [(w, n) for w, _, n in episode_waves(lambda n: None, 5, batch_size=2)]
        [(0, 2), (1, 2), (2, 1)]
    """
    size = episodes if batch_size is None else check_int("batch_size", batch_size)
    starts = list(range(0, episodes, size))
    if (len(starts) > 1 or index_waves) and isinstance(env, EnvBase):
        raise ValueError(f"batch_size={batch_size} < episodes={episodes} (or index_waves) needs an env factory, "
                         "got an env instance")
    return [(w, functools.partial(env, first_index=start) if index_waves else env, min(size, episodes - start))
            for w, start in enumerate(starts)]


class WaveSeeds:
    """Reseeds an actor's generators (and the global torch RNG) at each wave of :func:`evaluate` after the first.

    ``enter(w)`` with ``w > 0`` seeds each generator with :func:`wave_seed`
    ``(its initial seed, w)`` and the global RNG with ``wave_seed(torch.initial_seed(), w)``,
    the seeds read when this object was made; ``enter(0)`` changes nothing. So a wave
    draws the same noise whichever waves ran before it in this process (other ranks,
    reloaded waves), and a single wave draws what it always did.

    Example:
        >>> g = torch.Generator().manual_seed(4)
        >>> seeds = WaveSeeds([g])
        >>> seeds.enter(2); first = torch.rand(1, generator=g)
        >>> _ = torch.rand(5, generator=g); seeds.enter(2)
        >>> torch.equal(torch.rand(1, generator=g), first)
        True
    """

    def __init__(self, generators: Sequence[torch.Generator] = ()):
        self.generators = list(generators)
        self.seeds = [g.initial_seed() for g in self.generators]
        self.global_seed = torch.initial_seed()

    def enter(self, wave: int) -> None:
        """Seeds everything for wave ``wave`` (nothing for wave 0)."""
        if wave == 0:
            return
        for g, seed in zip(self.generators, self.seeds):
            g.manual_seed(wave_seed(seed, wave) % 2**63)
        torch.manual_seed(wave_seed(self.global_seed, wave) % 2**63)


def wave_seed(seed: int, wave: int) -> int:
    """The seed of wave ``wave`` of :func:`evaluate` (wave 0 keeps ``seed``).

    Example:
        >>> wave_seed(3, 0), wave_seed(3, 1) != wave_seed(3, 2)
        (3, True)
    """
    return int(seed) + 7919 * int(wave)
