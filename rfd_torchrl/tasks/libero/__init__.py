"""LIBERO with SmolVLA: env under the delay transform, recorded LeRobot datasets, task factory.

LIBERO and LeRobot are imported only when an env or a policy is built; without them, building one
raises an ``ImportError`` naming the install step (``make setup``, or the ``libero`` pip extra).
"""
from rfd_torchrl.tasks.libero.task import check_chunking, libero_task, suite_table

__all__ = ["libero_task", "check_chunking", "suite_table"]
