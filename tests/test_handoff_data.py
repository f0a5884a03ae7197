"""Demonstration recording (rfd_torchrl.data.demos) and handoff sampling (data.handoff, via make_training_buffer)."""
from __future__ import annotations

import math
import os
import time

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from rfd_torchrl import keys
from rfd_torchrl.data.demos import Demonstrations, record_demonstrations
from rfd_torchrl.data.handoff import HandoffIndexSampler
from rfd_torchrl.data.replay import make_training_buffer
from rfd_torchrl.data.weights import event_window_weights
from rfd_torchrl.delays import DelayDistribution


# ----------------------------------------------------------------------------------------
# A tiny deterministic batched env: env i's k-th episode (k = 0, 1, ...) lasts
# L(i, k) = 2 + (i + k + offset) % 3 steps, with offset = seed % 3 (0 before set_seed).
# Observation [i, step, k]; "success" is True on the last step of even episodes.
def episode_length(i: int, k: int, offset: int) -> int:
    return 2 + (i + k + offset) % 3


class CountingEnv(EnvBase):
    def __init__(self, n: int, length_fn=episode_length):
        super().__init__(batch_size=[n])
        self.n = n
        self.length_fn = length_fn
        self.offset = 0
        self.observation_spec = Composite(
            observation=Unbounded((n, 3)), success=Categorical(2, (n, 1), dtype=torch.bool), shape=(n,)
        )
        self.action_spec = Unbounded((n, 2))
        self.reward_spec = Unbounded((n, 1))
        self.full_done_spec = Composite(
            done=Categorical(2, (n, 1), dtype=torch.bool),
            terminated=Categorical(2, (n, 1), dtype=torch.bool),
            shape=(n,),
        )
        self.steps = torch.zeros(n, dtype=torch.long)
        self.episodes = torch.full((n,), -1, dtype=torch.long)

    def _length(self) -> torch.Tensor:
        return torch.tensor([self.length_fn(i, int(k), self.offset) for i, k in enumerate(self.episodes)])

    def _obs(self) -> torch.Tensor:
        return torch.stack([torch.arange(self.n), self.steps, self.episodes], -1).float()

    def _reset(self, td):
        mask = torch.ones(self.n, dtype=torch.bool)
        if td is not None and "_reset" in td.keys():
            mask = td.get("_reset").reshape(self.n)
        self.episodes = torch.where(mask, self.episodes + 1, self.episodes)
        self.steps = torch.where(mask, 0, self.steps)
        zeros = torch.zeros(self.n, 1, dtype=torch.bool)
        return TensorDict(
            {"observation": self._obs(), "success": zeros, "done": zeros, "terminated": zeros.clone()},
            batch_size=[self.n],
        )

    def _step(self, td):
        self.steps = self.steps + 1
        done = (self.steps >= self._length())[:, None]
        success = done & (self.episodes % 2 == 0)[:, None]
        return TensorDict(
            {
                "observation": self._obs(),
                "reward": td.get("action")[:, :1].clone(),
                "success": success,
                "done": done,
                "terminated": done.clone(),
            },
            batch_size=[self.n],
        )

    def _set_seed(self, seed):
        self.offset = int(seed) % 3
        return seed


def demonstrator() -> TensorDictModule:
    # a_t = [10 * step + env, episode]: every action tells where it came from.
    def act(obs):
        return torch.stack([10 * obs[:, 1] + obs[:, 0], obs[:, 2]], -1)

    return TensorDictModule(act, in_keys=["observation"], out_keys=["action"])


def reference_episodes(n_env: int, num: int, offset: int, max_steps: int = 10**9, length_fn=episode_length):
    """(env, k, length, truncated) in finishing order (global step, then env index), by a plain loop."""
    events = []
    for i in range(n_env):
        clock, k = 0, 0
        while clock < 10 * num * max(1, min(max_steps, 10)):
            natural = length_fn(i, k, offset)
            length = min(natural, max_steps)
            clock += length
            events.append((clock, i, k, length, natural > max_steps))
            k += 1
    events.sort()
    return [(i, k, length, trunc) for _, i, k, length, trunc in events[:num]]


