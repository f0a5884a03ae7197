"""Absolute goal-pose actions (``control="absolute"``): robosuite's controller takes them as its goal, the
scripted demonstrators move exactly as under delta control, and the env passes TorchRL's checks."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from rfd_torchrl.envs.delay import DelayTransform
from rfd_torchrl.tasks.robomimic.env import RobosuiteEnv
from rfd_torchrl.tasks.robomimic.control import absolute_to_robosuite, delta_to_absolute, rotation_6d, rotation_from_6d
from rfd_torchrl.tasks.robomimic.demonstrators import DEMONSTRATORS


def test_check_env_specs_alone_and_under_delay():
    env = RobosuiteEnv("NutAssemblySquare", 2, horizon=20, seed=0, control="absolute")
    check_env_specs(env, seed=0)
    check_env_specs(TransformedEnv(RobosuiteEnv("NutAssemblySquare", 2, horizon=20, seed=0, control="absolute"),
                                   DelayTransform(3, s=5, H=10)), seed=0)
    assert env.action_spec.shape == (2, 10)  # position, 6D rotation, gripper
    assert torch.allclose(env.action_spec.space.high[0, :3], torch.full((3,), np.pi))  # metres


def test_absolute_action_is_the_controllers_goal_and_the_arm_reaches_it():
    env = RobosuiteEnv("Lift", 1, horizon=60, seed=2, control="absolute")
    td = env.reset()
    sim = env.sims[0]
    controller = sim.robots[0].part_controllers["right"]
    here = delta_to_absolute(sim, np.zeros(7))
    np.testing.assert_allclose(rotation_from_6d(here[3:9]), controller.goal_origin_to_eef_pose()[:3, :3], atol=1e-9)
    target = here.copy()
    target[:3] += [0.04, -0.03, 0.05]  # 7 cm away
    turned = Rotation.from_euler("z", 0.3).as_matrix() @ rotation_from_6d(here[3:9])  # and yawed by 0.3 rad
    target[3:9] = rotation_6d(turned)
    for _ in range(40):
        td["action"] = torch.as_tensor(target, dtype=torch.float32)[None]
        td = env.step(td)["next"]
    np.testing.assert_allclose(controller.goal_pos, target[:3], atol=1e-6)  # robosuite's own goal
    np.testing.assert_allclose(controller.goal_ori, turned, atol=1e-5)
    reached = delta_to_absolute(sim, np.zeros(7))  # where the gripper is now, in the same coordinates
    assert np.abs(reached[:3] - target[:3]).max() < 0.003  # the controller's feedback holds it on the goal
    assert np.abs(rotation_from_6d(reached[3:9]) - turned).max() < 0.01


def test_rotation_6d_round_trips_and_is_continuous_through_the_half_turn():
    rotations = Rotation.random(50, random_state=0).as_matrix()
    np.testing.assert_allclose(rotation_from_6d(rotation_6d(rotations)), rotations, atol=1e-12)
    # a downward gripper turning through yaw = pi: the rotation vector jumps, the 6D form does not
    yaws = np.linspace(np.pi - 0.05, np.pi + 0.05, 11)
    down = np.diag([1.0, -1.0, -1.0])
    poses = Rotation.from_euler("z", yaws[:, None]).as_matrix() @ down
    assert np.abs(np.diff(rotation_6d(poses), axis=0)).max() < 0.01
    assert np.abs(np.diff(Rotation.from_matrix(poses).as_rotvec(), axis=0)).max() > 1.0
    robosuite = absolute_to_robosuite(np.concatenate([[0.5, 0.0, 0.1], rotation_6d(poses[3]), [1.0]]))
    np.testing.assert_allclose(Rotation.from_rotvec(robosuite[3:6]).as_matrix(), poses[3], atol=1e-12)


def test_demonstrator_moves_the_same_under_both_controls_and_its_plan_is_exact():
    cls, event = DEMONSTRATORS["NutAssemblySquare"]
    runs = {}
    for control in ("delta", "absolute"):
        env = RobosuiteEnv("NutAssemblySquare", 2, horizon=250, seed=3, miss_fails=True, control=control,
                           events=lambda: dataclasses.replace(event(), prob=1.0))
        demo = cls(env, seed=0)
        td = env.reset()
        obs, actions, success, fired = [td["observation"]], [], torch.zeros(2, dtype=torch.bool), 0
        for t in range(130):
            if t == 10:  # before the event (plans do not simulate events)
                plan = demo.plan(6)
            td = demo(td)
            actions.append(td["action"].clone())
            td = env.step(td)["next"]
            obs.append(td["observation"])
            success |= td["success"].reshape(-1)
            fired += int(td["info", "event"].sum())
        torch.testing.assert_close(torch.stack(actions[10:16], 1), plan)  # plans simulate the same actions
        runs[control] = torch.stack(obs), success, fired
    (obs_d, ok_d, fired_d), (obs_a, ok_a, fired_a) = runs["delta"], runs["absolute"]
    assert fired_d == fired_a == 2 and ok_d.all() and torch.equal(ok_d, ok_a)  # both grasped after the event
    assert (obs_d - obs_a).abs().max() < 1e-3  # the same trajectory (float32 actions: 1e-4 measured)
    moved = (obs_d[1:] - obs_d[:-1]).abs().amax(-1)
    assert moved.max() > 0.01  # and it did move


def test_bad_control_and_bad_shapes_are_named():
    with pytest.raises(ValueError, match="'abs'"):
        RobosuiteEnv("Lift", 1, control="abs")
    sim = RobosuiteEnv("Lift", 1).sims[0]
    with pytest.raises(ValueError, match=r"\(6,\)"):
        delta_to_absolute(sim, np.zeros(6))
    with pytest.raises(ValueError, match="non-parallel.*0.0, 0.0, 0.0"):
        absolute_to_robosuite(np.zeros(10))  # a zero action names no orientation
    with pytest.raises(ValueError, match=r"\[1.0, 0.0, 0.0, 2.0, 0.0, 0.0\]"):
        rotation_from_6d(np.array([[1.0, 0, 0, 0, 1, 0], [1, 0, 0, 2, 0, 0]]))  # parallel columns, the second row
