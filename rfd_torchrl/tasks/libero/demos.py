"""A LeRobot dataset recorded in the real LIBERO simulator: the offline stand-in for LIBERO's demonstrations.

The paper's LIBERO students train on the human demonstrations of LeRobot's LIBERO dataset,
which needs the hub. Offline (the smoke run, tests) :func:`record_libero_dataset` rolls
out :class:`WigglePolicy` (smooth random end-effector motions and gripper toggles; a
scripted, not a competent, policy) in :func:`~rfd_torchrl.tasks.libero.env.libero_env` and
writes the episodes in LeRobot's own format with LeRobot's LIBERO feature names
(``observation.images.image`` / ``image2``, ``observation.state``, ``action``), so the
recipe reads them through the same loader as the real dataset.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import torch
from tensordict import TensorDictBase

from rfd_torchrl import keys

__all__ = ["WigglePolicy", "record_libero_dataset"]


class WigglePolicy:
    """Smooth random LIBERO actions: an Ornstein-Uhlenbeck walk of the end-effector deltas, a toggling gripper.

    ``a_t = rho a_{t-1} + sqrt(1 - rho^2) * scale * n_t`` per env for the six pose deltas
    (stationary std ``scale``); the gripper (last coordinate, -1 open / +1 closed) flips
    with probability ``flip_prob`` per step. Seeded; writes ``"action"`` ``[N, 7]``.

    Example:
        >>> from tensordict import TensorDict
        >>> policy = WigglePolicy(2, seed=0)
        >>> td = policy(TensorDict({}, [2]))
        >>> td["action"].shape, set(td["action"][:, -1].tolist()) <= {-1.0, 1.0}
        (torch.Size([2, 7]), True)
    """

    def __init__(self, num_envs: int, *, scale: float = 0.4, rho: float = 0.9, flip_prob: float = 0.03, seed: int = 0):
        self.scale, self.rho, self.flip_prob = float(scale), float(rho), float(flip_prob)
        self.generator = torch.Generator().manual_seed(int(seed))
        self.pose = torch.zeros(int(num_envs), 6)
        self.gripper = -torch.ones(int(num_envs), 1)

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        noise = torch.randn(self.pose.shape, generator=self.generator)
        self.pose = self.rho * self.pose + (1 - self.rho ** 2) ** 0.5 * self.scale * noise
        flip = torch.rand(self.gripper.shape, generator=self.generator) < self.flip_prob
        self.gripper = torch.where(flip, -self.gripper, self.gripper)
        return td.set(keys.ACTION, torch.cat([self.pose.clamp(-1, 1), self.gripper], -1))


def record_libero_dataset(root: str | os.PathLike, repo_id: str, suite: str, task_ids: Sequence[int],
                          episodes: int, *, max_steps: int, image_size: int, wrist: bool = True, num_envs: int = 2,
                          seed: int = 0, fps: int = 10, progress: bool = False) -> Path:
    """Rolls out :class:`WigglePolicy` for ``episodes`` episodes and writes them as a ``LeRobotDataset`` at ``root``.

    Env ``i`` of the ``num_envs`` plays task ``task_ids[i % T]`` of ``suite`` from its
    initial states 0, 1, ... in turn (:func:`~rfd_torchrl.tasks.libero.env.libero_env` with
    ``episodes_per_task = 1``); an episode lasts ``max_steps`` control steps unless it
    succeeds first, and its instruction is its task's. Returns ``root``.

    Example:
        >>> import tempfile
        >>> from rfd_torchrl.data.lerobot import open_lerobot_dataset
        >>> root = record_libero_dataset(tempfile.mkdtemp() + "/ds", "local/wiggle", "libero_goal", [0], 1,
        ...                              max_steps=3, image_size=32, wrist=False, num_envs=1)
        >>> ds = open_lerobot_dataset("local/wiggle", root)
        >>> ds.num_episodes, ds.num_frames, ds.meta.features["observation.state"]["shape"]
        (1, 3, (8,))
    """
    from rfd_torchrl.data.demos import record_demonstrations
    from rfd_torchrl.data.lerobot import write_lerobot_dataset
    from rfd_torchrl.tasks.libero.env import LIBERO_FEATURES, libero_env, libero_instruction

    env = libero_env(suite, list(task_ids), num_envs, seed=seed, episodes_per_task=1, image_size=image_size,
                     wrist=wrist, max_steps=max_steps)
    try:
        demos = record_demonstrations(env, WigglePolicy(num_envs, seed=seed), episodes, max_steps=max_steps,
                                      extra_keys=[("libero", "task_id")], seed=seed, progress=progress)
    finally:
        env.close()
    names = {key: name for name, key in LIBERO_FEATURES.items()}  # env key -> LeRobot feature
    out, tasks = [], []
    for e in range(demos.num_episodes):
        ep = demos.episode(e)
        obs = ep["observation"]
        out.append({**{names[k]: obs[k] for k in names if k in obs.keys()}, "action": ep[keys.ACTION]})
        tasks.append(libero_instruction(suite, int(ep["libero", "task_id"][0])))
    return write_lerobot_dataset(root, repo_id, out, tasks, fps=fps)