def check_against_reference(demos, ref):
    assert demos.num_episodes == len(ref)
    assert demos.lengths.tolist() == [r[2] for r in ref]
    offset = 0
    for e, (i, k, length, _) in enumerate(ref):
        assert int(demos.starts[e]) == offset
        offset += length
        ep = demos.episode(e)
        obs = ep["observation"]
        assert obs[:, 0].tolist() == [float(i)] * length
        assert obs[:, 1].tolist() == [float(t) for t in range(length)]
        assert obs[:, 2].tolist() == [float(k)] * length
        assert ep["action"].tolist() == [[10.0 * t + i, float(k)] for t in range(length)]
        assert ep["episode"].tolist() == [e] * length
        assert ep["step"].tolist() == list(range(length))


# ----------------------------------------------------------------------------------------
# Recording


def test_record_matches_reference_loop_with_partial_resets():
    env = CountingEnv(3)
    demos = record_demonstrations(env, demonstrator(), 7, max_steps=50, extra_keys=["success"], progress=False)
    ref = reference_episodes(3, 7, offset=0)
    assert len(set(r[2] for r in ref)) > 1  # episodes of different lengths
    check_against_reference(demos, ref)
    assert not demos.is_memmap
    # success: only the last step of an even episode.
    for e, (i, k, length, _) in enumerate(ref):
        expected = [False] * (length - 1) + [k % 2 == 0]
        assert demos.episode(e)["success"].reshape(-1).tolist() == expected
    assert demos.metadata["seed"] is None and demos.metadata["truncated_episodes"] == []


def test_record_truncates_at_max_steps():
    env = CountingEnv(2)
    demos = record_demonstrations(env, demonstrator(), 6, max_steps=3, progress=False)
    ref = reference_episodes(2, 6, offset=0, max_steps=3)
    check_against_reference(demos, ref)
    assert any(r[3] for r in ref)
    assert demos.metadata["truncated_episodes"] == [e for e, r in enumerate(ref) if r[3]]


def test_record_seed_is_applied_and_recorded(tmp_path):
    demos = record_demonstrations(CountingEnv(2), demonstrator(), 5, max_steps=10, seed=4, progress=False)
    check_against_reference(demos, reference_episodes(2, 5, offset=4 % 3))
    assert demos.metadata["seed"] == 4
    again = record_demonstrations(CountingEnv(2), demonstrator(), 5, max_steps=10, seed=4, progress=False)
    assert torch.equal(again.data["action"], demos.data["action"])


def test_record_memmap_storage_and_save_load_roundtrip(tmp_path):
    storage = tmp_path / "scratch"
    demos = record_demonstrations(
        CountingEnv(3), demonstrator(), 5, max_steps=8, storage_dir=storage, seed=1, progress=False
    )
    assert demos.is_memmap
    assert any(name.endswith(".memmap") for name in os.listdir(storage))
    check_against_reference(demos, reference_episodes(3, 5, offset=1))

    path = tmp_path / "sets" / "demo"
    demos.save(path)
    assert sorted(os.listdir(path)) == ["data", "index.pt", "meta.json"]
    assert [p for p in os.listdir(path.parent) if p != "demo"] == []  # no temporary left behind
    back = Demonstrations.load(path)
    assert back.is_memmap and back.metadata["seed"] == 1
    assert torch.equal(back.starts, demos.starts) and torch.equal(back.lengths, demos.lengths)
    assert (back.data == demos.data).all()
    assert back.obs_keys == demos.obs_keys and back.action_key == demos.action_key

    with pytest.raises(FileExistsError, match="already exists"):
        demos.save(path)
    with pytest.raises(ValueError, match="loaded from"):
        back.save(path, overwrite=True)
    small = Demonstrations.from_episodes([demos.episode(0).clone()], metadata={"seed": 9})
    small.save(path, overwrite=True)
    assert Demonstrations.load(path).num_episodes == 1
    assert Demonstrations.load(path).metadata == {"seed": 9}
    assert sorted(os.listdir(path.parent)) == ["demo"]


def test_record_rejects_bad_arguments(tmp_path):
    env = CountingEnv(2)
    with pytest.raises(ValueError, match="num_episodes.*0"):
        record_demonstrations(env, demonstrator(), 0, max_steps=5, progress=False)
    with pytest.raises(ValueError, match="max_steps.*-1"):
        record_demonstrations(env, demonstrator(), 1, max_steps=-1, progress=False)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(ValueError, match="empty or absent"):
        record_demonstrations(env, demonstrator(), 1, max_steps=5, storage_dir=tmp_path / "full", progress=False)


