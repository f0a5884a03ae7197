"""rfd_torchrl: TorchRL components for real-time (asynchronous) execution of
action-chunking flow-matching policies, with Recursive Flow-Field Distillation and
Propose-Resolve (see ``docs/``; the paper: *Reactive Real-Time Flow Policies via Asynchronous
Distribution Alignment*, summarised in ``docs/method.md``).

Flow time runs from 1 (noise) to 0 (data), as in the paper and SmolVLA.
"""
__version__ = "0.1.0"
