"""The robosuite tier: the env, its seeding and events, the scripted demonstrator and its plans,
DelayTransform at d = 0 against plain chunked execution, and RoboMimic HDF5 files."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from rfd_torchrl import keys
from rfd_torchrl.tasks.robomimic.dataset import env_from_robomimic, load_robomimic, write_robomimic
from rfd_torchrl.envs.delay import DelayTransform
from rfd_torchrl.tasks.robomimic.env import TASKS, RobosuiteEnv, make_robosuite
from rfd_torchrl.keys import LABEL as LABEL_KEY
from rfd_torchrl.tasks.demonstrator import LateReactionRecorder
from rfd_torchrl.tasks.robomimic.demonstrators import DisplaceObject, LiftDemonstrator, SimSnapshot
from envs import lateral_offset
from rfd_torchrl.eval import evaluate


def test_versions_are_the_verified_pair():
    import mujoco
    import robosuite

    assert robosuite.__version__ == "1.5.2" and mujoco.__version__ == "3.9.0"  # other MuJoCo versions break 1.5.2


@pytest.mark.parametrize("task", ["Lift", "NutAssemblySquare"])
def test_check_env_specs_alone_and_under_delay(task):
    env = RobosuiteEnv(task, 2, horizon=30, seed=0)
    check_env_specs(env, seed=0)
    delayed = TransformedEnv(RobosuiteEnv(task, 2, horizon=30, seed=0), DelayTransform(3, s=5, H=10))
    check_env_specs(delayed, seed=0)
    assert env.observation_spec["observation"].shape[-1] == sum(env.obs_sizes.values())
    assert env.obs_keys == TASKS[task].low_dim_keys


def test_episode_initial_states_depend_only_on_the_seed():
    a = RobosuiteEnv("Lift", 3, seed=7)
    b = RobosuiteEnv("Lift", 3, seed=7)
    first = a.reset()["observation"]
    torch.testing.assert_close(b.reset()["observation"], first)
    # whatever the actor did in between, the next episodes start alike
    td = a.reset()
    b.reset()
    for _ in range(5):
        td["action"] = torch.rand(3, 7) * 2 - 1
        td = a.step(td)["next"]
    torch.testing.assert_close(a.reset()["observation"], b.reset()["observation"])
    c = RobosuiteEnv("Lift", 3, seed=8)
    assert not torch.allclose(c.reset()["observation"][:, :3], first[:, :3])  # another seed, other cube places


def test_partial_reset_leaves_other_envs_alone():
    env = RobosuiteEnv("Lift", 2, seed=0)
    td = env.reset()
    td["action"] = torch.zeros(2, 7)
    td["action"][:, 2] = 1.0
    nxt = env.step(td)["next"]
    out = env.reset(nxt.clone().set("_reset", torch.tensor([[True], [False]])))
    assert out["step_count"].tolist() == [[0], [1]]
    out["action"] = torch.zeros(2, 7)
    after = env.step(out)["next"]
    assert after["step_count"].tolist() == [[1], [2]]
    # env 1 went on from where it was (its arm keeps rising); env 0 started a new episode
    assert float(after["observation"][1, 12]) > float(nxt["observation"][1, 12]) - 1e-3
    assert not torch.allclose(out["observation"][0, :3], nxt["observation"][0, :3])


def test_reset_observation_holds_the_nut_in_the_gripper_frame():
    """robosuite 1.5's reset observation leaves Square's nut-to-gripper entries at zero (they read a cache that is
    filled after them). The env's first observation holds the nut's position in the gripper's frame,
    R_eef^T (p_nut - p_eef), from the same observation's nut and gripper poses (the arm is at rest at a reset; later
    observations carry robosuite's own values, sampled within the control step)."""
    from rfd_torchrl.tasks.robomimic.demonstrators import _rotation

    env = RobosuiteEnv("NutAssemblySquare", 2, seed=3)
    for o in env.reset()["observation"].numpy().astype(np.float64):
        obj, eef, eef_quat = o[:14], o[14:17], o[17:21]  # object-state, robot0_eef_pos, robot0_eef_quat
        np.testing.assert_allclose(obj[0:3], _rotation(eef_quat).T @ (obj[7:10] - eef), atol=1e-5)
        assert abs(np.linalg.norm(obj[3:7]) - 1.0) < 1e-4  # a unit quaternion, not zeros


