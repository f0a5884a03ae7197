"""LIBERO with a LeRobot VLA as a :class:`~.task.Task`: the paper's LIBERO experiment on the shared stages.

The VLA is a released checkpoint of one of the families in :data:`LIBERO_CHECKPOINTS`
(SmolVLA, π0, π0.5; ``task.pretrained``: no base training); the
demonstrations are the ``LeRobotDataset`` it was trained on (images included,
memory-mapped); the env is TorchRL's ``LiberoEnv`` through
:func:`~rfd_torchrl.tasks.libero.env.libero_env`, whose episode ``g`` of a batch is task
``g // episodes_per_task`` from initial state ``g % episodes_per_task``, so every method
and delay sees the same tasks and initial states (the paper: 40 tasks x 50 episodes).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping, Sequence

from torchrl.envs import EnvBase

from rfd_torchrl.tasks.libero.env import LIBERO_FEATURES, LIBERO_SUITES, check_libero_tasks, suites_env
from rfd_torchrl.models.interface import FlowPolicy
from rfd_torchrl.tasks.base import Task

__all__ = ["libero_task", "libero_pairs", "mean_max_steps", "policy_inputs", "check_chunking", "suite_success", "suite_table", "LIBERO_CHECKPOINTS",
           "checkpoint_of"]

#: The released LIBERO checkpoint of each VLA family (the recipe's ``vla.checkpoint: null``).
LIBERO_CHECKPOINTS = {"smolvla": "HuggingFaceVLA/smolvla_libero", "pi0": "lerobot/pi0_libero_base",
                      "pi05": "lerobot/pi05_libero"}


def checkpoint_of(family: str, checkpoint: str | None = None) -> str:
    """``checkpoint``, or the family's released LIBERO checkpoint when it is ``None``; an unknown family is an error.

    Example:
        >>> checkpoint_of("pi05")
        'lerobot/pi05_libero'
    """
    if family not in LIBERO_CHECKPOINTS:
        raise ValueError(f"unknown VLA family {family!r}; expected one of {sorted(LIBERO_CHECKPOINTS)}")
    return LIBERO_CHECKPOINTS[family] if checkpoint is None else checkpoint


def policy_inputs(checkpoint: str) -> tuple[dict[str, tuple[int, ...]], int]:
    """The checkpoint's image and state inputs ``{LeRobot name: shape}`` and its ``chunk_size`` (reads ``config.json``).

    Example:
        >>> import tempfile
        >>> from rfd_torchrl.models.smolvla_tiny import tiny_smolvla, save_smolvla
        >>> d = tempfile.mkdtemp()
        >>> path = save_smolvla(d + "/ckpt", *tiny_smolvla(d + "/vlm", state_dim=8, action_dim=7))
        >>> policy_inputs(str(path))
        ({'observation.state': (8,), 'observation.images.image': (3, 64, 64)}, 16)
    """
    config = _read_config(checkpoint)
    inputs = {name: tuple(int(x) for x in f["shape"]) for name, f in config["input_features"].items()
              if f["type"] in ("STATE", "VISUAL")}
    return inputs, int(config["chunk_size"])


def _read_config(checkpoint: str) -> dict:
    path = Path(checkpoint)
    if path.is_dir():
        file = path / "config.json"
    else:  # a hub id: the real download path (or the local cache with HF_HUB_OFFLINE=1)
        try:
            from huggingface_hub import hf_hub_download

            file = Path(hf_hub_download(checkpoint, "config.json"))
        except Exception as err:  # unreachable hub, unknown id
            raise OSError(f"could not load the VLA checkpoint {checkpoint!r} ({type(err).__name__}: {err}). "
                          f"Without network access, download it first (`huggingface-cli download {checkpoint} "
                          "--local-dir <dir>`) and set vla.checkpoint=<dir>") from err
    if not file.is_file():
        raise OSError(f"{checkpoint!r} is not a LeRobot policy checkpoint: it has no config.json")
    return json.loads(file.read_text())


def check_chunking(H: int, s: int, delays: Sequence[int], chunk_size: int | None = None) -> None:
    """Checks ``s + d <= H`` for every delay and ``H <= chunk_size``, naming the offending values.

    Example:
        >>> check_chunking(50, 25, [5, 10, 15, 20], 50)
        >>> check_chunking(50, 25, [30], 50)
        Traceback (most recent call last):
        ...
        ValueError: s + d = 25 + 30 = 55 exceeds the chunk length H = 50: a handoff needs d committed and s executed actions of one chunk
    """
    if chunk_size is not None and H > chunk_size:
        raise ValueError(f"chunk length H = {H} exceeds the checkpoint's chunk_size = {chunk_size}")
    for d in delays:
        if s + d > H:
            raise ValueError(f"s + d = {s} + {d} = {s + d} exceeds the chunk length H = {H}: a handoff needs d "
                             "committed and s executed actions of one chunk")


def libero_task(suites: Sequence[str], task_ids: Mapping[str, Sequence[int] | None] | None = None, *, checkpoint: str,
                dataset: Mapping[str, str | None], horizon: int, max_steps: Mapping[str, int],
                episodes_per_task: int = 50, image_size: int = 256, wrist: bool = True, settle_steps: int = 10,
                max_envs: int | None = 16, progress: bool = False, family: str = "smolvla") -> Task:
    """The LIBERO suites ``suites`` (their ``task_ids``, default all) with the VLA ``checkpoint`` as the VLA.

    ``family`` (``"smolvla"``, ``"pi0"``, ``"pi05"``) picks the adapter
    (:class:`~rfd_torchrl.models.SmolVLAFlowPolicy`, :class:`~rfd_torchrl.models.PI0FlowPolicy`,
    :class:`~rfd_torchrl.models.PI05FlowPolicy`) and what env and dataset store for the
    instruction: the model's tokens (SmolVLA, π0), or its UTF-8 bytes for π0.5, whose prompt
    holds the state and is built per observation. π's action tokens attend bidirectionally,
    so ``horizon`` must be its ``chunk_size``.

    ``dataset`` holds ``repo_id`` and ``root`` (``None``: the hub) of the ``LeRobotDataset``
    whose episodes are the demonstrations; its features must be the checkpoint's inputs
    (a missing or mis-shaped one is named). ``max_steps[suite]`` caps the episodes of each
    suite; ``image_size`` must be the checkpoint's image size and ``wrist`` is needed
    when the checkpoint reads a second camera. Evaluation episodes form one list over
    ``(suite, task, initial state)`` (``index_waves``), ``episodes_per_task`` per task.
    ``progress`` shows a bar while the dataset is read (the full one is large).

    Example:
        >>> import tempfile
        >>> from rfd_torchrl.models.smolvla_tiny import tiny_smolvla, save_smolvla
        >>> d = tempfile.mkdtemp()
        >>> path = str(save_smolvla(d + "/ckpt", *tiny_smolvla(d + "/vlm", state_dim=8, action_dim=7)))
        >>> task = libero_task(["libero_goal"], {"libero_goal": [0, 3]}, checkpoint=path,
        ...                    dataset={"repo_id": "local/none", "root": d + "/ds"}, horizon=16,
        ...                    max_steps={"libero_goal": 30}, episodes_per_task=2, image_size=64, wrist=False)
        >>> task.pretrained == path, task.settings["tasks"], task.index_waves
        (True, [['libero_goal', 0], ['libero_goal', 3]], True)
    """
    suites = list(suites)
    pairs = libero_pairs(suites, task_ids)
    missing = [s for s in suites if s not in max_steps]
    if missing:
        raise ValueError(f"max_steps has no entry for suite {missing[0]!r}; it has {sorted(max_steps)}")
    checkpoint_of(family, checkpoint)
    inputs, chunk_size = policy_inputs(checkpoint)
    check_chunking(horizon, 0, (), chunk_size)
    if family != "smolvla" and horizon != chunk_size:
        raise ValueError(f"a {family} policy's horizon is its whole chunk (bidirectional action tokens): "
                         f"H = {horizon}, chunk_size = {chunk_size}")
    unread = sorted(set(inputs) - set(LIBERO_FEATURES))
    if unread:
        raise ValueError(f"the checkpoint reads {unread}, which the LIBERO env does not provide "
                         f"(it provides {sorted(LIBERO_FEATURES)})")
    if "observation.images.image2" in inputs and not wrist:
        raise ValueError("the checkpoint reads the wrist camera (observation.images.image2): set wrist=true")
    for name, shape in inputs.items():
        if name.startswith("observation.images.") and tuple(shape) != (3, image_size, image_size):
            raise ValueError(f"image_size = {image_size}, but the checkpoint reads {name} of shape {shape}")
    features = {name: LIBERO_FEATURES[name] for name in inputs}  # also the policy's key_map
    tokenizers: dict = {}

    def tokenize(texts):
        if "fn" not in tokenizers:  # loaded once per process, without the weights
            if family == "smolvla":
                from rfd_torchrl.models.smolvla import load_tokenizer

                tokenizers["fn"] = load_tokenizer(checkpoint)
            else:
                from rfd_torchrl.models.pi0 import load_instruction_encoder

                tokenizers["fn"] = load_instruction_encoder(checkpoint, family)
        return tokenizers["fn"](texts)

    def make_env(num_envs: int, seed: int | None = None, first_index: int = 0) -> EnvBase:
        return suites_env(pairs, num_envs, seed=0 if seed is None else seed, first_index=first_index,
                          episodes_per_task=episodes_per_task, image_size=image_size, wrist=wrist,
                          max_steps=max_steps, settle_steps=settle_steps, tokenize=tokenize)

    def make_demonstrator(env_: EnvBase, seed: int = 0):
        raise RuntimeError(f"LIBERO's demonstrations are the LeRobot dataset {dataset['repo_id']!r}, not a demonstrator")

    def make_policy() -> FlowPolicy:
        if family == "smolvla":
            from rfd_torchrl.models.smolvla import SmolVLAFlowPolicy

            return SmolVLAFlowPolicy.from_pretrained(checkpoint, key_map=features, horizon=horizon, trainable="none")
        from rfd_torchrl.models.pi0 import PI0FlowPolicy, PI05FlowPolicy

        cls = PI0FlowPolicy if family == "pi0" else PI05FlowPolicy
        return cls.from_pretrained(checkpoint, key_map=features, trainable="none",
                                   language="tokens" if family == "pi0" else "utf8")

    def load_demos(episodes: int | None):
        from rfd_torchrl.data.lerobot import load_lerobot_demos

        return load_lerobot_demos(dataset["repo_id"], root=dataset.get("root"), features=features, expected=inputs,
                                  tokenize=tokenize, max_episodes=episodes, progress=progress)

    return Task(
        name="libero",
        make_env=make_env,
        make_demonstrator=make_demonstrator,
        make_policy=make_policy,
        max_steps=max(int(max_steps[s]) for s in suites),
        settings={"suites": suites, "tasks": [[s, t] for s, t in pairs], "family": family, "checkpoint": checkpoint,
                  "dataset": {"repo_id": dataset["repo_id"], "root": dataset.get("root")},
                  "episodes_per_task": int(episodes_per_task), "image_size": int(image_size), "wrist": bool(wrist),
                  "settle_steps": int(settle_steps), "max_steps": {s: int(max_steps[s]) for s in suites},
                  "horizon": int(horizon)},
        event_key=None,
        max_envs=max_envs,
        load_demos=load_demos,
        pretrained=checkpoint,
        index_waves=True,
        control_hz=20.0,  # LIBERO's robosuite controllers run at control_freq = 20
    )


def libero_pairs(suites: Sequence[str], task_ids: Mapping[str, Sequence[int] | None] | None = None
                 ) -> list[tuple[str, int]]:
    """The ``(suite, task)`` pairs of ``suites`` in play order (``task_ids`` per suite; default every task).

    Example:
        >>> libero_pairs(["libero_goal", "libero_10"], {"libero_goal": [0, 3]})[:3]
        [('libero_goal', 0), ('libero_goal', 3), ('libero_10', 0)]
    """
    suites = list(suites)
    unknown = [s for s in suites if s not in LIBERO_SUITES]
    if unknown:
        raise ValueError(f"unknown LIBERO suite {unknown[0]!r}; expected some of {sorted(LIBERO_SUITES)}")
    task_ids = dict(task_ids or {})
    extra = sorted(set(task_ids) - set(suites))
    if extra:
        raise ValueError(f"task_ids names suites {extra} that are not in suites={suites}")
    return [(s, t) for s in suites
            for t in check_libero_tasks(s, range(LIBERO_SUITES[s]) if task_ids.get(s) is None else task_ids[s])]


def mean_max_steps(pairs: Sequence[Sequence], max_steps: Mapping[str, int], episodes_per_task: int,
                   episodes: int) -> float:
    """The mean step limit over the first ``episodes`` episodes (episode ``g`` plays ``pairs[g // episodes_per_task]``).

    Example:
        >>> mean_max_steps([("libero_goal", 0), ("libero_10", 4)], {"libero_goal": 300, "libero_10": 520}, 2, 4)
        410.0
    """
    limits = [max_steps[pairs[(g // episodes_per_task) % len(pairs)][0]] for g in range(int(episodes))]
    return sum(limits) / max(1, len(limits))


def suite_success(episode_success: Sequence[bool], pairs: Sequence[Sequence], episodes_per_task: int) -> dict:
    """Success rate per suite of one closed-loop condition: episode ``g`` played ``pairs[g // episodes_per_task]``.

    Example:
        >>> pairs = [("libero_goal", 0), ("libero_goal", 1), ("libero_10", 4)]
        >>> suite_success([True, False, True, True, False, False], pairs, 2)
        {'libero_goal': 0.75, 'libero_10': 0.0}
    """
    hits: dict[str, list[bool]] = {}
    for g, ok in enumerate(episode_success):
        suite = pairs[(g // episodes_per_task) % len(pairs)][0]
        hits.setdefault(suite, []).append(bool(ok))
    return {suite: sum(v) / len(v) for suite, v in hits.items()}


def suite_table(closed_loop: Mapping, pairs: Sequence[Sequence], episodes_per_task: int) -> str:
    """A markdown table of closed-loop success per suite, one row per ``(method, d, K)`` (``results.json`` layout).

    Example:
        >>> loop = {"sync": {"0": {"K1": {"episode_success": [True, False]}}}}
        >>> print(suite_table(loop, [("libero_goal", 0)], 2))
        | method | d | K | libero_goal | all |
        |---|---|---|---|---|
        | sync | 0 | 1 | 50.0% | 50.0% |
    """
    suites = list(dict.fromkeys(p[0] for p in pairs))
    lines = ["| method | d | K | " + " | ".join(suites) + " | all |", "|---" * (len(suites) + 4) + "|"]
    for method, per_d in closed_loop.items():
        for d, per_k in sorted(per_d.items(), key=lambda kv: int(kv[0])):
            for k, record in per_k.items():
                episodes = record["episode_success"]
                rates = suite_success(episodes, pairs, episodes_per_task)
                cells = [f"{100 * rates[s]:.1f}%" if s in rates else "-" for s in suites]
                overall = 100 * sum(map(bool, episodes)) / max(1, len(episodes))
                lines.append(f"| {method} | {d} | {str(k).lstrip('K')} | " + " | ".join(cells) + f" | {overall:.1f}% |")
    return "\n".join(lines)
