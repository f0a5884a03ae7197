"""Data: demonstrations (memmap replay buffer), handoff tuples and base-policy batches, teacher banks, toy data."""
from .demos import EPISODE, STEP, Demonstrations, record_demonstrations
from .handoff import BaseBatchSampler, HandoffIndexSampler, HandoffSampler, HandoffWindowTransform, make_handoff_buffer
from .weights import event_window_weights
from .replay import DemoWindowStorage, TeacherChunkTransform, TrainingReplayBuffer, make_training_buffer
from .teacher_bank import TeacherBank, teacher_fingerprint
from .toy import mode_of, two_mode_chunks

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
