"""LIBERO through the real simulator (rpent-libero on robosuite 1.5.2 / MuJoCo 3.9.0): specs alone and under
DelayTransform, d = 0 against plain chunked execution, and the pitfalls: image orientation, the state's
axis-angle, init states that advance and follow the schedule, the reset order, slicing, bad input.

One env of two simulators (32 px) serves the whole file (every test reseeds it), beside the same batch as two
forked workers of one simulator each."""
from __future__ import annotations

import functools
import importlib.metadata
import math
import multiprocessing
import os

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from rfd_torchrl import keys
from rfd_torchrl.envs.delay import DelayTransform
from rfd_torchrl.envs.parallel import sharded_env
from rfd_torchrl.tasks.libero.env import (LIBERO_SUITES, MASK_KEY, TOKENS_KEY, check_libero_tasks,
                                     libero_env, libero_instruction, libero_schedule, libero_still_action)
from rfd_torchrl.utils.versions import library_versions

SUITE, SIZE, SEED = "libero_spatial", 32, 5
# env g = first_index + i; episodes_per_task=2 and first_index=1: env 0 (g=1) plays task 0 from init state 1 + e,
# env 1 (g=2) task 1 from init state 0 + e
SETTINGS = dict(seed=SEED, episodes_per_task=2, image_size=SIZE, max_steps=8, settle_steps=2)


def _tokenize(texts):
    """A stand-in tokenizer: the first 6 characters' codes, padded with 0 (mask False)."""
    tokens = torch.zeros(len(texts), 6, dtype=torch.long)
    for i, text in enumerate(texts):
        codes = [ord(c) for c in text[:6]]
        tokens[i, :len(codes)] = torch.tensor(codes)
    return tokens, tokens != 0


def _shifted(make, n, first_index=0):
    return make(n, first_index=first_index + 1)


@pytest.fixture(scope="module")
def workers():
    """The fixture's batch as two slices ``libero_env(..., 1, first_index=g)`` in forked worker processes, forked
    before this process renders (EGL does not survive fork; after rendering workers must be spawned)."""
    make = functools.partial(libero_env, SUITE, [0, 1], tokenize=_tokenize, **SETTINGS)
    workers = sharded_env(functools.partial(_shifted, make), 2, workers=2, mp_start_method="fork")
    yield workers
    workers.close()


@pytest.fixture(scope="module")
def env(workers):
    env = libero_env(SUITE, [0, 1], 2, first_index=1, tokenize=_tokenize, **SETTINGS)
    yield env
    env.close()


def _init_file_states(task_id: int) -> np.ndarray:
    """The task's init states read from LIBERO's file (not through the env)."""
    from libero.libero import benchmark, get_libero_path

    task = benchmark.get_benchmark_dict()[SUITE]().get_task(task_id)
    path = os.path.join(get_libero_path("init_states"), task.problem_folder, task.init_states_file)
    return np.asarray(torch.load(path, weights_only=False))


def test_versions_and_suites():
    v = library_versions()
    assert v["rpent-libero"] == importlib.metadata.version("rpent-libero") == "0.2.0"
    assert v["bddl"] is not None and v["mujoco"] == "3.9.0" and v["robosuite"] == "1.5.2"
    from libero.libero import benchmark

    registry = benchmark.get_benchmark_dict()
    assert {name: registry[name]().n_tasks for name in LIBERO_SUITES} == LIBERO_SUITES
    assert libero_instruction("libero_goal", 0) == registry["libero_goal"]().get_task(0).language


def test_bad_input_names_the_value():
    with pytest.raises(ValueError, match=r"'libero_nope'.*libero_10"):
        check_libero_tasks("libero_nope", [0])
    with pytest.raises(ValueError, match="task id 10 out of range.*'libero_spatial'"):
        libero_env("libero_spatial", [0, 10], 2)  # refused before any simulator is built
    with pytest.raises(ValueError, match="task id -1"):
        check_libero_tasks("libero_90", [-1])
    with pytest.raises(ValueError, match="'3' of suite 'libero_10' is not an int"):
        check_libero_tasks("libero_10", ["3"])
    with pytest.raises(ValueError, match="at least one task"):
        check_libero_tasks("libero_10", [])
    with pytest.raises(ValueError, match="unknown LIBERO suite 'libero_100'"):
        libero_instruction("libero_100", 0)
    with pytest.raises(ValueError, match="episodes_per_task must be an integer >= 1, got 0"):
        libero_env("libero_10", [0], 1, episodes_per_task=0)
    assert check_libero_tasks("libero_90", [89, np.int64(3)]) == [89, 3]


def test_schedule_does_not_depend_on_slicing():
    for ept in (1, 3, 50):
        for e in (0, 1, 49):
            whole = [libero_schedule([4, 2, 9], g, e, episodes_per_task=ept) for g in range(4)]
            sliced = [libero_schedule([4, 2, 9], k * 2 + i, e, episodes_per_task=ept)
                      for k in range(2) for i in range(2)]
            assert whole == sliced
    # tasks x episodes: 50 envs of one task cover its 50 init states; the next 50 play the next task
    plan = [libero_schedule([3, 7], g, episodes_per_task=50) for g in range(100)]
    assert plan[:50] == [(3, i) for i in range(50)] and plan[50:] == [(7, i) for i in range(50)]


