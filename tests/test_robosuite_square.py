"""The robosuite Square demonstrator (NutAssemblySquare): it puts the nut on the peg, its route latent bends the
approach, its plans are exact, and the handoff-time event fails stale plans while a reacting demonstrator recovers."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from rfd_torchrl.tasks.robomimic.env import RobosuiteEnv
from rfd_torchrl.tasks.robomimic.demonstrators import DEMONSTRATORS, DisplaceObject, SquareDemonstrator
from envs import lateral_offset

HANDLE = "SquareNut_handle_site"


def _forced_event():
    """The registered Square event, armed in every episode."""
    event = DEMONSTRATORS["NutAssemblySquare"][1]()
    assert isinstance(event, DisplaceObject) and event.body == "SquareNut_main"
    event.prob = 1.0
    return event


def _on_peg(env, i):
    """robosuite's ``on_peg`` rule, read from the simulator: the nut's centre within 3 cm of the square peg (in x
    and y) and below the table top + 5 cm."""
    sim = env.sims[i]
    nut = sim.sim.data.body_xpos[sim.obj_body_id["SquareNut"]]
    peg = sim.sim.data.body_xpos[sim.peg1_body_id]
    return bool(np.all(np.abs(nut[:2] - peg[:2]) < 0.03) and nut[2] < sim.table_offset[2] + 0.05)


def test_square_demonstrator_succeeds_and_its_latent_bends_the_route():
    n = 4
    env = RobosuiteEnv("NutAssemblySquare", n, seed=0, horizon=200)
    demo = SquareDemonstrator(env)
    first = demo(env.reset())
    sides = [demo.mem[i]["side"] for i in range(n)]  # drawn from each episode's seed
    handles = np.stack([env.sims[i].sim.data.site_xpos[env.sims[i].sim.model.site_name2id(HANDLE)][:2]
                        for i in range(n)])
    td = env.rollout(200, demo, tensordict=first.exclude("action"), auto_reset=False, break_when_any_done=False,
                     break_when_all_done=True)
    success = td["next", "success"].any(1).squeeze(-1)
    assert bool(success.all()), success.tolist()
    # terminated at success, with the nut down the peg
    assert all(_on_peg(env, i) for i in range(n))
    assert set(sides) == {-1.0, 1.0}
    # well under the 400-step RoboMimic horizon (the demonstrator is fast: far moves at full speed)
    steps = td["next", "success"].squeeze(-1).float().argmax(1) + 1
    assert int(steps.max()) < 200, steps.tolist()
    # the route bends to the episode's side: the eef's mean offset across the line from its step-4 position to
    # the handle, over steps 8-14 (the first steps are the arm's settling transient)
    eef = td["observation"][:, 8:15, 14:16]
    start = td["observation"][:, 4, 14:16]
    lateral = lateral_offset(eef, start, torch.as_tensor(handles, dtype=torch.float32))
    signed = lateral * torch.tensor(sides)
    assert bool((signed > 0).all()) and float(signed.mean()) > 0.01, (sides, lateral.tolist())


def test_square_markovian_control_has_no_latent():
    env = RobosuiteEnv("NutAssemblySquare", 3, seed=0)
    demo = SquareDemonstrator(env, non_markovian=False)
    demo(env.reset())
    assert [demo.mem[i]["side"] for i in range(3)] == [0.0, 0.0, 0.0]


def test_square_plan_is_what_the_demonstrator_then_does_and_leaves_the_sim_alone():
    env = RobosuiteEnv("NutAssemblySquare", 2, seed=3)
    demo = SquareDemonstrator(env)
    td = env.reset()
    for _ in range(4):
        td = env.step(demo(td))["next"]
    for horizon in (6, 30):  # the second plan spans the descent to the handle and the close
        obs = td["observation"].clone()
        plan = demo.plan(horizon)
        torch.testing.assert_close(env._obs, obs)
        done = []
        for _ in range(horizon):
            td = demo(td)
            done.append(td["action"].clone())
            td = env.step(td)["next"]
        torch.testing.assert_close(torch.stack(done, 1), plan)
    assert bool((plan[:, :, 6] > 0).any()), "the 30-step plan should include closing the gripper"
    prefix = torch.zeros(2, 2, 7)
    assert torch.equal(demo.plan(5, prefix)[:, :2], prefix)


def test_square_event_fails_a_stale_plan_and_the_reacting_demonstrator_recovers():
    n, horizon, ahead = 2, 260, 30
    env = RobosuiteEnv("NutAssemblySquare", n, seed=1, horizon=horizon, miss_fails=True, events=_forced_event)
    demo = SquareDemonstrator(env)
    td = env.reset()
    fired_at, failed = [None] * n, torch.zeros(n, dtype=torch.bool)
    for t in range(horizon):
        td = env.step(demo(td))["next"]
        failed |= td["info", "failure"].squeeze(-1)
        for i in range(n):
            if bool(td["info", "event"][i]) and fired_at[i] is None:
                fired_at[i] = t
        if bool(td["done"].all()):
            break
    assert all(f is not None for f in fired_at), fired_at
    # reacting at once, the demonstrator re-approaches the displaced nut and still puts it on the peg
    assert bool(env._done.all()) and not bool(failed.any()) and all(_on_peg(env, i) for i in range(n))

    # the same episodes again (same env seed): each env executes the 30-step plan made 2 steps before its event
    env = RobosuiteEnv("NutAssemblySquare", n, seed=1, horizon=horizon, miss_fails=True, events=_forced_event)
    demo = SquareDemonstrator(env)
    td = env.reset()
    plans, fired, missed = {}, torch.zeros(n, dtype=torch.bool), torch.zeros(n, dtype=torch.bool)
    for t in range(max(fired_at) + ahead - 2):
        for i in range(n):
            if t == fired_at[i] - 2:
                plans[i] = (t, demo.plan(ahead)[i])  # made before the event: descends and closes where it was
        action = demo(td)["action"]
        for i, (t0, plan) in plans.items():
            if t - t0 < ahead:
                action[i] = plan[t - t0]
        td["action"] = action
        td = env.step(td)["next"]
        fired |= td["info", "event"].squeeze(-1)
        missed |= td["info", "failure"].squeeze(-1)
    assert bool(fired.all())
    assert bool(missed.all()), "a stale plan closes the gripper on nothing (a missed grasp fails the episode)"


def test_square_features_are_the_simulator_geometry():
    """``SquareFeatures`` on real observations: the grasp point is the point ``grasp_offset`` along the nut's x axis
    as MuJoCo places it (the body frame read from the simulator, not the quaternion in the observation), minus the
    eef site; the nut's offset from the peg is the simulator's peg body; the opening is the finger joints'."""
    from rfd_torchrl.tasks.robomimic.features import SquareFeatures

    env = RobosuiteEnv("NutAssemblySquare", 3, seed=1)
    td = env.reset()
    demo = SquareDemonstrator(env)
    for _ in range(12):  # move a little so that the gripper is not at its initial pose
        td = env.step(demo(td))["next"]
    f = SquareFeatures()(td["observation"])
    for i, sim in enumerate(env.sims):
        data = sim.sim.data
        body = sim.obj_body_id["SquareNut"]
        x_axis = data.body_xmat[body].reshape(3, 3)[:, 0]
        eef = data.site_xpos[sim.sim.model.site_name2id("gripper0_right_grip_site")]
        grasp = data.body_xpos[body] + SquareDemonstrator.grasp_offset * x_axis - eef
        np.testing.assert_allclose(f[i, 23:26].numpy(), grasp, atol=2e-4)
        peg = data.body_xpos[sim.peg1_body_id][:2]
        np.testing.assert_allclose(f[i, 30:32].numpy(), data.body_xpos[body][:2] - peg, atol=2e-4)
        nut_yaw = np.arctan2(x_axis[1], x_axis[0])
        np.testing.assert_allclose(f[i, 28:30].numpy(), [np.cos(nut_yaw), np.sin(nut_yaw)], atol=2e-4)
        fingers = data.qpos[sim.robots[0]._ref_gripper_joint_pos_indexes["right"]]
        assert abs(float(f[i, 32]) - abs(fingers[0] - fingers[1])) < 1e-5
    env.close()


def test_square_features_have_their_own_constants_equal_to_the_experts():
    """The policy's feature map names the task's geometry itself (no import of the demonstrator's module), with
    the values the scripted expert uses, so features computed before and after are the same."""
    import ast
    from pathlib import Path

    from rfd_torchrl.tasks.robomimic import features

    tree = ast.parse(Path(features.__file__).read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert "rfd_torchrl.tasks.robomimic.demonstrators" not in imported, imported
    assert features.SQUARE_GRASP_OFFSET == SquareDemonstrator.grasp_offset
    assert features.SQUARE_PEG_XY == tuple(SquareDemonstrator.peg)
    f = features.SquareFeatures()
    assert f.grasp_offset == SquareDemonstrator.grasp_offset
    assert f.peg_xy.tolist() == torch.tensor(tuple(SquareDemonstrator.peg), dtype=torch.float32).tolist()
