"""The embedded benchmark tier: env, scripted demonstrator, policy features, diagnostics, task factory.

Its late reactions are recorded by the tiers' one :class:`~rfd_torchrl.tasks.demonstrator.LateReactionRecorder`.
"""
from rfd_torchrl.tasks.embedded.demonstrator import DemonstratorConfig, EmbeddedDemonstrator
from rfd_torchrl.tasks.embedded.env import OBS_DIM, EmbeddedEnv, EmbeddedEnvConfig, RelativeFeatures
from rfd_torchrl.tasks.embedded.task import embedded_task

__all__ = [
    "EmbeddedEnv",
    "EmbeddedEnvConfig",
    "OBS_DIM",
    "RelativeFeatures",
    "EmbeddedDemonstrator",
    "DemonstratorConfig",
    "embedded_task",
]
