"""Absolute end-effector pose actions for robosuite's operational-space controller (``control="absolute"``).

robosuite's default arm controller (OSC_POSE) reads *deltas*: each step's command moves
the goal by ``delta * (0.05 m, 0.5 rad)`` from where the gripper is. A chunk of deltas
executed open loop integrates its errors: the gripper ends wherever the summed commands
take it. With absolute targets the controller's own feedback holds the arm on the
commanded pose, so an error in one action does not carry into the next; Diffusion Policy
(Chi et al., 2023, Sec. 4.4) found position control the better action space for
action-chunking generative policies on the RoboMimic tasks.

In ``"absolute"`` control an arm's 10 action entries are:

* the goal position in the robot's base frame (metres);
* the goal orientation in the base frame as the first two columns of its rotation matrix
  (the continuous 6D representation of Zhou et al., 2019, as Diffusion Policy uses): a
  rotation vector would wrap at a half turn, and the gripper pointing down *is* a half
  turn, so the scripted demonstrators' yaws would cross the wrap (they span the circle);
* the gripper command, unchanged.

:func:`delta_to_absolute` converts a delta command into the absolute action that makes the
controller set *the same goal*, so a scripted demonstrator written in deltas drives an
absolute-control env along the same trajectory (tested to float precision).
"""
from __future__ import annotations

import copy

import numpy as np

__all__ = ["CONTROLS", "DELTA_OUTPUT", "ARM_ACTION_DIM", "check_control", "controller_config", "action_bounds", "rotation_6d",
           "rotation_from_6d", "absolute_to_robosuite", "delta_to_absolute"]

#: The action spaces of :class:`~rfd_torchrl.tasks.robomimic.env.RobosuiteEnv`.
CONTROLS = ("delta", "absolute")
#: What one unit of a delta command moves the goal by (robosuite's default OSC_POSE ``output_max``).
DELTA_OUTPUT = np.array([0.05, 0.05, 0.05, 0.5, 0.5, 0.5])
#: Action entries per arm: robosuite's 6 pose entries and the gripper (delta), or position, 6D rotation and gripper.
ARM_ACTION_DIM = {"delta": 7, "absolute": 10}


def rotation_6d(matrix: np.ndarray) -> np.ndarray:
    """The first two columns of a rotation matrix ``[..., 3, 3]``, as ``[..., 6]`` (column 0, then column 1).

    Example:
        >>> rotation_6d(np.eye(3)).tolist()
        [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    """
    matrix = np.asarray(matrix, dtype=np.float64)
    return np.concatenate([matrix[..., :, 0], matrix[..., :, 1]], -1)


def rotation_from_6d(six: np.ndarray) -> np.ndarray:
    """The rotation matrix ``[..., 3, 3]`` of a 6D vector: Gram-Schmidt on its two columns.

    The columns must be nonzero and not parallel (a zero action, for example, names no
    orientation): otherwise a ``ValueError`` quotes the first such vector.

    Example:
        >>> bool(np.allclose(rotation_from_6d(np.array([2.0, 0, 0, 0.5, 3.0, 0])), np.eye(3)))
        True
    """
    six = np.asarray(six, dtype=np.float64)
    a, b = six[..., :3], six[..., 3:6]
    na = np.linalg.norm(a, axis=-1, keepdims=True)
    x = a / np.maximum(na, 1e-12)
    b = b - (x * b).sum(-1, keepdims=True) * x
    nb = np.linalg.norm(b, axis=-1, keepdims=True)
    bad = (na[..., 0] < 1e-6) | (nb[..., 0] < 1e-6)
    if bad.any():
        raise ValueError("a 6D rotation needs two nonzero, non-parallel columns (the gripper's x and y axes), got "
                         f"{six[..., :6][bad][0].tolist()}")
    y = b / nb
    return np.stack([x, y, np.cross(x, y)], -1)


def check_control(control: str) -> str:
    """``control`` if it is one of :data:`CONTROLS`; otherwise a ``ValueError`` quoting it.

    Example:
        >>> check_control("absolute")
        'absolute'
    """
    if control not in CONTROLS:
        raise ValueError(f"control must be one of {CONTROLS}, got {control!r}")
    return control