def test_from_episodes_validation():
    ep = TensorDict({"observation": torch.zeros(3, 2), "action": torch.zeros(3, 1)}, [3])
    with pytest.raises(ValueError, match="at least one episode"):
        Demonstrations.from_episodes([])
    with pytest.raises(ValueError, match="batch size"):
        Demonstrations.from_episodes([ep, TensorDict({}, [])])
    with pytest.raises(ValueError, match="same entries"):
        Demonstrations.from_episodes([ep, TensorDict({"observation": torch.zeros(2, 2)}, [2])])
    with pytest.raises(KeyError, match="state"):
        Demonstrations.from_episodes([ep], obs_keys="state")
    demos = Demonstrations.from_episodes([ep, ep[:1]])
    with pytest.raises(ValueError, match="contiguously"):
        Demonstrations(demos.buffer, torch.tensor([0, 2]), torch.tensor([3, 1]))
    with pytest.raises(ValueError, match="sum to 5"):
        Demonstrations(demos.buffer, torch.tensor([0, 3]), torch.tensor([3, 2]))
    with pytest.raises(IndexError, match="episode index 2"):
        demos.episode(2)


# ----------------------------------------------------------------------------------------
# Handoff sampling

LENGTHS = [6, 2, 1, 9, 4]
H = 5


def make_demos(lengths=LENGTHS, storage_dir=None) -> Demonstrations:
    # a_t of episode e = [c, -c] with c = 100 e + t + 1 (never zero);  o_t = [e, t, 1].
    eps = []
    for e, n in enumerate(lengths):
        t = torch.arange(n, dtype=torch.float32)
        code = 100 * e + t + 1
        eps.append(
            TensorDict(
                {"observation": torch.stack([torch.full_like(t, e), t, torch.ones_like(t)], -1),
                 "action": torch.stack([code, -code], -1)},
                [n],
            )
        )
    return Demonstrations.from_episodes(eps, storage_dir=storage_dir)


def reference_handoff(lengths, e, t, d, horizon, d_max):
    """The expected tuple by plain indexing into the episode's own lists."""
    acts = [[100.0 * e + j + 1, -(100.0 * e + j + 1)] for j in range(lengths[e])]
    obs = [[float(e), float(j), 1.0] for j in range(lengths[e])]
    last = lengths[e] - 1
    chunk = [acts[min(t - d + i, last)] for i in range(horizon)]
    pad = [t - d + i > last for i in range(horizon)]
    if d > 0:
        prefix = [acts[t - d + i] if i < d else acts[t - 1] for i in range(d_max)]
    else:
        prefix = [acts[t - 1] if t >= 1 else acts[t] for _ in range(d_max)]
    return obs[t - d], obs[t], prefix, chunk, pad


def handoff_buffer(demos, delays, *, horizon=H, batch_size=4, seed=0, **kw):
    """The library's one route to handoff batches."""
    return make_training_buffer(demos, horizon=horizon, delays=delays, batch_size=batch_size, seed=seed, **kw)