def test_closing_a_batch_runs_one_garbage_collection():
    """robosuite's ``MjSim.free`` runs a full ``gc.collect()`` per simulator (0.2-0.3 s each with torch loaded);
    closing a batch runs one for all of them (``one_collection``)."""
    import gc

    full = []
    callback = lambda phase, info: full.append(1) if phase == "start" and info["generation"] == 2 else None  # noqa: E731
    gc.callbacks.append(callback)
    try:
        sims = [make_robosuite("Lift", seed=i) for i in range(3)]
        full.clear()
        for sim in sims[:2]:
            sim.close()
        assert len(full) == 2  # robosuite's own: one per simulator
        env = RobosuiteEnv("Lift", 3, seed=0)
        full.clear()
        env.close()
        assert len(full) == 1 and env.sims == []
        sims[2].close()
    finally:
        gc.callbacks.remove(callback)


def test_lift_demonstrator_succeeds_and_its_latent_bends_the_route():
    env = RobosuiteEnv("Lift", 6, seed=0, horizon=120)
    demo = LiftDemonstrator(env)
    first = demo(env.reset())
    sides = [demo.mem[i]["side"] for i in range(6)]  # drawn from each episode's seed
    td = env.rollout(120, demo, tensordict=first.exclude("action"), auto_reset=False, break_when_any_done=False,
                     break_when_all_done=True)
    assert bool(td["next", "success"].any(1).all())
    assert set(sides) == {-1.0, 1.0}
    # the route bends to the episode's side: the eef's mean offset across the line from its step-4 position
    # to the cube, over steps 8-14 (the first steps are the arm's settling transient)
    eef, cube = td["observation"][:, 8:15, 10:12], td["observation"][:, 0, 0:2]
    start = td["observation"][:, 4, 10:12]
    lateral = lateral_offset(eef, start, cube)
    signed = lateral * torch.tensor(sides)
    assert bool((signed > 0).all()) and float(signed.mean()) > 0.01, (sides, lateral.tolist())


def test_plan_is_what_the_demonstrator_then_does_and_leaves_the_sim_alone():
    env = RobosuiteEnv("Lift", 2, seed=3)
    demo = LiftDemonstrator(env)
    td = env.reset()
    for _ in range(4):
        td = env.step(demo(td))["next"]
    obs = td["observation"].clone()
    plan = demo.plan(6)
    torch.testing.assert_close(env._obs, obs)
    done = []
    for _ in range(6):
        td = demo(td)
        done.append(td["action"].clone())
        td = env.step(td)["next"]
    torch.testing.assert_close(torch.stack(done, 1), plan)
    # with a prefix the plan starts with it
    prefix = torch.zeros(2, 2, 7)
    assert torch.equal(demo.plan(5, prefix)[:, :2], prefix)


def test_snapshot_replays_exactly_across_a_gripper_ramp():
    """After ``restore`` the same actions give the same trajectory, bit for bit, also when the gripper's
    command is mid-ramp (robosuite ramps it by 0.2 per step) and the solver's warm start matters."""
    env = make_robosuite("Lift", seed=0)
    env.reset()
    for _ in range(3):  # closing: the gripper command is at 0.6 of its ramp
        env.step(np.r_[np.zeros(6), 1.0])
    snap = SimSnapshot(env)
    rng = np.random.default_rng(0)
    actions = [np.r_[0.5 * rng.standard_normal(6), g] for g in (-1, -1, 1, 1, 1, 1, 1, 1)]

    def run():
        out = []
        for a in actions:
            obs = env.step(a)[0]
            out.append(np.concatenate([obs[k].ravel() for k in ("robot0_eef_pos", "robot0_gripper_qpos", "cube_pos")]))
        return np.stack(out)

    first = run()
    snap.restore()
    assert np.array_equal(run(), first)
    assert env.timestep == snap.counters[0] + len(actions)


