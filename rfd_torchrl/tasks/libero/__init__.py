"""LIBERO with SmolVLA: env under the delay transform, recorded LeRobot datasets, task factory.

LIBERO and LeRobot are imported only when an env or a policy is built.
"""
from rfd_torchrl.tasks.libero.task import check_chunking, libero_task, suite_table

__all__ = ["libero_task", "check_chunking", "suite_table"]
