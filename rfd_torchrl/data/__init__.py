"""Data: demonstrations (memmap replay buffer), the training replay buffer (handoff tuples, base-policy batches,
teacher chunks), teacher banks, sampling weights, toy data.

Batches of every training stage come from :func:`make_training_buffer` (handoff tuples with
``delays=DelayDistribution...``, base-policy batches without); the entries they hold are
keyed by :mod:`rfd_torchrl.keys` (``keys.EPISODE``, ``keys.STEP``, the handoff keys).
:class:`~rfd_torchrl.delays.DelayDistribution` is re-exported here for that call.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from rfd_torchrl import keys
    >>> acts = torch.arange(8.0)[:, None]
    >>> demos = Demonstrations.from_episodes([TensorDict({"observation": acts + 10, "action": acts}, [8])])
    >>> td = make_training_buffer(demos, horizon=4, delays=DelayDistribution.uniform(2), batch_size=3).sample()
    >>> td[keys.DEMO_CHUNK].shape, td[keys.PREFIX].shape
    (torch.Size([3, 4, 1]), torch.Size([3, 2, 1]))
"""
from rfd_torchrl.delays import DelayDistribution  # the law handoff batches draw d from (make_training_buffer)
from rfd_torchrl.data.demos import Demonstrations, record_demonstrations
from rfd_torchrl.data.handoff import HandoffIndexSampler
from rfd_torchrl.data.weights import event_window_weights
from rfd_torchrl.data.replay import DemoWindowStorage, TeacherChunkTransform, TrainingReplayBuffer, make_training_buffer
from rfd_torchrl.data.teacher_bank import TeacherBank, teacher_fingerprint
from rfd_torchrl.data.toy import mode_of, two_mode_chunks

__all__ = [
    "Demonstrations",
    "record_demonstrations",
    "make_training_buffer",
    "DelayDistribution",
    "TrainingReplayBuffer",
    "HandoffIndexSampler",
    "DemoWindowStorage",
    "TeacherChunkTransform",
    "event_window_weights",
    "TeacherBank",
    "teacher_fingerprint",
    "two_mode_chunks",
    "mode_of",
]
