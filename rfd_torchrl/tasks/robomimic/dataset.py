"""RoboMimic HDF5 datasets: load them as :class:`~rfd_torchrl.data.Demonstrations`, write them.

The layout users download (robomimic's ``*.hdf5``, e.g. ``lift/ph/low_dim_v15.hdf5``)::

    data                     attrs: env_args (JSON: env_name, type, env_kwargs), total
    data/demo_<k>/obs/<key>  [T, d] per observation key (robot0_eef_pos, object, ...)
    data/demo_<k>/actions    [T, A]
    data/demo_<k>/states     [T, S] MuJoCo states
    data/demo_<k>/dones      [T]    (and rewards [T])

:func:`load_robomimic` concatenates the chosen observation keys (in the env's order) into
``"observation"``, keeps the actions, and memory-maps everything when given a storage
directory. :func:`env_from_robomimic` builds the matching
:class:`~rfd_torchrl.tasks.robomimic.env.RobosuiteEnv` from ``env_args`` and
:func:`check_robomimic_env` verifies that the dataset's keys and sizes are the env's,
naming the first mismatch (robomimic's ``object`` is robosuite's ``object-state``).
"""
from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from tensordict import TensorDict

from rfd_torchrl.data.demos import Demonstrations

__all__ = ["read_env_args", "load_robomimic", "env_from_robomimic", "check_robomimic_env", "write_robomimic",
           "ENV_KEY_OF"]

#: robomimic observation key -> robosuite observation key, where they differ.
ENV_KEY_OF = {"object": "object-state"}


def _h5py():
    try:
        import h5py
    except ImportError as err:  # pragma: no cover - installed by make setup
        raise ImportError("reading RoboMimic datasets needs h5py (installed by `make setup`)") from err
    return h5py


def _demo_names(data) -> list[str]:
    names = [k for k in data.keys() if re.fullmatch(r"demo_\d+", k)]
    if not names:
        raise ValueError(f"no data/demo_<k> groups in the file (found {sorted(data.keys())[:5]})")
    return sorted(names, key=lambda k: int(k.split("_")[1]))


def read_env_args(path: str | os.PathLike) -> dict:
    """The ``env_args`` attribute of a RoboMimic file (``env_name``, ``type``, ``env_kwargs``).

    Example:
        >>> import tempfile
        >>> p = write_robomimic(tempfile.mkdtemp() + "/d.hdf5", [{"obs": {"object": np.zeros((2, 3))},
        ...                     "actions": np.zeros((2, 7))}], {"env_name": "Lift", "type": 1, "env_kwargs": {}})
        >>> read_env_args(p)["env_name"]
        'Lift'
    """
    with _h5py().File(path, "r") as f:
        if "data" not in f:
            raise ValueError(f"{path} is not a RoboMimic file: no 'data' group (top level: {sorted(f.keys())})")
        raw = f["data"].attrs.get("env_args")
        if raw is None:
            raise ValueError(f"{path}: data has no env_args attribute")
        return json.loads(raw)


def _dataset_obs_sizes(path) -> dict[str, int]:
    with _h5py().File(path, "r") as f:
        demo = f["data"][_demo_names(f["data"])[0]]
        if "obs" not in demo:
            raise ValueError(f"{path}: demo has no 'obs' entry (keys {sorted(demo.keys())})")
        obs = demo["obs"]
        if not hasattr(obs, "keys"):
            raise ValueError(f"{path}: 'obs' is one flat array {obs.shape}, not a group of named keys; "
                             "a flat observation cannot be matched to the env's keys")
        return {k: int(np.prod(obs[k].shape[1:])) for k in obs.keys()}


def check_robomimic_env(path: str | os.PathLike, env, obs_keys: Sequence[str]) -> None:
    """Raises ``KeyError``/``ValueError`` naming the first dataset key missing from, or sized unlike, ``env``.

    ``env`` is a :class:`~rfd_torchrl.tasks.robomimic.env.RobosuiteEnv`; ``obs_keys`` are the
    dataset's keys to use.
    """
    sizes = _dataset_obs_sizes(path)
    raw = env.sims[0].reset()
    for key in obs_keys:
        if key not in sizes:
            raise KeyError(f"the dataset has no observation {key!r}; it has {sorted(sizes)}")
        env_key = ENV_KEY_OF.get(key, key)
        if env_key not in raw:
            raise KeyError(f"dataset observation {key!r} (env key {env_key!r}) is not an observation of robosuite "
                           f"{env.task}; the env has {sorted(raw)}")
        env_size = int(np.asarray(raw[env_key]).size)
        if env_size != sizes[key]:
            raise ValueError(f"dataset observation {key!r} has size {sizes[key]} but the env's {env_key!r} has "
                             f"size {env_size}")


def _default_keys(task_low_dim: Sequence[str]) -> list[str]:
    inverse = {v: k for k, v in ENV_KEY_OF.items()}
    return [inverse.get(k, k) for k in task_low_dim]


def _absolute_controller(config: dict) -> str:
    """Where a file's ``controller_configs`` (robosuite 1.4 or 1.5 layout) say the arm reads absolute poses ('' if not)."""
    if config.get("control_delta") is False:  # robosuite 1.4, RoboMimic's v1.4 datasets
        return "control_delta: false"
    for name, part in (config.get("body_parts") or {}).items():  # robosuite 1.5
        if isinstance(part, dict) and part.get("input_type") == "absolute":
            return f"body_parts.{name}.input_type: absolute"
    return ""