@pytest.mark.parametrize("memmap", [False, True])
def test_every_handoff_matches_plain_indexing(memmap, tmp_path):
    demos = make_demos(storage_dir=tmp_path / "m" if memmap else None)
    d_max = 3
    rb = handoff_buffer(demos, DelayDistribution.uniform(d_max))
    for d in range(d_max + 1):
        pairs = [(e, t) for e, n in enumerate(LENGTHS) for t in range(d, n)]
        e_idx, t_idx = rb.sampler.valid_pairs(d)
        assert list(zip(e_idx.tolist(), t_idx.tolist())) == pairs
        td = rb.storage.at(e_idx, t_idx, d)
        # B_D starts at o-'s time: no root observation/chunk a base loss could pair wrongly.
        assert keys.OBSERVATION not in td.keys() and keys.ACTION_CHUNK not in td.keys(True)
        assert td[keys.PREFIX].shape == (len(pairs), d_max, 2)
        assert td[keys.DEMO_CHUNK].shape == (len(pairs), H, 2)
        assert td[keys.DEMO_IS_PAD].dtype == torch.bool and td[keys.DELAY].dtype == torch.long
        for row, (e, t) in enumerate(pairs):
            o_minus, o_plus, prefix, chunk, pad = reference_handoff(LENGTHS, e, t, d, H, d_max)
            assert td[keys.OBS_MINUS][row].tolist() == o_minus
            assert td[keys.OBS_PLUS][row].tolist() == o_plus
            assert td[keys.PREFIX][row].tolist() == prefix
            assert td[keys.DEMO_CHUNK][row].tolist() == chunk
            assert td[keys.DEMO_IS_PAD][row].tolist() == pad
            assert (int(td[keys.EPISODE][row]), int(td[keys.STEP][row]), int(td[keys.DELAY][row])) == (e, t, d)
        # B_D[0:d] == P and padding repeats the last real action.
        assert torch.equal(td[keys.DEMO_CHUNK][:, :d], td[keys.PREFIX][:, :d])
        assert not (td[keys.DEMO_CHUNK] == 0).any() and not (td[keys.PREFIX] == 0).any()
    with pytest.raises(ValueError, match=r"d must be an integer in \[0, d_max=3\], got 4"):
        rb.sampler.valid_pairs(4)
    with pytest.raises(ValueError, match="d must be an integer >= 0, got 1.5"):
        rb.sampler.valid_pairs(1.5)


def test_padding_at_episode_end_hand_example():
    storage = handoff_buffer(make_demos([3]), DelayDistribution.fixed(1), horizon=4).storage
    td = storage.at(torch.tensor([0]), torch.tensor([2]), 1)
    assert td[keys.DEMO_CHUNK][0, :, 0].tolist() == [2.0, 3.0, 3.0, 3.0]  # a_1, a_2, then a_2 repeated
    assert td[keys.DEMO_IS_PAD][0].tolist() == [False, False, True, True]
    assert td[keys.PREFIX][0, :, 0].tolist() == [2.0]
    # A single-step episode: everything after position 0 is padding with a_0 (not zeros).
    storage = handoff_buffer(make_demos([1, 3]), DelayDistribution.fixed(0), horizon=3).storage
    td = storage.at(torch.tensor([0]), torch.tensor([0]), 0)
    assert td[keys.DEMO_CHUNK][0, :, 0].tolist() == [1.0, 1.0, 1.0]
    assert td[keys.DEMO_IS_PAD][0].tolist() == [False, True, True]
    td = storage.at(torch.tensor([1]), torch.tensor([2]), 0)
    assert td[keys.DEMO_CHUNK][0, :, 0].tolist() == [103.0, 103.0, 103.0]
    assert td[keys.PREFIX].shape == (1, 0, 2)


def test_sample_is_valid_and_matches_indexed_access():
    demos = make_demos()
    rb = handoff_buffer(demos, DelayDistribution.uniform(3), batch_size=256, seed=3)
    td = rb.sample()
    e, t, d = td[keys.EPISODE], td[keys.STEP], td[keys.DELAY]
    lengths = torch.tensor(LENGTHS)
    assert td.batch_size == torch.Size([256])
    assert ((t >= d) & (t < lengths[e])).all()
    assert (td[keys.OBS_PLUS][:, 0] == e).all() and (td[keys.OBS_PLUS][:, 1] == t).all()
    assert (td[keys.OBS_MINUS][:, 1] == t - d).all()
    assert torch.equal(td[keys.DEMO_CHUNK][:, 0, 0], 100.0 * e + (t - d) + 1)
    assert (rb.storage.at(e, t, d) == td).all()


def _draws(rb, batches=10):
    return torch.cat([torch.stack([b[keys.DELAY], b[keys.EPISODE], b[keys.STEP]], -1)
                      for b in (rb.sample() for _ in range(batches))])


