"""TorchRL checkpoints made durable: staged files flushed to disk before they are published.

Used by :func:`rfd_torchrl.training.trainer.make_trainer`; split from it because it is about
files, not training.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

from torchrl.checkpoint import Checkpoint, StateDictCheckpointAdapter

__all__ = ["CHECKPOINT_PREFIX", "DurableCheckpoint", "fsync_tree", "remove_stale_staging"]

#: Filename prefix of the rotated checkpoints (``checkpoint-000000000500``).
CHECKPOINT_PREFIX = "checkpoint"


def _fsync(path: Path, *, tolerant: bool = False) -> None:
    """``fsync`` one file or directory; ``tolerant``: ignore platforms without directory descriptors."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        if tolerant:
            return
        raise
    try:
        os.fsync(fd)
    except OSError:
        if not tolerant:
            raise
    finally:
        os.close(fd)


def fsync_tree(root: Path) -> None:
    """``fsync`` every file below ``root``, then every directory (deepest first), then ``root``.

    Example:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> _ = (root / "a.txt").write_text("x")
        >>> fsync_tree(root)
    """
    dirs = [Path(root)]
    for dirpath, dirnames, filenames in os.walk(root):
        for name in filenames:
            _fsync(Path(dirpath) / name)
        dirs += [Path(dirpath) / d for d in dirnames]
    for d in reversed(dirs):
        _fsync(d, tolerant=True)


class DurableCheckpoint(Checkpoint):
    """TorchRL's :class:`~torchrl.checkpoint.Checkpoint`, whose staged checkpoint is flushed to disk before it is published.

    ``Checkpoint.save`` writes every component into a hidden staging directory and
    publishes it with ``os.replace`` (atomic against a killed process); as
    :mod:`rfd_torchrl.utils.io` does for single files, the staged files and directories
    are also ``fsync``-ed first and the parent directory after, so that a machine crash
    cannot leave a published checkpoint with unwritten contents. State-dict components
    are stored as one consolidated TensorDict file each (TorchRL's ``payload_format=
    "consolidated"``) rather than one file per tensor, which keeps those syncs cheap
    (a save of the main job's backbone: 0.2-0.28 s instead of about 1.3 s).

    Example:
        >>> import tempfile, torch
        >>> from torchrl.checkpoint import CheckpointRotation
        >>> ckpt = DurableCheckpoint().register("net", torch.nn.Linear(2, 2))
        >>> rot = CheckpointRotation(tempfile.mkdtemp(), keep_last=1, prefix=CHECKPOINT_PREFIX)
        >>> rot.save(ckpt, step=3).name
        'checkpoint-000000000003'
    """

    _consolidated = StateDictCheckpointAdapter(payload_format="consolidated")

    def _resolve_adapter(self, component):
        value = component.value
        if (component.adapter is None and not any(isinstance(value, t) for t, _ in self._adapter_registry)
                and callable(getattr(value, "state_dict", None))
                and callable(getattr(value, "load_state_dict", None))
                and not (callable(getattr(value, "dump", None)) and callable(getattr(value, "load", None)))):
            return self._consolidated
        return super()._resolve_adapter(component)

    @staticmethod
    def _publish_path(source: Path, destination: Path) -> None:
        if source.is_dir():
            fsync_tree(source)
        else:  # an archive
            _fsync(source)
        Checkpoint._publish_path(source, destination)
        _fsync(destination.parent, tolerant=True)


def remove_stale_staging(directory: Path) -> None:
    """Removes the hidden staging / tombstone entries a killed ``Checkpoint.save`` or prune left behind.

    Example:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp())
        >>> (d / ".checkpoint-000000000004.stage-1").mkdir()
        >>> remove_stale_staging(d); list(d.iterdir())
        []
    """
    directory = Path(directory)
    if not directory.is_dir():
        return
    for path in directory.glob(f".{CHECKPOINT_PREFIX}-*"):
        if ".stage-" in path.name or ".delete-" in path.name or ".archive-" in path.name:
            shutil.rmtree(path, ignore_errors=True) if path.is_dir() else path.unlink(missing_ok=True)