def test_displace_object_moves_the_cube_before_the_grasp():
    env = RobosuiteEnv("Lift", 4, seed=1, horizon=130, miss_fails=True,
                       events=lambda: DisplaceObject(body="cube_main", joint="cube_joint0", prob=1.0))
    demo = LiftDemonstrator(env)
    td = env.rollout(130, demo, break_when_any_done=False, break_when_all_done=True)
    fired = td["next", "info", "event"].squeeze(-1)
    assert fired.sum(1).tolist() == [1, 1, 1, 1]
    step = fired.float().argmax(1)
    for i in range(4):
        before, after = td["observation"][i, step[i], :2], td["next", "observation"][i, step[i], :2]
        assert float((after - before).norm()) > 0.04
    # reacting at once, the demonstrator still lifts every cube
    assert bool(td["next", "success"].any(1).all())


def _late_reaction_steps(prob: float, max_lag: int, steps: int = 90, num_envs: int = 3):
    env = RobosuiteEnv("Lift", num_envs, seed=2, horizon=200, miss_fails=True,
                       events=lambda: DisplaceObject(body="cube_main", joint="cube_joint0", prob=1.0))
    demo = LiftDemonstrator(env, noise_std=0.0)
    rec = LateReactionRecorder(demo, max_lag=max_lag, prob=prob, seed=0)
    td, rows = env.reset(), []
    for _ in range(steps):
        td = rec(td)
        rows.append(td.exclude("reward").clone())
        td = env.step(td)["next"]
    sides = [demo.mem[i]["side"] for i in range(num_envs)]
    env.close()
    return torch.stack(rows, 1), sides, demo


def test_late_reaction_recorder_executes_the_stale_route_and_records_the_reaction():
    """After each event the recorder executes 1..max_lag steps of the route to where the cube was (the
    demonstrator's action with the cube put back, computed here from the recorded observations), and
    labels every step with the demonstrator's own action; elsewhere both are the demonstrator's."""
    traj, sides, demo = _late_reaction_steps(prob=1.0, max_lag=5)
    pose = slice(demo.offsets["object-state"][0], demo.offsets["object-state"][0] + 7)
    for i in range(3):
        seen = traj["info", "event"][i].squeeze(-1)  # the observation after the step the event fired in
        assert int(seen.sum()) == 1
        t_event = int(seen.nonzero()[0])
        late = (traj["action"][i] - traj[LABEL_KEY][i]).norm(dim=-1) > 1e-6
        lag = int(late.sum())
        assert 1 <= lag <= 5 and bool(late[t_event:t_event + lag].all()), (i, t_event, late.nonzero().flatten())
        ghost = traj["observation"][i, t_event - 1, pose].numpy()  # the cube's pose before the event
        for t in range(t_event, t_event + lag):
            obs = traj["observation"][i, t].numpy().copy()
            obs[pose] = ghost
            expected = np.clip(demo.control(demo.parse(obs), {"side": sides[i]}), -1.0, 1.0)
            np.testing.assert_allclose(traj["action"][i, t].numpy(), expected, atol=1e-6)
            label = np.clip(demo.control(demo.parse(traj["observation"][i, t].numpy()), {"side": sides[i]}), -1.0, 1.0)
            np.testing.assert_allclose(traj[LABEL_KEY][i, t].numpy(), label, atol=1e-6)
    never, _, _ = _late_reaction_steps(prob=0.0, max_lag=5, steps=70, num_envs=2)
    assert torch.equal(never["action"], never[LABEL_KEY])
    with pytest.raises(ValueError, match="max_lag must be an integer >= 1, got 0"):
        LateReactionRecorder(demo, max_lag=0)
    with pytest.raises(ValueError, match=r"prob must be in \[0, 1\], got 1.5"):
        LateReactionRecorder(demo, max_lag=3, prob=1.5)