def test_sampling_law_is_uniform_over_valid_pairs_given_d():
    demos = make_demos()
    probs = [0.1, 0.2, 0.3, 0.4]
    draws = _draws(handoff_buffer(demos, DelayDistribution(probs), batch_size=4096, seed=11))
    n = draws.shape[0]
    # delays follow the law
    freq_d = torch.bincount(draws[:, 0], minlength=4).double() / n
    assert torch.allclose(freq_d, torch.tensor(probs, dtype=torch.float64), atol=0.015)
    # within each d, every valid pair is equally likely: chi-square against 1 / N_d
    for d in range(4):
        rows = draws[draws[:, 0] == d]
        pairs = [(e, t) for e, L in enumerate(LENGTHS) for t in range(d, L)]
        counts = torch.tensor([int(((rows[:, 1] == e) & (rows[:, 2] == t)).sum()) for e, t in pairs], dtype=torch.float64)
        assert counts.sum() == rows.shape[0]  # nothing outside the valid set
        expected = rows.shape[0] / len(pairs)
        chi2 = float(((counts - expected) ** 2 / expected).sum())
        dof = len(pairs) - 1
        assert chi2 < dof + 5 * math.sqrt(2 * dof), (d, chi2, dof)


def test_weighted_sampling_law_given_d():
    demos = make_demos()
    probs = [0.25, 0.25, 0.25, 0.25]
    g = torch.Generator().manual_seed(3)
    weights = torch.rand(demos.num_steps, generator=g, dtype=torch.float64) * 4
    weights[::5] = 0.0  # some steps are never drawn as o+
    draws = _draws(handoff_buffer(demos, DelayDistribution(probs), batch_size=4096, seed=11, weights=weights))
    starts = demos.starts
    for d in range(4):
        rows = draws[draws[:, 0] == d]
        pairs = [(e, t) for e, L in enumerate(LENGTHS) for t in range(d, L)]
        w = torch.tensor([float(weights[starts[e] + t]) for e, t in pairs], dtype=torch.float64)
        counts = torch.tensor([int(((rows[:, 1] == e) & (rows[:, 2] == t)).sum()) for e, t in pairs], dtype=torch.float64)
        assert counts.sum() == rows.shape[0]
        assert counts[w == 0].sum() == 0  # zero-weight steps never come out
        expected = rows.shape[0] * w[w > 0] / w.sum()
        chi2 = float(((counts[w > 0] - expected) ** 2 / expected).sum())
        dof = int((w > 0).sum()) - 1
        assert chi2 < dof + 5 * math.sqrt(2 * dof), (d, chi2, dof)
    with pytest.raises(ValueError, match="22 finite non-negative values .* got 3 values"):
        handoff_buffer(demos, DelayDistribution(probs), weights=torch.ones(3))
    with pytest.raises(ValueError, match="d=0 has probability 0.25 but zero total weight"):
        handoff_buffer(demos, DelayDistribution(probs), weights=torch.zeros(demos.num_steps))


def test_event_window_weights_mark_the_steps_after_each_event():
    lengths = [6, 4]
    eps = []
    for L, ev in zip(lengths, ([1, 4], [3])):
        flag = torch.zeros(L, dtype=torch.bool)
        flag[ev] = True
        eps.append(TensorDict({"observation": torch.zeros(L, 1), "action": torch.zeros(L, 1),
                               "info": {"event": flag[:, None]}}, [L]))
    demos = Demonstrations.from_episodes(eps)
    w = event_window_weights(demos, keys.EVENT, window=2, boost=2.0)
    # episode 0: events at 1 and 4 -> steps 2, 3 and 5; episode 1: event at its last step -> nothing (no spill-over)
    assert w.tolist() == [1, 1, 3, 3, 1, 3] + [1, 1, 1, 1]
    assert torch.equal(event_window_weights(demos, keys.EVENT, window=0, boost=2.0), torch.ones(10).double())
    with pytest.raises(KeyError, match="extra_keys"):
        event_window_weights(demos, "missing", window=2, boost=1.0)
    with pytest.raises(ValueError, match="boost must be a number >= 0, got -1.0"):
        event_window_weights(demos, keys.EVENT, window=2, boost=-1.0)
    with pytest.raises(ValueError, match="window must be an integer >= 0, got -1"):
        event_window_weights(demos, keys.EVENT, window=-1, boost=1.0)
    td = make_training_buffer(demos, horizon=2, batch_size=2000, seed=0, weights=w).sample()
    flat = demos.starts[td[keys.EPISODE]] + td[keys.STEP]
    share = float(torch.isin(flat, torch.tensor([2, 3, 5])).double().mean())
    assert abs(share - 9 / 16) < 0.05  # 3 boosted steps of weight 3 out of a total weight of 16


