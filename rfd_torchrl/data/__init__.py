"""Data: demonstrations (memmap replay buffer), handoff tuples, teacher banks, toy data."""
from .demos import EPISODE, STEP, Demonstrations, record_demonstrations
from .handoff import HandoffSampler
from .teacher_bank import TeacherBank, teacher_fingerprint
from .toy import mode_of, two_mode_chunks

__all__ = [
    "EPISODE",
    "STEP",
    "Demonstrations",
    "record_demonstrations",
    "HandoffSampler",
    "TeacherBank",
    "teacher_fingerprint",
    "two_mode_chunks",
    "mode_of",
]
