"""Library and simulator versions, stamped into every results file (the brief's standard).

Results on LIBERO and robosuite change with the MuJoCo version, LeRobot's defaults change
between releases, and timings depend on the device: every results file records them.
"""
from __future__ import annotations

import importlib.metadata
import platform

import torch

__all__ = ["library_versions", "PACKAGES"]

#: Distributions whose versions are recorded (``None`` when not installed).
PACKAGES = ("torch", "torchrl", "tensordict", "numpy", "lerobot", "transformers", "mujoco", "robosuite",
            "rpent-libero", "bddl", "rfd_torchrl")


def library_versions(device: str | torch.device | None = None) -> dict[str, str | None]:
    """``{package: version}`` for :data:`PACKAGES`, plus Python, the platform and the device.

    Example:
        >>> v = library_versions()
        >>> v["torch"] == torch.__version__.split("+")[0] or v["torch"] == torch.__version__
        True
        >>> sorted(k for k in v if k in ("python", "device"))
        ['device', 'python']
    """
    out: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    out["python"] = platform.python_version()
    out["platform"] = platform.platform()
    dev = torch.device(device) if device is not None else torch.device("cpu")
    if dev.type == "cuda" and torch.cuda.is_available():
        out["device"] = torch.cuda.get_device_name(dev)
    else:
        out["device"] = f"cpu ({torch.get_num_threads()} threads)"
    return out
