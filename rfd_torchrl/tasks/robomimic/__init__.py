"""RoboMimic tasks in robosuite: env, control modes, scripted demonstrators, features, dataset IO, task factories.

robosuite and MuJoCo are imported only when an env is built; without them, building one raises an
``ImportError`` naming the install step (``make setup``, or the ``robomimic`` pip extra).
"""
from rfd_torchrl.tasks.robomimic.task import robomimic_dataset_task, robosuite_task

__all__ = ["robosuite_task", "robomimic_dataset_task"]