def env_from_robomimic(path: str | os.PathLike, num_envs: int = 1, *, obs_keys: Sequence[str] | None = None, **kwargs):
    """The :class:`~rfd_torchrl.tasks.robomimic.env.RobosuiteEnv` a RoboMimic file was recorded in, checked against it.

    ``obs_keys`` (dataset names; default RoboMimic's low-dim keys of the task) fix the
    env's observation order; ``kwargs`` go to the env.
    """
    from rfd_torchrl.tasks.robomimic.env import TASKS, RobosuiteEnv

    args = read_env_args(path)
    name = args.get("env_name")
    if name not in TASKS:
        raise ValueError(f"{path}: env_name {name!r} is not a RoboMimic task here ({sorted(TASKS)})")
    env_kwargs = dict(args.get("env_kwargs", {}))
    absolute = _absolute_controller(env_kwargs.get("controller_configs") or {})
    if absolute:
        raise ValueError(f"{path}: its actions are absolute poses ({absolute}); only RoboMimic's delta actions load "
                         f"here (this library's absolute control has a 6D rotation, not a rotation vector)")
    keys = list(obs_keys or _default_keys(TASKS[name].low_dim_keys))
    env = RobosuiteEnv(name, num_envs, obs_keys=tuple(ENV_KEY_OF.get(k, k) for k in keys),
                       control_freq=int(env_kwargs.get("control_freq", 20)), **kwargs)
    check_robomimic_env(path, env, keys)
    return env


def load_robomimic(path: str | os.PathLike, *, obs_keys: Sequence[str] | None = None,
                   storage_dir: str | os.PathLike | None = None, max_episodes: int | None = None) -> Demonstrations:
    """A RoboMimic file as demonstrations: ``"observation"`` = the ``obs_keys`` concatenated, ``"action"``.

    Args:
        path: the ``.hdf5`` file.
        obs_keys: dataset observation keys, concatenated in this order (default the
            task's RoboMimic low-dim keys, the env's order).
        storage_dir: memory-map the steps there (empty or absent directory).
        max_episodes: keep the first ``n`` demos (in ``demo_<k>`` order).

    Example:
        >>> import tempfile
        >>> ep = {"obs": {"object": np.ones((4, 10)), "robot0_eef_pos": np.zeros((4, 3)),
        ...               "robot0_eef_quat": np.zeros((4, 4)), "robot0_gripper_qpos": np.zeros((4, 2))},
        ...       "actions": np.zeros((4, 7))}
        >>> p = write_robomimic(tempfile.mkdtemp() + "/d.hdf5", [ep, ep], {"env_name": "Lift", "type": 1, "env_kwargs": {}})
        >>> demos = load_robomimic(p)
        >>> demos.num_episodes, tuple(demos.data["observation"].shape)
        (2, (8, 19))
    """
    from rfd_torchrl.tasks.robomimic.env import TASKS

    args = read_env_args(path)
    name = args.get("env_name")
    if obs_keys is None:
        if name not in TASKS:
            raise ValueError(f"{path}: env_name {name!r} is not a RoboMimic task here; pass obs_keys")
        obs_keys = _default_keys(TASKS[name].low_dim_keys)
    sizes = _dataset_obs_sizes(path)
    missing = [k for k in obs_keys if k not in sizes]
    if missing:
        raise KeyError(f"{path}: the dataset has no observation {missing}; it has {sorted(sizes)}")
    episodes = []
    with _h5py().File(path, "r") as f:
        names = _demo_names(f["data"])[: max_episodes or None]
        for name_k in names:
            demo = f["data"][name_k]
            obs = np.concatenate([np.asarray(demo["obs"][k], dtype=np.float32).reshape(len(demo["actions"]), -1)
                                  for k in obs_keys], axis=-1)
            actions = np.asarray(demo["actions"], dtype=np.float32)
            if len(obs) != len(actions):
                raise ValueError(f"{path}/{name_k}: {len(obs)} observations but {len(actions)} actions")
            entry = {"observation": torch.from_numpy(obs), "action": torch.from_numpy(actions)}
            if "dones" in demo:
                entry["done"] = torch.from_numpy(np.asarray(demo["dones"]).astype(bool))
            episodes.append(TensorDict(entry, [len(actions)]))
    meta = {"source": str(Path(path).resolve()), "env_args": args, "obs_keys": list(obs_keys), "demos": names}
    return Demonstrations.from_episodes(episodes, storage_dir=storage_dir, metadata=meta)


def write_robomimic(path: str | os.PathLike, episodes: Sequence[dict], env_args: dict) -> Path:
    """Writes episodes in RoboMimic's HDF5 layout (what :func:`load_robomimic` and robomimic read).

    Each episode is a dict with ``"obs"`` (``{key: [T, d]}``), ``"actions"`` ``[T, A]`` and
    optionally ``"states"``, ``"rewards"``, ``"dones"``.
    """
    h5py = _h5py()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    total = 0
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        for k, ep in enumerate(episodes):
            g = data.create_group(f"demo_{k}")
            actions = np.asarray(ep["actions"], dtype=np.float64)
            g.create_dataset("actions", data=actions)
            for key, value in ep["obs"].items():
                g.create_dataset(f"obs/{key}", data=np.asarray(value))
            for key in ("states", "rewards", "dones"):
                if key in ep:
                    g.create_dataset(key, data=np.asarray(ep[key]))
            g.attrs["num_samples"] = len(actions)
            total += len(actions)
        data.attrs["total"] = total
        data.attrs["env_args"] = json.dumps(env_args)
    os.replace(tmp, path)
    return path