def test_fixed_seed_determinism():
    demos = make_demos()
    delays = DelayDistribution.uniform(3)
    a, b = handoff_buffer(demos, delays, batch_size=64, seed=5), handoff_buffer(demos, delays, batch_size=64, seed=5)
    other = handoff_buffer(demos, delays, batch_size=64, seed=6)
    for _ in range(3):
        ta, tb, to = a.sample(), b.sample(), other.sample()
        assert (ta == tb).all()
    assert not torch.equal(ta[keys.STEP], to[keys.STEP]) or not torch.equal(ta[keys.EPISODE], to[keys.EPISODE])
    # The sampler: a generator seeded alike draws alike; without either it seeds a private one from the global RNG.
    kw = dict(horizon=H, delays=delays)
    x = HandoffIndexSampler(demos.starts, demos.lengths, seed=5, **kw).draw(64)
    y = HandoffIndexSampler(demos.starts, demos.lengths, generator=torch.Generator().manual_seed(5), **kw).draw(64)
    assert all(torch.equal(u, v) for u, v in zip(x, y))
    torch.manual_seed(0)
    x = HandoffIndexSampler(demos.starts, demos.lengths, **kw).draw(64)
    torch.manual_seed(0)
    y = HandoffIndexSampler(demos.starts, demos.lengths, **kw).draw(64)
    assert all(torch.equal(u, v) for u, v in zip(x, y))
    with pytest.raises(ValueError, match="pass seed or generator, not both"):
        HandoffIndexSampler(demos.starts, demos.lengths, seed=0, generator=torch.Generator(), **kw)


def test_base_policy_batches_are_aligned_and_feed_flow_matching_loss():
    from rfd_torchrl.models import MixerFlowPolicy
    from rfd_torchrl.objectives.flow_matching import FlowMatchingLoss

    demos = make_demos()
    td = make_training_buffer(demos, horizon=H, batch_size=64, seed=0).sample()
    assert keys.HANDOFF not in td.keys()
    e, t = td[keys.EPISODE], td[keys.STEP]
    # o_t = [e, t, 1] and the chunk starts at a_t (code 100 e + t + 1), padding past the end.
    assert torch.equal(td[keys.OBSERVATION][:, :2], torch.stack([e, t], -1).float())
    lengths = torch.tensor(LENGTHS)[e]
    for i in range(H):
        step = torch.minimum(t + i, lengths - 1)
        assert torch.equal(td[keys.ACTION_CHUNK][:, i, 0], 100.0 * e + step + 1)
        assert torch.equal(td[keys.ACTION_IS_PAD][:, i], t + i >= lengths)
    # The d = 0 law: uniform over every stored step, and the same draws as a d = 0 handoff buffer.
    again = handoff_buffer(demos, DelayDistribution.fixed(0), batch_size=64, seed=0).sample()
    assert torch.equal(again[keys.STEP], t) and torch.equal(again[keys.DEMO_CHUNK], td[keys.ACTION_CHUNK])
    policy = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=H, width=16, depth=1)
    assert torch.isfinite(FlowMatchingLoss(policy)(td)["loss_flow"])


def test_demonstrated_chunk_equals_torchrl_action_chunk_transform():
    """B_D and its padding equal TorchRL's ActionChunkTransform over each episode (independent windowing)."""
    from torchrl.envs.transforms import ActionChunkTransform

    demos = make_demos()
    storage = handoff_buffer(demos, DelayDistribution.uniform(3)).storage
    chunker = ActionChunkTransform(chunk_size=H)
    for e in range(demos.num_episodes):
        ep = demos.episode(e)
        ref = chunker(TensorDict({"action": ep["action"][None]}, [1, ep.shape[0]]))
        for d in range(min(4, ep.shape[0])):
            t = torch.arange(d, ep.shape[0])
            td = storage.at(torch.full_like(t, e), t, d)
            assert torch.equal(td[keys.DEMO_CHUNK], ref["vla_action", "chunk"][0, t - d])
            assert torch.equal(td[keys.DEMO_IS_PAD], ref["action_is_pad"][0, t - d])


