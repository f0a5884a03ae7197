"""Root pytest configuration (tests and doctests): nothing reaches the Hugging Face hub; one thread per xdist worker.

The SmolVLA tests build their models offline (:mod:`rfd_torchrl.models.smolvla_tiny`).
``make test`` runs the suite in ``pytest-xdist`` workers (``-n auto --dist loadfile``: a
file's tests, and its module fixtures, stay in one worker). Each worker computes with one
torch / OpenMP thread, and so do the processes it starts unless they set their own: two
workers with two OpenMP threads each on two cores spin against each other (a 10 s
training test took 236 s).
"""
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")

if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)