def test_check_env_specs_alone_and_under_delay(env):
    check_env_specs(env, seed=0)
    delayed = TransformedEnv(env, DelayTransform(1, s=2, H=4))
    check_env_specs(delayed, seed=0)
    td = delayed.reset()  # the base env's entries stay at the root
    assert td["observation", "image"].dtype == torch.uint8 and td["observation", "image"].shape == (2, 3, SIZE, SIZE)
    assert td["observation", "wrist_image"].shape == (2, 3, SIZE, SIZE)
    assert td["observation", "state"].dtype == torch.float32 and td["observation", "state"].shape == (2, 8)
    assert td["libero", "task_id"].tolist() == [[0], [1]]
    assert "language_instruction" not in td.keys()
    tokens, mask = _tokenize([libero_instruction(SUITE, 0), libero_instruction(SUITE, 1)])
    assert torch.equal(td[TOKENS_KEY], tokens) and torch.equal(td[MASK_KEY], mask)
    # under the transform (its defaults, as the stages use it) the labels stay labels, the tokens travel in o- / o+
    out = delayed.step(td.set(keys.ACTION_CHUNK, libero_still_action(2)[:, None].expand(2, 4, 7)))["next"]
    assert out["libero", "task_id"].tolist() == [[0], [1]]
    assert any(torch.equal(v, tokens) for v in out[keys.OBS_PLUS].values(True, True) if v.dtype == torch.long)


def _chunk_policy(state: torch.Tensor, H: int) -> torch.Tensor:
    """A fixed deterministic chunk from the state ``[N, 8]``: steer the gripper to a point, wobbling."""
    target = torch.tensor([-0.05, 0.05, 1.05])
    delta = (10.0 * (target - state[:, :3])).clamp(-1, 1)
    j = torch.arange(H, dtype=torch.float32)
    chunk = torch.zeros(state.shape[0], H, 7)
    chunk[..., :3] = delta[:, None, :] * torch.cos(0.4 * j)[None, :, None]
    chunk[..., 5] = 0.3 * torch.sin(0.7 * j)
    chunk[..., 6] = torch.where(state[:, 6:7] > 0.03, 1.0, -1.0)  # close once open wide
    return chunk


