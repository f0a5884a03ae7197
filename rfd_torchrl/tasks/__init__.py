"""Benchmark tiers, one package each: env, demonstrators, policy features, diagnostics, task factory.

* :mod:`rfd_torchrl.tasks.embedded`: the embedded benchmark env (a 2-D point robot with
  handoff-time events and a non-Markovian demonstrator);
* :mod:`rfd_torchrl.tasks.robomimic`: RoboMimic tasks (Lift, NutAssemblySquare) in robosuite;
* :mod:`rfd_torchrl.tasks.libero`: LIBERO suites with SmolVLA as the VLA.

Every tier's scripted expert subclasses :class:`ScriptedDemonstrator`, whose public hooks
the one :class:`LateReactionRecorder` uses. Every tier's factory returns a :class:`Task`, which the stages of
:mod:`rfd_torchrl.pipeline.stages` take; robosuite and LIBERO import their simulators
only when an env is built.
"""
from rfd_torchrl.tasks.base import Task
from rfd_torchrl.tasks.demonstrator import LateReactionRecorder, ScriptedDemonstrator

__all__ = ["Task", "ScriptedDemonstrator", "LateReactionRecorder"]