def test_sub_tensordict_observation_and_obs_key():
    eps = [
        TensorDict({"observation": {"state": torch.arange(n)[:, None].float(), "pixels": torch.zeros(n, 2, 2)},
                    "action": torch.arange(n)[:, None].float(), "other": torch.arange(n)[:, None] + 50.0}, [n])
        for n in (4, 3)
    ]
    demos = Demonstrations.from_episodes(eps, obs_keys=["observation", "other"])
    storage = handoff_buffer(demos, DelayDistribution.fixed(1), horizon=3).storage
    td = storage.at(torch.tensor([1]), torch.tensor([2]), 1)
    assert td[keys.OBS_MINUS, "state"].tolist() == [[1.0]] and td[keys.OBS_PLUS, "pixels"].shape == (1, 2, 2)
    other = handoff_buffer(demos, DelayDistribution.fixed(1), horizon=3, obs_key="other").storage
    assert other.at(torch.tensor([1]), torch.tensor([2]), 1)[keys.OBS_MINUS].tolist() == [[51.0]]


def test_buffer_rejects_bad_configuration():
    demos = make_demos()
    with pytest.raises(ValueError, match=r"d_max=5 and H \(horizon\)=5"):
        handoff_buffer(demos, DelayDistribution.fixed(5), horizon=5)
    with pytest.raises(ValueError, match="d_max=3 with s=2"):
        handoff_buffer(demos, DelayDistribution.uniform(3), horizon=8, s=2)
    with pytest.raises(ValueError, match="H=8, s=6, d_max=3"):
        handoff_buffer(demos, DelayDistribution.uniform(3), horizon=8, s=6)
    handoff_buffer(demos, DelayDistribution.uniform(3), horizon=8, s=5)
    with pytest.raises(ValueError, match=r"d=9 has probability 1 but no episode is longer than 9 steps"):
        handoff_buffer(demos, DelayDistribution.fixed(9), horizon=12)
    with pytest.raises(ValueError, match="batch_size must be an integer >= 1, got 0"):
        handoff_buffer(demos, DelayDistribution.fixed(1), batch_size=0)
    with pytest.raises(KeyError, match="pixels"):
        handoff_buffer(demos, DelayDistribution.fixed(1), obs_key="pixels")
    with pytest.raises(TypeError, match="DelayDistribution or None .* got list"):
        handoff_buffer(demos, [0.5, 0.5])
    with pytest.raises(TypeError, match="delays must be a DelayDistribution, got list"):
        HandoffIndexSampler(demos.starts, demos.lengths, horizon=5, delays=[0.5, 0.5])


def test_sampling_is_fast_on_memmap_storage(tmp_path):
    lengths = [200 + (7 * e) % 50 for e in range(250)]  # ~56k steps
    eps = [TensorDict({"observation": torch.randn(n, 16), "action": torch.randn(n, 7)}, [n]) for n in lengths]
    demos = Demonstrations.from_episodes(eps, storage_dir=tmp_path / "big")
    assert demos.is_memmap
    rb = handoff_buffer(demos, DelayDistribution.uniform(10), horizon=50, batch_size=256)
    # One intra-op thread: the gathers are tiny, and on a loaded 2-core machine a second
    # thread only adds contention (torch.searchsorted took 8 ms instead of 40 us here).
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for _ in range(3):
            rb.sample()
        start = time.perf_counter()
        for _ in range(20):
            rb.sample()
        per_batch = (time.perf_counter() - start) / 20
    finally:
        torch.set_num_threads(before)
    # ~1.5 ms on one core; generous bound for a shared 2-core machine.
    assert per_batch < 0.03, per_batch


def test_delay_laws_validate_their_bounds():
    assert torch.allclose(DelayDistribution.uniform(3, 1).probs, torch.tensor([0.0, 1 / 3, 1 / 3, 1 / 3]))
    assert DelayDistribution.fixed(2.0).max == 2  # an integral float is an integer
    with pytest.raises(ValueError, match="d_max must be an integer >= 0, got -1"):
        DelayDistribution.uniform(-1)
    with pytest.raises(ValueError, match="d_max must be an integer >= 0, got 1.5"):
        DelayDistribution.fixed(1.5)
    with pytest.raises(ValueError, match="got d_min=3 > d_max=2; swap them"):
        DelayDistribution.uniform(2, 3)
    with pytest.raises(ValueError, match="unknown delay distribution 'gauss'"):
        DelayDistribution.make("gauss", 2)