def test_missed_grasp_fails_the_episode():
    env = RobosuiteEnv("Lift", 1, seed=0, miss_fails=True)
    td = env.reset()
    td["action"] = torch.tensor([[0, 0, 0, 0, 0, 0, 1.0]])  # close on nothing, far above the cube
    for _ in range(10):
        nxt = env.step(td)["next"]
        if bool(nxt["done"]):
            break
        td["step_count"] = nxt["step_count"]
    assert bool(nxt["info", "failure"]) and bool(nxt["terminated"]) and not bool(nxt["success"])


@pytest.mark.parametrize("control", ["delta", "absolute"])
def test_delay_transform_at_d0_is_plain_chunked_execution(control):
    """Same seed, same chunks: DelayTransform(0) executes exactly the s-step chunked loop (either action space)."""
    s, H, steps = 5, 10, 40
    ref_env = RobosuiteEnv("Lift", 2, seed=11, horizon=steps, control=control)
    ref_demo = LiftDemonstrator(ref_env, noise_std=0.0)
    td = ref_env.reset()
    ref_actions, ref_success = [], torch.zeros(2, dtype=torch.bool)
    for t in range(steps):
        if t % s == 0:
            chunk = ref_demo.plan(H, noise=False)
        td["action"] = chunk[:, t % s]
        ref_actions.append(td["action"].clone())
        nxt = ref_env.step(td)["next"]
        ref_success |= nxt["success"].reshape(2)
        td = nxt

    env = RobosuiteEnv("Lift", 2, seed=11, horizon=steps, control=control)
    demo = LiftDemonstrator(env, noise_std=0.0)
    executed = []

    def actor(td):
        chunk = demo.plan(H, noise=False)
        executed.append(chunk[:, :s])
        return td.set(keys.ACTION_CHUNK, chunk)

    result = evaluate(lambda n: env, actor, episodes=2, delay=0, s=s, H=H, seed=11, progress=False)
    got = torch.cat(executed, 1)[:, : len(ref_actions)]
    torch.testing.assert_close(got, torch.stack(ref_actions, 1))
    assert result.per_episode["success"].bool().tolist() == ref_success.tolist()


def _recorded(env, demo, steps):
    """Per-key observations, actions and MuJoCo states of one rollout per env (RoboMimic's layout)."""
    episodes = [{"obs": {k: [] for k in env.obs_keys}, "actions": [], "states": []} for _ in range(env.num_envs)]
    td = env.reset()
    for _ in range(steps):
        td = demo(td)
        for i, ep in enumerate(episodes):
            start = 0
            for k in env.obs_keys:
                size = env.obs_sizes[k]
                ep["obs"][k].append(td["observation"][i, start:start + size].numpy())
                start += size
            ep["actions"].append(td["action"][i].numpy())
            ep["states"].append(env.sims[i].sim.get_state().flatten())
        td = env.step(td)["next"]
    out = []
    for ep in episodes:
        obs = {("object" if k == "object-state" else k): np.stack(v) for k, v in ep["obs"].items()}
        out.append({"obs": obs, "actions": np.stack(ep["actions"]), "states": np.stack(ep["states"]),
                    "dones": np.zeros(steps, dtype=np.int64)})
    return out