def test_delay_transform_at_d0_is_plain_chunked_execution(env):
    """Same seed, same policy: DelayTransform(0) executes exactly the s-step chunked loop."""
    s, H, steps = 2, 5, SETTINGS["max_steps"]
    env.set_seed(3)
    td = env.reset()
    ref_actions, ref_states, ref_images, ref_success = [], [], [], torch.zeros(2, dtype=torch.bool)
    for t in range(steps):
        if t % s == 0:
            chunk = _chunk_policy(td["observation", "state"], H)
        td["action"] = chunk[:, t % s]
        ref_actions.append(td["action"].clone())
        nxt = env.step(td)["next"]
        ref_success |= nxt["success"].reshape(2)
        if (t + 1) % s == 0:
            ref_states.append(nxt["observation", "state"].clone())
            ref_images.append(nxt["observation", "image"].clone())
        td = nxt
    assert bool(nxt["truncated"].all())

    env.set_seed(3)
    delayed = TransformedEnv(env, DelayTransform(0, s=s, H=H))
    executed = []

    def actor(td):
        chunk = _chunk_policy(td["observation", "state"], H)
        executed.append(chunk[:, :s])
        return td.set(keys.ACTION_CHUNK, chunk)

    out = delayed.rollout(steps // s + 2, actor, break_when_any_done=True)
    assert out.shape == (2, steps // s)
    torch.testing.assert_close(torch.cat(executed, 1), torch.stack(ref_actions, 1), rtol=0, atol=0)
    torch.testing.assert_close(out["next", "observation", "state"], torch.stack(ref_states, 1), rtol=0, atol=0)
    assert torch.equal(out["next", "observation", "image"], torch.stack(ref_images, 1))
    assert out["next", "success"].any(1).reshape(2).tolist() == ref_success.tolist()
    assert out["next", "truncated"][:, -1].all() and out["next", keys.HANDOFF, "executed_steps"].eq(s).all()


def test_image_orientation_and_state_axis_angle(env):
    env.set_seed(0)
    td = env.reset()
    for i, sub in enumerate(env.envs):
        raw = sub._env.env._get_observations()  # robosuite's observation dict, as its last step returned it
        for name, cam in (("image", "agentview"), ("wrist_image", "robot0_eye_in_hand")):
            frame = raw[f"{cam}_image"]  # [S, S, 3], OpenGL's upside-down order
            assert not np.array_equal(frame, frame[::-1, ::-1])  # the test can tell the orientations apart
            expected = torch.from_numpy(np.ascontiguousarray(frame[::-1, ::-1])).permute(2, 0, 1)
            assert torch.equal(td["observation", name][i], expected), name
        state = td["observation", "state"][i].double()
        quat = raw["robot0_eef_quat"]
        f32 = functools.partial(torch.as_tensor, dtype=torch.float32)
        assert torch.equal(td["observation", "state"][i, :3], f32(raw["robot0_eef_pos"]))
        assert torch.equal(td["observation", "state"][i, 6:], f32(raw["robot0_gripper_qpos"]))
        # the same rotation as the quaternion (scipy), and the axis scaled by 2 atan2(|v|, w) (no sign flip)
        matrix = Rotation.from_rotvec(state[3:6].numpy()).as_matrix()
        np.testing.assert_allclose(matrix, Rotation.from_quat(quat).as_matrix(), atol=1e-5)
        v = np.asarray(quat[:3], dtype=np.float64)
        expected = v / np.linalg.norm(v) * 2 * math.atan2(np.linalg.norm(v), quat[3])
        np.testing.assert_allclose(state[3:6].numpy(), expected, atol=1e-5)
        assert abs(float(state[3:6].norm()) - math.pi) < 0.5  # the gripper points down: about pi about x


def test_init_states_advance_and_follow_the_schedule(env):
    """With no settle steps the sim state after reset is the init-state file's row of the schedule."""
    files = [_init_file_states(0), _init_file_states(1)]
    for sub in env.envs:
        sub.settle_steps = 0
    try:
        env.set_seed(1)
        seen = []
        for episode in range(3):
            td = env.reset() if episode < 2 else env.reset(td.set("_reset", torch.tensor([[True], [False]])))
            expected = [libero_schedule([0, 1], 1, episode, episodes_per_task=2),
                        libero_schedule([0, 1], 2, min(episode, 1), episodes_per_task=2)]
            assert td["libero", "init_state"].flatten().tolist() == [e[1] for e in expected]
            assert [e[0] for e in expected] == [0, 1]
            for i, sub in enumerate(env.envs):
                np.testing.assert_array_equal(sub._env.get_sim_state(), files[i][expected[i][1]])
            seen.append(td["libero", "init_state"].flatten().tolist())
        assert seen == [[1, 0], [2, 1], [3, 1]]  # env 1 was not reset the third time
    finally:
        for sub in env.envs:
            sub.settle_steps = SETTINGS["settle_steps"]


def test_reset_returns_the_settled_observation(env):
    env.set_seed(2)
    td = env.reset()
    for i, sub in enumerate(env.envs):
        raw = sub._env.env._get_observations()
        assert torch.equal(td["observation", "image"][i], sub._read_image(raw["agentview_image"]))
        assert torch.equal(td["observation", "state"][i], sub._read_state(raw))
        # the init state itself looks different: the objects start a few cm up and fall while settling
        settled = sub._env.get_sim_state()
        at_init = sub._env.set_init_state(sub.init_states[int(td["libero", "init_state"][i])])
        assert not torch.equal(td["observation", "image"][i], sub._read_image(at_init["agentview_image"]))
        assert not np.allclose(settled, sub._env.get_sim_state())


def test_partial_step_leaves_other_envs_alone(env):
    env.set_seed(0)
    td = env.reset()
    before = [sub._env.get_sim_state() for sub in env.envs]
    td["action"] = libero_still_action(2)
    td["action"][:, 2] = 1.0
    td["_step"] = torch.tensor([False, True])
    nxt = env.step(td)["next"]
    assert np.array_equal(env.envs[0]._env.get_sim_state(), before[0])
    assert not np.array_equal(env.envs[1]._env.get_sim_state(), before[1])
    assert torch.equal(nxt["observation", "state"][0], td["observation", "state"][0])
    assert nxt["reward"].tolist() == [[0.0], [0.0]]


def _build_in_child(conn):
    try:
        libero_env(SUITE, [0], 1, image_size=SIZE)
        conn.send("built")
    except RuntimeError as exc:
        conn.send(str(exc))


def test_fork_after_rendering_is_refused_not_hung(env):
    """EGL does not survive fork: a forked child of this (rendering) process must not try to build."""
    parent, child = multiprocessing.get_context("fork").Pipe()
    proc = multiprocessing.get_context("fork").Process(target=_build_in_child, args=(child,))
    proc.start()
    assert parent.poll(60), "the forked child neither built nor refused"
    message = parent.recv()
    proc.join(10)
    assert "spawn" in message and str(os.getpid()) in message


def test_two_workers_play_the_same_episodes(env, workers):
    """sharded_env: the batch as two worker slices plays the same episodes, observation by observation."""
    runs = []
    for batch in (env, workers):
        batch.set_seed(SEED)
        out = []
        for steps in (2, 1):  # two episodes: the second starts from the next init state of each env
            td = batch.reset()
            out.append(td.select("observation", "libero").clone())
            for _ in range(steps):
                action = libero_still_action(2)
                action[:, 1] = 0.5
                td = batch.step(td.set("action", action))["next"]
                out.append(td.select("observation", "libero", "reward", "done").clone())
        runs.append(out)
    for a, b in zip(*runs):
        assert (a == b).all()
    assert runs[1][-1]["libero", "init_state"].flatten().tolist() == [2, 1]  # episode 1 of g = 1, 2