def controller_config(robot: str, control: str) -> dict | None:
    """robosuite's default composite controller config of ``robot`` for ``control`` (``None``: robosuite's default).

    For ``"absolute"``: every OSC_POSE part reads absolute poses (``input_type``), and its
    input range is ``[-pi, pi]`` (positions in metres, rotation vectors in radians), which
    also bounds the env's action spec.

    Example:
        >>> controller_config("Panda", "delta") is None
        True
        >>> controller_config("Panda", "absolute")["body_parts"]["right"]["input_type"]
        'absolute'
    """
    if check_control(control) == "delta":
        return None
    from robosuite.controllers import load_composite_controller_config

    config = copy.deepcopy(load_composite_controller_config(controller=None, robot=robot))
    arms = [part for part in config["body_parts"].values() if part.get("type") == "OSC_POSE"]
    if not arms:
        raise ValueError(f"robot {robot!r} has no OSC_POSE arm controller to make absolute: {config['body_parts']}")
    for part in arms:
        if not np.allclose(np.broadcast_to(part["output_max"], 6), DELTA_OUTPUT):
            raise ValueError(f"robot {robot!r}'s OSC_POSE output_max {part['output_max']} is not {DELTA_OUTPUT.tolist()}")
        part.update(input_type="absolute", input_min=-np.pi, input_max=np.pi)
    return config


def action_bounds(num_arms: int, control: str) -> tuple[np.ndarray, np.ndarray]:
    """The env's action bounds ``(low, high)`` under ``"absolute"`` control, for ``num_arms`` arms.

    Positions within ``pi`` metres of the base (robosuite's absolute input range here), the
    6D rotation within ``[-1, 1]`` (unit columns), the gripper within ``[-1, 1]``.

    Example:
        >>> low, high = action_bounds(1, "absolute"); high.tolist()[:4], low.shape
        ([3.14159..., 3.14159..., 3.14159..., 1.0], (10,))
    """
    if control != "absolute":
        raise ValueError(f"action_bounds is for control='absolute' (delta bounds are robosuite's), got {control!r}")
    high = np.concatenate([np.full(3, np.pi), np.ones(7)])
    return np.tile(-high, num_arms), np.tile(high, num_arms)


def absolute_to_robosuite(action: np.ndarray) -> np.ndarray:
    """This library's absolute action (per arm: position, 6D rotation, gripper) as robosuite's (position, rotation vector, gripper).

    Example:
        >>> a = np.array([0.5, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0, -1.0, 0.0, -1.0])   # pointing down: a half turn about x
        >>> np.round(absolute_to_robosuite(a), 4).tolist()
        [0.5, 0.0, 0.1, 3.1416, 0.0, 0.0, -1.0]
    """
    from scipy.spatial.transform import Rotation

    action = np.asarray(action, dtype=np.float64)
    dim = ARM_ACTION_DIM["absolute"]
    if action.ndim != 1 or action.shape[0] % dim:
        raise ValueError(f"an absolute action has {dim} entries per arm, got shape {action.shape}")
    arms = action.reshape(-1, dim)
    rotvec = Rotation.from_matrix(rotation_from_6d(arms[:, 3:9])).as_rotvec()
    return np.concatenate([arms[:, :3], rotvec, arms[:, 9:]], -1).reshape(-1)


def delta_to_absolute(sim, delta: np.ndarray) -> np.ndarray:
    """The absolute action under which ``sim``'s controllers set the goal that the delta command ``delta`` sets now.

    For each robot of the robosuite env ``sim`` (7 delta entries each, 10 absolute ones),
    the goal of robosuite's delta OSC_POSE in its ``"achieved"`` mode: the gripper's current
    pose in the base frame, moved by ``clip(delta, -1, 1) * DELTA_OUTPUT`` (the orientation
    by the rotation ``exp(delta_rot)`` applied on the left). Call it at the state the
    command will be executed from.

    Example:
        >>> from rfd_torchrl.tasks.robomimic.env import make_robosuite
        >>> sim = make_robosuite("Lift"); _ = sim.reset()
        >>> a = delta_to_absolute(sim, np.zeros(7))   # hold still: the current pose
        >>> a.shape, bool(np.cross(a[3:6], a[6:9])[2] < -0.9)   # its z axis points down
        ((10,), True)
    """
    import robosuite.utils.transform_utils as T

    delta = np.asarray(delta, dtype=np.float64)
    dim = ARM_ACTION_DIM["delta"]
    if delta.shape != (dim * len(sim.robots),):
        raise ValueError(f"a delta command of {len(sim.robots)} arm(s) has {dim * len(sim.robots)} entries, "
                         f"got shape {delta.shape}")
    out = []
    for r, robot in enumerate(sim.robots):
        d = delta[dim * r:dim * (r + 1)]
        controller = robot.part_controllers[robot.arms[0]]  # the RoboMimic robots are single-arm Pandas
        controller.update(force=True)
        step = np.clip(d[:6], -1.0, 1.0) * DELTA_OUTPUT
        position = controller.world_to_origin_frame(controller.ref_pos) + step[:3]
        goal = T.quat2mat(T.axisangle2quat(step[3:6])) @ controller.goal_origin_to_eef_pose()[:3, :3]
        out.append(np.concatenate([position, rotation_6d(goal), d[6:]]))
    return np.concatenate(out)