def test_robomimic_hdf5_round_trip_and_mismatches(tmp_path):
    env = RobosuiteEnv("Lift", 2, seed=0)
    episodes = _recorded(env, LiftDemonstrator(env), 12)
    env_args = {"env_name": "Lift", "type": 1, "env_kwargs": {"control_freq": 20}}
    path = write_robomimic(tmp_path / "lift.hdf5", episodes, env_args)
    demos = load_robomimic(path, storage_dir=tmp_path / "memmap")
    assert demos.num_episodes == 2 and demos.data["observation"].shape == (24, 19)
    flat = np.concatenate([episodes[0]["obs"][k] for k in ("object", "robot0_eef_pos", "robot0_eef_quat",
                                                            "robot0_gripper_qpos")], -1)
    torch.testing.assert_close(demos.data["observation"][:12], torch.as_tensor(flat, dtype=torch.float32))
    torch.testing.assert_close(demos.actions[12:], torch.as_tensor(episodes[1]["actions"], dtype=torch.float32))
    rebuilt = env_from_robomimic(path, 1)
    assert rebuilt.obs_keys == env.obs_keys and rebuilt.task == "Lift"

    # a dataset recorded with another key name (robosuite 1.4's eef_quat_site-style mismatch)
    bad = [dict(ep, obs={("robot0_eef_quat_site" if k == "robot0_eef_quat" else k): v for k, v in ep["obs"].items()})
           for ep in episodes]
    bad_path = write_robomimic(tmp_path / "bad.hdf5", bad, env_args)
    with pytest.raises(KeyError, match="robot0_eef_quat"):
        load_robomimic(bad_path)
    with pytest.raises(KeyError, match="robot0_eef_quat"):
        env_from_robomimic(bad_path, 1)
    # the recipe's `dataset=` task: its demonstrations stage loads the file, its env is the file's
    from rfd_torchrl.pipeline.stages import load_demonstrations, stage_demonstrations
    from rfd_torchrl.pipeline.store import StageStore
    from rfd_torchrl.tasks.robomimic import robomimic_dataset_task

    small = {"width": 8, "depth": 1, "patch": 5}
    task = robomimic_dataset_task(str(path), small, horizon=10, max_steps=30)
    stage = stage_demonstrations(StageStore(tmp_path / "stages", log=lambda msg: None), task, episodes=2,
                                 num_envs=1, seed=0, progress=False)
    torch.testing.assert_close(load_demonstrations(stage).data["observation"][:], demos.data["observation"][:])
    assert stage.summary["episodes"] == 2 and stage.summary["steps"] == 24
    assert task.make_env(1, 0).obs_keys == env.obs_keys and task.make_policy().obs_dim == 19
    with pytest.raises(KeyError, match="robot0_eef_quat"):
        robomimic_dataset_task(str(bad_path), small, horizon=10, max_steps=30)
    # a key of the wrong size
    wrong = [dict(ep, obs={**ep["obs"], "robot0_gripper_qpos": np.zeros((12, 3))}) for ep in episodes]
    with pytest.raises(ValueError, match="robot0_gripper_qpos.*size 3.*size 2"):
        env_from_robomimic(write_robomimic(tmp_path / "wrong.hdf5", wrong, env_args), 1)
    # a flat observation array instead of named keys
    import h5py

    with h5py.File(tmp_path / "flat.hdf5", "w") as f:
        f.create_group("data").attrs["env_args"] = '{"env_name": "Lift", "type": 1, "env_kwargs": {}}'
        f.create_dataset("data/demo_0/obs", data=np.zeros((3, 19)))
        f.create_dataset("data/demo_0/actions", data=np.zeros((3, 7)))
    with pytest.raises(ValueError, match="flat"):
        load_robomimic(tmp_path / "flat.hdf5")
    # a file whose actions are absolute poses (robosuite 1.4's control_delta, 1.5's input_type): named, not misread
    for controller in ({"type": "OSC_POSE", "control_delta": False},
                       {"type": "BASIC", "body_parts": {"right": {"type": "OSC_POSE", "input_type": "absolute"}}}):
        args = dict(env_args, env_kwargs={"control_freq": 20, "controller_configs": controller})
        absolute = write_robomimic(tmp_path / "absolute.hdf5", episodes, args)
        with pytest.raises(ValueError, match="absolute poses.*(control_delta: false|right.input_type: absolute)"):
            env_from_robomimic(absolute, 1)
