"""The embedded benchmark tier: env, scripted demonstrator, policy features, diagnostics, task factory."""
from rfd_torchrl.tasks.embedded.demonstrator import DemonstratorConfig, LateReactionRecorder, ScriptedDemonstrator
from rfd_torchrl.tasks.embedded.env import OBS_DIM, EmbeddedEnv, EmbeddedEnvConfig, RelativeFeatures
from rfd_torchrl.tasks.embedded.task import embedded_task

__all__ = [
    "EmbeddedEnv",
    "EmbeddedEnvConfig",
    "OBS_DIM",
    "RelativeFeatures",
    "ScriptedDemonstrator",
    "DemonstratorConfig",
    "LateReactionRecorder",
    "embedded_task",
]
