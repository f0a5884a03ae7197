"""LeRobot datasets (``LeRobotDataset``, LeRobot 0.4.4's v3 layout) as the library's :class:`Demonstrations`.

A VLA checkpoint such as SmolVLA's LIBERO model was trained on a ``LeRobotDataset``; the
paper's students and resolver train on handoff tuples ``(o-, P, o+, B_D)`` built from the
same data (:func:`~rfd_torchrl.data.replay.make_training_buffer` on the demonstrations
returned here, ``s = 25`` and ``d in 0..20`` on LIBERO). :func:`load_lerobot_demos` reads a
dataset (a hub id, or a local ``root``) into memory-mapped :class:`Demonstrations` whose
``"observation"`` holds the policy's inputs under the env's names (camera frames as
``uint8`` ``[3, S, S]``, the state, the tokenised instruction), after checking that the
dataset's features are the ones the policy reads. :func:`write_lerobot_dataset` writes
episodes in LeRobot's own format (what the offline smoke run records from the simulator).
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, Mapping, Sequence

import torch
from tensordict import TensorDict

from rfd_torchrl import keys
from rfd_torchrl.utils.optional import optional_stack
from rfd_torchrl.data.demos import EPISODE, STEP, Demonstrations, _make_buffer

__all__ = ["write_lerobot_dataset", "load_lerobot_demos", "open_lerobot_dataset", "check_features"]

#: The instruction's tokens and attention mask, as SmolVLA's processors name them.
LANG_TOKENS, LANG_MASK = "observation.language.tokens", "observation.language.attention_mask"


def write_lerobot_dataset(root: str | os.PathLike, repo_id: str, episodes: Sequence[Mapping[str, torch.Tensor]],
                          tasks: Sequence[str], *, fps: int, robot_type: str = "panda") -> Path:
    """Writes ``episodes`` as a ``LeRobotDataset`` at ``root`` (images stored as PNG frames, no video).

    Each episode maps LeRobot feature names to ``[T, ...]`` tensors: images as ``uint8``
    ``[T, 3, S, S]`` (channels first, as the library stores them), anything else as
    floats; ``"action"`` is required. ``tasks[e]`` is episode ``e``'s instruction.

    Example:
        >>> import tempfile
        >>> ep = {"observation.state": torch.zeros(3, 2), "action": torch.ones(3, 1),
        ...       "observation.images.image": torch.zeros(3, 3, 8, 8, dtype=torch.uint8)}
        >>> root = write_lerobot_dataset(tempfile.mkdtemp() + "/ds", "local/x", [ep], ["lift"], fps=10)
        >>> open_lerobot_dataset("local/x", root).num_frames
        3
    """
    with optional_stack("smolvla", "LeRobot datasets"):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if len(episodes) == 0 or len(tasks) != len(episodes):
        raise ValueError(f"need one task string per episode, got {len(tasks)} tasks for {len(episodes)} episodes")
    first = episodes[0]
    if "action" not in first:
        raise KeyError(f"an episode needs an 'action' entry; it has {sorted(first)}")
    features = {}
    for name, value in first.items():
        if value.dtype == torch.uint8:
            c, h, w = value.shape[1:]
            features[name] = {"dtype": "image", "shape": (h, w, c), "names": ["height", "width", "channels"]}
        else:
            features[name] = {"dtype": "float32", "shape": tuple(value.shape[1:]), "names": None}
    root = Path(root)
    with _quiet():
        dataset = LeRobotDataset.create(repo_id, fps=int(fps), features=features, root=root, robot_type=robot_type,
                                        use_videos=False, image_writer_threads=0)
        for episode, task in zip(episodes, tasks):
            if set(episode) != set(features):
                raise KeyError(f"every episode needs the features {sorted(features)}, got {sorted(episode)}")
            for t in range(len(episode["action"])):
                frame = {name: (v[t].permute(1, 2, 0).numpy() if v.dtype == torch.uint8 else v[t].float().numpy())
                         for name, v in episode.items()}
                dataset.add_frame({**frame, "task": str(task)})
            dataset.save_episode()
        dataset.finalize()
    return root


def open_lerobot_dataset(repo_id: str, root: str | os.PathLike | None = None):
    """``LeRobotDataset(repo_id, root=root)``, with an error that says how to get the data when it cannot load.

    ``root=None`` reads the hub (or its cache); without network access the error names the
    id and how to download it beforehand.

    Example:
        >>> open_lerobot_dataset("local/none", "/nonexistent/ds")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        OSError: could not load the LeRobot dataset 'local/none' from /nonexistent/ds ...
    """
    with optional_stack("smolvla", "LeRobot datasets"):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

    where = "the hub" if root is None else str(root)
    try:
        with _quiet():
            return LeRobotDataset(repo_id, root=None if root is None else Path(root))
    except Exception as err:  # unreachable hub, missing files, malformed id: all the same for the user
        raise OSError(
            f"could not load the LeRobot dataset {repo_id!r} from {where} ({type(err).__name__}: {err}). "
            f"Without network access, download it first (`huggingface-cli download --repo-type dataset {repo_id} "
            f"--local-dir <dir>`) and pass that directory as the dataset's root") from err


def check_features(dataset_features: Mapping[str, Mapping], expected: Mapping[str, tuple[int, ...]], *,
                   source: str = "the dataset") -> None:
    """Checks that ``dataset_features`` (LeRobot's ``meta.features``) holds every ``expected`` name with its shape.

    ``expected`` maps feature names to the shape the policy reads (images channels first,
    ``(3, S, S)``; LeRobot stores image shapes as ``(S, S, 3)``, both are accepted). A
    missing or mis-shaped feature is a ``ValueError`` naming it.

    Example:
        >>> check_features({"observation.state": {"dtype": "float32", "shape": (8,)}}, {"observation.state": (9,)})
        Traceback (most recent call last):
        ...
        ValueError: the dataset's feature 'observation.state' has shape (8,), the policy reads (9,)
    """
    for name, shape in expected.items():
        if name not in dataset_features:
            raise ValueError(f"{source} has no feature {name!r}, which the policy reads; it has "
                             f"{sorted(k for k in dataset_features if k not in _BOOKKEEPING)}")
        feature = dataset_features[name]
        got = tuple(int(x) for x in feature["shape"])
        shape = tuple(int(x) for x in shape)
        image = feature.get("dtype") in ("image", "video")
        if got != shape and not (image and len(got) == 3 and (got[2], got[0], got[1]) == shape):
            raise ValueError(f"{source}'s feature {name!r} has shape {got}, the policy reads {shape}")


_BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def load_lerobot_demos(repo_id: str, *, root: str | os.PathLike | None = None, features: Mapping[str, str],
                       expected: Mapping[str, tuple[int, ...]] | None = None,
                       tokenize: Callable[[list[str]], tuple[torch.Tensor, torch.Tensor]] | None = None,
                       max_episodes: int | None = None, storage_dir: str | os.PathLike | None = None,
                       progress: bool = False) -> Demonstrations:
    """The first ``max_episodes`` episodes of a ``LeRobotDataset`` as :class:`Demonstrations`.

    ``features`` maps dataset feature names to the observation keys they are stored under
    (e.g. ``{"observation.images.image": "image", "observation.state": "state"}``);
    ``expected`` maps the same dataset names to the shapes the policy reads (checked by
    :func:`check_features` before anything is read). Images become ``uint8`` ``[3, S, S]``
    (LeRobot decodes them to floats in ``[0, 1]``; the round trip is exact for 8-bit
    frames). With ``tokenize`` the frame's instruction is stored tokenised under
    ``observation.language.tokens`` / ``.attention_mask`` (what SmolVLA reads). Actions are
    the dataset's ``"action"``; ``storage_dir`` memory-maps the steps.

    Example:
        >>> import tempfile
        >>> ep = {"observation.state": torch.arange(6.).reshape(3, 2), "action": torch.ones(3, 2)}
        >>> root = write_lerobot_dataset(tempfile.mkdtemp() + "/ds", "local/y", [ep, ep], ["a", "b"], fps=10)
        >>> demos = load_lerobot_demos("local/y", root=root, features={"observation.state": "state"})
        >>> demos.num_episodes, demos.data["observation", "state"][2].tolist()
        (2, [4.0, 5.0])
    """
    dataset = open_lerobot_dataset(repo_id, root)
    source = f"LeRobot dataset {repo_id!r}"
    missing = [name for name in (*features, "action") if name not in dataset.meta.features]
    if missing:
        raise ValueError(f"{source} has no feature {missing[0]!r}; it has "
                         f"{sorted(k for k in dataset.meta.features if k not in _BOOKKEEPING)}")
    check_features(dataset.meta.features, dict(expected or {}), source=source)
    starts = [int(x) for x in dataset.meta.episodes["dataset_from_index"]]
    ends = [int(x) for x in dataset.meta.episodes["dataset_to_index"]]
    count = len(starts) if max_episodes is None else min(int(max_episodes), len(starts))
    images = {name for name in features if dataset.meta.features[name]["dtype"] in ("image", "video")}
    by_index = {int(i): str(t) for t, i in zip(dataset.meta.tasks.index, dataset.meta.tasks["task_index"])}
    texts = [by_index[i] for i in sorted(by_index)]  # the instructions, in task_index order
    row = {i: r for r, i in enumerate(sorted(by_index))}
    tokens = mask = None
    if tokenize is not None:  # each instruction once
        tokens, mask = tokenize(texts)
    lengths = torch.tensor([ends[e] - starts[e] for e in range(count)])
    # episode by episode into one buffer (memory-mapped with storage_dir): never the whole set in RAM twice
    buffer = _make_buffer(int(lengths.sum()), storage_dir)
    from tqdm.auto import tqdm

    for e in tqdm(range(count), disable=not progress, desc=f"reading {repo_id}"):
        frames = [dataset[i] for i in range(starts[e], ends[e])]
        n = len(frames)
        obs = {}
        for name, key in features.items():
            value = torch.stack([torch.as_tensor(f[name]) for f in frames])
            obs[key] = (value * 255).round().clamp(0, 255).to(torch.uint8) if name in images else value.float()
        if tokens is not None:
            index = torch.tensor([row[int(f["task_index"])] for f in frames])
            obs[LANG_TOKENS], obs[LANG_MASK] = tokens[index], mask[index].bool()
        action = torch.stack([torch.as_tensor(f["action"]) for f in frames]).float().reshape(n, -1)
        buffer.extend(TensorDict({"observation": TensorDict(obs, [n]), keys.ACTION: action,
                                  EPISODE: torch.full((n,), e, dtype=torch.long), STEP: torch.arange(n)}, [n]))
    first = torch.cat([lengths.new_zeros(1), lengths.cumsum(0)[:-1]])
    return Demonstrations(buffer, first, lengths,
                          metadata={"source": "lerobot", "repo_id": repo_id, "root": None if root is None else str(root),
                                    "tasks": texts, "fps": int(dataset.meta.fps)})


def _quiet():
    """LeRobot logs every file it writes or maps; keep them out of progress bars."""
    import contextlib
    import io
    import logging

    logging.getLogger("datasets").setLevel(logging.ERROR)
    stack = contextlib.ExitStack()
    stack.enter_context(contextlib.redirect_stderr(io.StringIO()))
    return stack
