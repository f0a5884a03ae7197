"""rfd_torchrl: TorchRL components for real-time (asynchronous) execution of
action-chunking flow-matching policies, with Recursive Flow-Field Distillation and
Propose-Resolve (see ``docs/`` and the paper in ``../shared/seed/paper.tex``).

Flow time runs from 1 (noise) to 0 (data), as in the paper and SmolVLA.
"""
__version__ = "0.1.0"
