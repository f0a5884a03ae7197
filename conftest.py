"""Root pytest configuration (tests and doctests): nothing reaches the Hugging Face hub.

The SmolVLA tests build their models offline (:mod:`rfd_torchrl.models.smolvla_tiny`).
"""
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
