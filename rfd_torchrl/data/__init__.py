"""Data: demonstrations (memmap replay buffer), handoff tuples and base-policy batches, teacher banks, toy data."""
from rfd_torchrl.data.demos import EPISODE, STEP, Demonstrations, record_demonstrations
from rfd_torchrl.data.handoff import BaseBatchSampler, HandoffIndexSampler, HandoffSampler, HandoffWindowTransform, make_handoff_buffer
from rfd_torchrl.data.weights import event_window_weights
from rfd_torchrl.data.replay import DemoWindowStorage, TeacherChunkTransform, TrainingReplayBuffer, make_training_buffer
from rfd_torchrl.data.teacher_bank import TeacherBank, teacher_fingerprint
from rfd_torchrl.data.toy import mode_of, two_mode_chunks

__all__ = [
    "EPISODE",
    "STEP",
    "Demonstrations",
    "record_demonstrations",
    "HandoffSampler",
    "event_window_weights",
    "HandoffIndexSampler",
    "HandoffWindowTransform",
    "make_handoff_buffer",
    "BaseBatchSampler",
    "make_training_buffer",
    "TrainingReplayBuffer",
    "DemoWindowStorage",
    "TeacherChunkTransform",
    "TeacherBank",
    "teacher_fingerprint",
    "two_mode_chunks",
    "mode_of",
]
