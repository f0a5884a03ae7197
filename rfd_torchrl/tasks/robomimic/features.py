"""Policy-side feature maps of robosuite's low-dimensional observations (``docs/robomimic.md``).

A feature map is a parameter-free function of the observation that the policy's encoder
reads instead of the raw vector (:class:`~rfd_torchrl.models.MixerFlowPolicy`'s
``obs_features``), like the embedded env's
:class:`~rfd_torchrl.tasks.embedded.env.RelativeFeatures`. It adds what the raw vector holds
only through a rotation: where the part to grasp is relative to the gripper, and the
angle between them. Every policy of a task (the VLA, its students, the resolver's
features) reads the same map, so none sees more than the observation.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from rfd_torchrl.tasks.robomimic.env import TASKS

__all__ = ["SquareFeatures", "FEATURES", "make_features", "SQUARE_GRASP_OFFSET", "SQUARE_PEG_XY"]

# The policy's input depends on the task's geometry, not on the scripted expert's module. The values are
# robosuite's NutAssemblySquare geometry, the same numbers the scripted expert uses
# (SquareDemonstrator.grasp_offset and .peg in tasks/robomimic/demonstrators.py; tests/test_robosuite_square.py
# checks that they agree):
#: Metres along the square nut's x axis to a point on the handle's outer half (the ring's edge is at 0.044,
#: the handle's end at 0.079): where a gripper grasps the nut.
SQUARE_GRASP_OFFSET = 0.062
#: The square peg's (robosuite's ``peg1``) fixed horizontal position in the world.
SQUARE_PEG_XY = (0.23, 0.10)


def _x_axis(quat_xyzw: Tensor) -> Tensor:
    """The frame's x axis in the world ``[*B, 3]`` from robosuite's ``x, y, z, w`` quaternions ``[*B, 4]``."""
    q = quat_xyzw / quat_xyzw.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    x, y, z, w = q.unbind(-1)
    return torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], -1)


class SquareFeatures(nn.Module):
    """NutAssemblySquare: the raw observation, then the handle and the peg as the gripper sees them.

    ``[*B, 23] -> [*B, 33]``: the observation (RoboMimic's low-dim keys: object state, eef
    position, eef quaternion, finger joints), then the handle's grasp point minus the eef
    position (3; the point ``grasp_offset`` along the nut's x axis, on the handle), the cosine and
    sine of twice the nut's yaw relative to the gripper's (2; the fingers are symmetric
    under a half turn), the cosine and sine of the nut's yaw (2), the nut's horizontal
    offset from the peg (2) and the finger opening (1).

    Args:
        grasp_offset: metres along the nut's x axis to the grasp point (default
            :data:`SQUARE_GRASP_OFFSET`).
        peg_xy: the square peg's position (fixed in robosuite's NutAssemblySquare; default
            :data:`SQUARE_PEG_XY`).

    Example:
        >>> obs = torch.zeros(1, 23)
        >>> obs[0, 7:10] = torch.tensor([0.1, 0.1, 0.9]); obs[0, 13] = 1.0  # nut at (0.1, 0.1), yaw 0
        >>> obs[0, 20] = 1.0; obs[0, 14:17] = torch.tensor([0.1, 0.1, 1.0])  # eef above it, yaw 0
        >>> f = SquareFeatures()(obs)
        >>> f.shape, [round(v, 3) for v in f[0, 23:28].tolist()]
        (torch.Size([1, 33]), [0.062, 0.0, -0.1, 1.0, 0.0])
    """

    obs_dim = 23
    out_dim = 33

    def __init__(self, grasp_offset: float = SQUARE_GRASP_OFFSET, peg_xy: tuple[float, float] = SQUARE_PEG_XY):
        super().__init__()
        self.grasp_offset = float(grasp_offset)
        self.register_buffer("peg_xy", torch.tensor(peg_xy, dtype=torch.float32), persistent=False)

    def forward(self, obs: Tensor) -> Tensor:
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"SquareFeatures expects NutAssemblySquare's {self.obs_dim} low-dim features, "
                             f"got {obs.shape[-1]}")
        # robosuite's object state: nut-to-eef position and quaternion, nut position and quaternion
        nut, nut_axis = obs[..., 7:10], _x_axis(obs[..., 10:14])
        eef, eef_axis = obs[..., 14:17], _x_axis(obs[..., 17:21])
        grasp = nut + self.grasp_offset * nut_axis - eef
        nut_yaw = torch.atan2(nut_axis[..., 1], nut_axis[..., 0])
        rel = 2 * (nut_yaw - torch.atan2(eef_axis[..., 1], eef_axis[..., 0]))
        width = (obs[..., 21] - obs[..., 22]).abs()
        angles = torch.stack([rel.cos(), rel.sin(), nut_yaw.cos(), nut_yaw.sin()], -1)
        return torch.cat([obs, grasp, angles, nut[..., :2] - self.peg_xy.to(obs.dtype), width[..., None]], -1)


#: Feature maps by name, per task (``raw``: the observation as it is).
FEATURES = {"square": ("NutAssemblySquare", SquareFeatures)}


def make_features(name: str, task: str) -> nn.Module | None:
    """The feature map ``name`` for ``task`` (``None`` for ``"raw"``).

    Example:
        >>> make_features("raw", "Lift") is None, type(make_features("square", "NutAssemblySquare")).__name__
        (True, 'SquareFeatures')
    """
    if name == "raw":
        return None
    if name not in FEATURES:
        raise ValueError(f"unknown robosuite observation features {name!r}; expected 'raw' or one of {sorted(FEATURES)}")
    for_task, cls = FEATURES[name]
    if task != for_task:
        raise ValueError(f"features {name!r} are for {for_task}, not {task!r} (of {sorted(TASKS)})")
    return cls()
