"""Data: demonstrations (memmap replay buffer), the training replay buffer (handoff tuples, base-policy batches,
teacher chunks), teacher banks, sampling weights, toy data.

Batches of every training stage come from :func:`make_training_buffer`; the entries they
hold are keyed by :mod:`rfd_torchrl.keys` (``keys.EPISODE``, ``keys.STEP``, the handoff keys).
"""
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
