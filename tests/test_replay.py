"""make_training_buffer, the replay buffer of every training stage: the reference routes' batches, seed for seed.

The references (the library's former direct samplers and TensorStorage route) live in ``tests/handoff_reference.py``.
"""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import ReplayBuffer, TensorStorage
from torchrl.envs.transforms import Compose

from rfd_torchrl import keys
from rfd_torchrl.data.demos import Demonstrations
from handoff_reference import (BaseBatchSampler, HandoffSampler, HandoffWindowTransform, make_handoff_buffer,
                               reference_window)
from rfd_torchrl.data.handoff import HandoffIndexSampler
from rfd_torchrl.data.replay import DemoWindowStorage, TeacherChunkTransform, TrainingReplayBuffer, make_training_buffer
from rfd_torchrl.data.teacher_bank import TeacherBank
from rfd_torchrl.delays import DelayDistribution
from rfd_torchrl.models import MixerFlowPolicy

H, OBS, A = 6, 3, 2
LENGTHS = (3, 12, 7, 1, 20, 9)  # shorter than H, of one step, longer than H: clamping and padding everywhere


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    yield


def make_demos(storage_dir=None, lengths=LENGTHS) -> Demonstrations:
    g = torch.Generator().manual_seed(0)
    eps = [TensorDict({"observation": torch.randn(n, OBS, generator=g), "action": torch.randn(n, A, generator=g)}, [n])
           for n in lengths]
    return Demonstrations.from_episodes(eps, storage_dir=storage_dir)


@pytest.fixture(scope="module")
def demos():
    return make_demos()


@pytest.fixture(scope="module")
def bank(demos, tmp_path_factory):
    vla = MixerFlowPolicy(obs_dim=OBS, action_dim=A, horizon=H, width=8, depth=1)
    return TeacherBank.build(vla, demos.data["observation"][:], num_samples=4, root=tmp_path_factory.mktemp("banks"),
                             num_steps=2, batch_size=16, progress=False)


def assert_same_batch(a: TensorDict, b: TensorDict) -> None:
    assert a.batch_size == b.batch_size
    ka, kb = set(a.keys(True, True)), set(b.keys(True, True))
    assert ka == kb, (ka ^ kb)
    for k in ka:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert torch.equal(a[k], b[k]), k


def fit_student_batches(demos, bank, *, delays, batch_size, seed, weights=None, bank_samples=None):
    """fit_student's former batch function: reference handoffs plus ``bank.sample`` at ``o+``."""
    sampler = HandoffSampler(demos, horizon=H, delays=delays, batch_size=batch_size, seed=seed, weights=weights)
    gen = torch.Generator().manual_seed(seed + 1)

    def batch():
        td = sampler.sample()
        if bank is not None:
            flat = demos.starts[td["episode"]] + td["step"]
            td.set(keys.TEACHER_CHUNK, bank.sample(flat, generator=gen, num_samples=bank_samples))
        return td

    return batch


def some_weights(demos):
    w = torch.rand(demos.num_steps, generator=torch.Generator().manual_seed(3), dtype=torch.float64) + 0.1
    w[::4] = 0.0  # zero on every 4th stored step
    return w


# -- same batches as the reference routes ------------------------------------------------------
@pytest.mark.parametrize("weighted", [False, True])
def test_base_batches_equal_base_batch_sampler(demos, weighted):
    w = some_weights(demos) if weighted else None
    rb = make_training_buffer(demos, horizon=H, batch_size=16, seed=7, weights=w)
    ref = BaseBatchSampler(demos, horizon=H, batch_size=16, seed=7, weights=w)
    assert isinstance(rb, ReplayBuffer) and len(rb) == demos.num_steps
    for _ in range(5):
        assert_same_batch(rb.sample(), ref.sample())


@pytest.mark.parametrize("delays", [DelayDistribution.uniform(3), DelayDistribution.exponential(5),
                                    DelayDistribution.fixed(2)])
@pytest.mark.parametrize("weighted", [False, True])
def test_handoff_batches_equal_handoff_sampler(demos, delays, weighted):
    w = some_weights(demos) if weighted else None
    rb = make_training_buffer(demos, horizon=H, delays=delays, batch_size=32, seed=3, weights=w)
    ref = HandoffSampler(demos, horizon=H, delays=delays, batch_size=32, seed=3, weights=w)
    for _ in range(5):
        assert_same_batch(rb.sample(), ref.sample())


@pytest.mark.parametrize("bank_samples", [None, 2])
def test_rfd_batches_equal_fit_student_batches(demos, bank, bank_samples):
    delays = DelayDistribution.uniform(3)
    w = some_weights(demos)
    rb = make_training_buffer(demos, horizon=H, delays=delays, batch_size=32, seed=5, weights=w, bank=bank,
                              bank_samples=bank_samples)
    ref = fit_student_batches(demos, bank, delays=delays, batch_size=32, seed=5, weights=w, bank_samples=bank_samples)
    for _ in range(5):
        a = rb.sample()
        assert_same_batch(a, ref())
    if bank_samples is not None:  # only the first m chunks were eligible: B_V is one of them
        flat = demos.starts[a["episode"]] + a["step"]
        first = bank.chunks[flat][:, :bank_samples]
        assert (first == a[keys.TEACHER_CHUNK][:, None]).flatten(2).all(-1).any(-1).all()


def test_base_batches_with_a_bank_get_b_v_at_o_t(demos, bank):
    rb = make_training_buffer(demos, horizon=H, batch_size=16, seed=2, bank=bank)
    ref, gen = BaseBatchSampler(demos, horizon=H, batch_size=16, seed=2), torch.Generator().manual_seed(3)
    for _ in range(3):
        b = ref.sample()
        b.set(keys.TEACHER_CHUNK, bank.sample(demos.starts[b["episode"]] + b["step"], generator=gen))
        assert_same_batch(rb.sample(), b)


def test_memmap_and_sub_tensordict_observations(tmp_path):
    delays = DelayDistribution.uniform(2)
    memmap = make_demos(tmp_path / "demos")
    assert memmap.is_memmap
    for rb, ref in ((make_training_buffer(memmap, horizon=H, delays=delays, batch_size=8, seed=0),
                     HandoffSampler(memmap, horizon=H, delays=delays, batch_size=8, seed=0)),
                    (make_training_buffer(memmap, horizon=H, batch_size=8, seed=0),
                     BaseBatchSampler(memmap, horizon=H, batch_size=8, seed=0))):
        for _ in range(3):
            assert_same_batch(rb.sample(), ref.sample())
    eps = [TensorDict({"observation": {"state": torch.arange(n)[:, None].float(), "pixels": torch.zeros(n, 2, 2)},
                       "action": torch.arange(n)[:, None].float()}, [n]) for n in (4, 3, 8)]
    nested = Demonstrations.from_episodes(eps)
    rb = make_training_buffer(nested, horizon=3, delays=delays, batch_size=8, seed=0)
    ref = HandoffSampler(nested, horizon=3, delays=delays, batch_size=8, seed=0)
    for _ in range(3):
        assert_same_batch(rb.sample(), ref.sample())
    base = make_training_buffer(nested, horizon=3, batch_size=8, seed=0).sample()
    assert base["observation", "pixels"].shape == (8, 2, 2)
    assert torch.equal(base["observation", "state"][:, 0], base["step"].float())


def test_window_equals_the_reference_window(demos):
    sampler = HandoffIndexSampler(demos.starts, demos.lengths, horizon=H, delays=DelayDistribution.uniform(3), seed=0)
    for d in range(4):
        e, t = sampler.valid_pairs(d)
        dd = torch.full_like(e, d)
        assert torch.equal(sampler.window(e, t, dd), reference_window(sampler, e, t, dd))


@pytest.mark.parametrize("delays", [None, DelayDistribution.uniform(3)])
def test_storage_at_equals_the_sampled_batch_and_the_reference_gather(demos, delays):
    rb = make_training_buffer(demos, horizon=H, delays=delays, batch_size=32, seed=6)
    td = rb.sample()
    d = torch.zeros_like(td["step"]) if delays is None else td[keys.DELAY]
    assert_same_batch(rb.storage.at(td["episode"], td["step"], d), td)
    if delays is not None:
        ref = HandoffSampler(demos, horizon=H, delays=delays, batch_size=1, seed=0)
        for d in range(4):
            e, t = ref.valid_pairs(d)
            assert_same_batch(rb.storage.at(e, t, d), ref.gather(e, t, d))


def test_storage_at_rejects_invalid_handoffs(demos):
    storage = make_training_buffer(demos, horizon=H, delays=DelayDistribution.uniform(2), batch_size=2).storage
    with pytest.raises(IndexError, match=r"invalid \(episode, t, d\): \[\(1, 1, 2\)\]"):
        storage.at(torch.tensor([0, 1]), torch.tensor([2, 1]), 2)  # t < d
    with pytest.raises(IndexError, match=r"\(0, 3, 0\)"):
        storage.at(torch.tensor([0]), torch.tensor([3]), 0)  # t past the end of a 3-step episode
    with pytest.raises(ValueError, match=r"d_max=2\], got \[3\]; build the storage with a larger d_max"):
        storage.at(torch.tensor([1]), torch.tensor([5]), 3)
    with pytest.raises(IndexError, match=r"\[0, 6\), got \[6\]"):
        storage.at(torch.tensor([6]), torch.tensor([0]), 0)
    with pytest.raises(ValueError, match=r"same length, got \(2,\), \(1,\)"):
        storage.at(torch.tensor([0, 1]), torch.tensor([0]), 0)
    base = make_training_buffer(demos, horizon=H, batch_size=2).storage
    with pytest.raises(ValueError, match=r"got \[1\].*base batches have d = 0"):
        base.at(torch.tensor([1]), torch.tensor([5]), 1)


# -- sampling law ---------------------------------------------------------------------------
@pytest.mark.parametrize("delays", [None, DelayDistribution.uniform(3)])
def test_zero_weight_steps_are_never_drawn_as_o_plus(demos, delays):
    w = torch.ones(demos.num_steps, dtype=torch.float64)
    zero = torch.tensor([1, 5, 6, 14, 30, 31, 40, 51])  # stored steps of several episodes
    w[zero] = 0.0
    rb = make_training_buffer(demos, horizon=H, delays=delays, batch_size=512, seed=1, weights=w)
    seen = torch.zeros(demos.num_steps, dtype=torch.bool)
    for _ in range(4):
        td = rb.sample()
        seen[demos.starts[td["episode"]] + td["step"]] = True
    assert not seen[zero].any()
    assert seen.sum() >= demos.num_steps - zero.numel() - 2 * len(LENGTHS)  # the rest is drawn (t >= d aside)


# -- teacher chunks -------------------------------------------------------------------------
def test_teacher_chunks_equal_bank_sample_with_the_same_generator(demos, bank):
    tr = TeacherChunkTransform(bank, demos.starts, seed=11, num_samples=3)
    gen = torch.Generator().manual_seed(11)
    g = torch.Generator().manual_seed(0)
    for _ in range(4):
        e = torch.randint(0, demos.num_episodes, (64,), generator=g)
        t = (torch.rand(64, generator=g) * demos.lengths[e]).long()
        td = tr(TensorDict({"episode": e, "step": t}, [64]))
        expected = bank.sample(demos.starts[e] + t, generator=gen, num_samples=3)
        assert td[keys.TEACHER_CHUNK].dtype == expected.dtype and torch.equal(td[keys.TEACHER_CHUNK], expected)


def test_teacher_chunk_transform_after_handoff_window_transform(demos, bank):
    """The transform also serves a TensorStorage route (the reference HandoffWindowTransform in a Compose)."""
    delays = DelayDistribution.uniform(3)
    sampler = HandoffIndexSampler(demos.starts, demos.lengths, horizon=H, delays=delays, seed=2)
    view = demos.data.select("observation", "action", "episode", "step")
    rb = ReplayBuffer(storage=TensorStorage(view), sampler=sampler, batch_size=16,
                      transform=Compose(HandoffWindowTransform(horizon=H, d_max=3),
                                        TeacherChunkTransform(bank, demos.starts, seed=3)))
    ref = fit_student_batches(demos, bank, delays=delays, batch_size=16, seed=2)
    for _ in range(3):
        assert_same_batch(rb.sample(), ref())


# -- generator state ------------------------------------------------------------------------
@pytest.mark.parametrize("with_bank", [False, True])
def test_rng_state_round_trip(demos, bank, with_bank):
    rb = make_training_buffer(demos, horizon=H, delays=DelayDistribution.uniform(3), batch_size=16, seed=0,
                              bank=bank if with_bank else None)
    assert isinstance(rb, TrainingReplayBuffer)
    assert set(rb.generators) == ({"sampler", "teacher"} if with_bank else {"sampler"})
    assert rb.generators["sampler"] is rb.sampler.generator
    rb.sample()
    state = {k: v.clone() for k, v in rb.rng_state().items()}
    first = [rb.sample() for _ in range(3)]
    rb.set_rng_state(state)
    for a in first:
        assert_same_batch(a, rb.sample())
    # the states are plain tensors: a checkpoint restores them into a fresh buffer too
    fresh = make_training_buffer(demos, horizon=H, delays=DelayDistribution.uniform(3), batch_size=16, seed=99,
                                 bank=bank if with_bank else None)
    fresh.set_rng_state(state)
    assert_same_batch(first[0], fresh.sample())
    with pytest.raises(ValueError, match="exactly the generators"):
        rb.set_rng_state({"other": state["sampler"]})


# -- errors ---------------------------------------------------------------------------------
def test_bad_arguments_raise(demos, bank, tmp_path):
    kw = dict(horizon=H, batch_size=4)
    with pytest.raises(TypeError, match="Demonstrations"):
        make_training_buffer("demos", **kw)
    with pytest.raises(TypeError, match="DelayDistribution"):
        make_training_buffer(demos, delays=3, **kw)
    with pytest.raises(ValueError, match=r"need d_max < H .* got d_max=6 and H \(horizon\)=6; use a longer chunk"):
        make_training_buffer(demos, delays=DelayDistribution.uniform(6), **kw)
    with pytest.raises(ValueError, match=r"need 0 <= d <= s .* got d_max=3 with s=2 \(make_training_buffer\)"):
        make_training_buffer(demos, delays=DelayDistribution.uniform(3), s=2, **kw)
    with pytest.raises(ValueError, match=r"got H=6, s=4, d_max=3 \(make_training_buffer\)"):
        make_training_buffer(demos, delays=DelayDistribution.uniform(3), s=4, **kw)
    with pytest.raises(ValueError, match=r"s \(executed actions per chunk\) must be an integer >= 1, got 0"):
        make_training_buffer(demos, s=0, **kw)
    make_training_buffer(demos, delays=DelayDistribution.uniform(3), s=3, **kw)  # s + d_max = H
    with pytest.raises(ValueError, match=r"got d_max=6 and H \(horizon\)=6"):
        DemoWindowStorage(demos, horizon=H, d_max=6)
    with pytest.raises(ValueError, match="batch_size must be an integer >= 1, got 0"):
        make_training_buffer(demos, horizon=H, batch_size=0)
    with pytest.raises(ValueError, match="seed must be an integer >= 0, got -1"):
        make_training_buffer(demos, seed=-1, **kw)
    with pytest.raises(ValueError, match=f"weights must be {demos.num_steps} .* got 3 values"):
        make_training_buffer(demos, weights=torch.ones(3), **kw)
    with pytest.raises(KeyError, match="'pixels'"):
        make_training_buffer(demos, obs_key="pixels", **kw)
    with pytest.raises(ValueError, match="bank_samples=2 needs a teacher bank"):
        make_training_buffer(demos, bank_samples=2, **kw)
    with pytest.raises(TypeError, match="TeacherBank, got Tensor"):
        make_training_buffer(demos, bank=torch.zeros(3), **kw)
    with pytest.raises(ValueError, match=r"num_samples must be in \[1, M=4\], got 5"):
        make_training_buffer(demos, bank=bank, bank_samples=5, **kw)
    with pytest.raises(ValueError, match=r"H=5, A=2\] chunks .* got \[52, 4, 6, 2\]"):
        make_training_buffer(demos, horizon=5, batch_size=4, bank=bank)
    short = make_demos(lengths=(3, 4))
    with pytest.raises(ValueError, match=r"num_steps=7.* got \[52, 4, 6, 2\]"):
        make_training_buffer(short, bank=bank, **kw)
    vla = MixerFlowPolicy(obs_dim=OBS, action_dim=A, horizon=H, width=8, depth=1)
    partial = TeacherBank.build(vla, torch.randn(40, OBS), num_samples=2, root=tmp_path, batch_size=8, progress=False,
                                max_batches=1)
    with pytest.raises(RuntimeError, match="incomplete"):
        TeacherChunkTransform(partial, demos.starts, seed=0)
    with pytest.raises(ValueError, match="pass seed or generator, not both"):
        TeacherChunkTransform(bank, demos.starts, seed=0, generator=torch.Generator())
    with pytest.raises(ValueError, match="starts must be a 1-d integer tensor"):
        TeacherChunkTransform(bank, torch.zeros(2, 2), seed=0)
    with pytest.raises(ValueError, match="base-policy batches have d = 0: got d_max=2"):
        DemoWindowStorage(demos, horizon=H, d_max=2, base=True)
    rb = make_training_buffer(demos, **kw)
    with pytest.raises(RuntimeError, match="read-only"):
        rb.extend(demos.data[:2].clone())
    # other indices still read the stored steps, as a TensorStorage
    assert torch.equal(rb.storage.get(torch.tensor([0, 4]))["action"], demos.actions[[0, 4]])


def test_reference_routes_agree_with_weights(demos):
    """The two references agree with each other too (make_handoff_buffer passes the weights through)."""
    w = some_weights(demos)
    delays = DelayDistribution.uniform(3)
    rb = make_handoff_buffer(demos, horizon=H, delays=delays, batch_size=32, seed=4, weights=w)
    ref = HandoffSampler(demos, horizon=H, delays=delays, batch_size=32, seed=4, weights=w)
    for _ in range(3):
        assert_same_batch(rb.sample(), ref.sample())


# -- chunks cut at events (the base policy's ``event_cut``) -----------------------------------
def demos_with_events() -> Demonstrations:
    g = torch.Generator().manual_seed(1)
    eps = []
    for n in LENGTHS:
        ev = torch.rand(n, generator=g) < 0.2
        eps.append(TensorDict({"observation": torch.randn(n, OBS, generator=g), "action": torch.randn(n, A, generator=g),
                               "info": {"event": ev[:, None]}}, [n]))
    eps[4]["info", "event"][[3, 4, 19]] = True  # back-to-back events and one on the last step
    return Demonstrations.from_episodes(eps)


def split_after_events(demos: Demonstrations) -> Demonstrations:
    """The reference: each episode split after every flagged step (the same stored steps, in order)."""
    segments = []
    for e in range(demos.num_episodes):
        ep = demos.episode(e)
        cuts = [0] + [t + 1 for t in ep["info", "event"].reshape(-1).nonzero().flatten().tolist()] + [ep.shape[0]]
        segments += [ep[a:b].clone() for a, b in zip(cuts[:-1], cuts[1:]) if b > a]
    return Demonstrations.from_episodes(segments)


def test_cut_chunks_stop_at_the_next_event_like_a_reference_loop():
    demos = demos_with_events()
    storage = DemoWindowStorage(demos, horizon=H, base=True, cut_key=("info", "event"))
    sampler = HandoffIndexSampler(demos.starts, demos.lengths, horizon=H, delays=DelayDistribution.fixed(0), seed=0)
    for e in range(demos.num_episodes):
        ep = demos.episode(e)
        flags = ep["info", "event"].reshape(-1).tolist()
        n = len(flags)
        for t in range(n):
            t_e = next((j for j in range(t, n) if flags[j]), n - 1)  # the chunk's last action: an event's step or the end
            want = torch.stack([ep["action"][min(t + i, t_e)] for i in range(H)])
            td = storage.get(sampler.window(torch.tensor([e]), torch.tensor([t]), torch.tensor([0])))
            assert torch.equal(td[keys.ACTION_CHUNK][0], want), (e, t)
            assert td[keys.ACTION_IS_PAD][0].tolist() == [t + i > t_e for i in range(H)], (e, t)
            assert torch.equal(td[keys.OBSERVATION][0], ep["observation"][t])


def test_cut_chunks_equal_the_chunks_of_episodes_split_after_their_events():
    demos = demos_with_events()
    split = split_after_events(demos)
    assert split.num_steps == demos.num_steps and split.num_episodes > demos.num_episodes
    idx = torch.arange(demos.num_steps)  # the same stored steps in the same order: row i is step i in both
    cut = DemoWindowStorage(demos, horizon=H, base=True, cut_key=("info", "event"))
    plain = DemoWindowStorage(split, horizon=H, base=True)
    zero = torch.zeros(len(idx), dtype=torch.long)

    def windows(d):
        s = HandoffIndexSampler(d.starts, d.lengths, horizon=H, delays=DelayDistribution.fixed(0), seed=0)
        e = torch.repeat_interleave(torch.arange(d.num_episodes), d.lengths)
        return s.window(e, idx - d.starts[e], zero)

    a, b = cut.get(windows(demos)), plain.get(windows(split))
    for k in (keys.ACTION_CHUNK, keys.ACTION_IS_PAD, keys.OBSERVATION):
        assert torch.equal(a[k], b[k]), k
    # without events to cut at, the batches are the uncut ones
    quiet = Demonstrations.from_episodes([demos.episode(e).clone().set(("info", "event"), torch.zeros(n, 1, dtype=torch.bool))
                                          for e, n in enumerate(LENGTHS)])
    w = windows(quiet)
    a, b = DemoWindowStorage(quiet, horizon=H, base=True, cut_key=("info", "event")).get(w), \
        DemoWindowStorage(quiet, horizon=H, base=True).get(w)
    assert_same_batch(a, b)


def test_cut_key_errors_name_the_problem():
    demos = demos_with_events()
    with pytest.raises(ValueError, match="handoff tuples"):
        DemoWindowStorage(demos, horizon=H, d_max=2, cut_key=("info", "event"))
    with pytest.raises(KeyError, match="'hazard'"):
        DemoWindowStorage(demos, horizon=H, base=True, cut_key="hazard")


def test_event_cut_trains_the_base_policy_as_on_episodes_split_after_their_events():
    from rfd_torchrl.training.fit import TrainSettings, fit_base_policy

    demos = demos_with_events()
    split = split_after_events(demos)

    def fit(d, cut):
        torch.manual_seed(0)
        policy = MixerFlowPolicy(obs_dim=OBS, action_dim=A, horizon=H, width=8, depth=1)
        fit_base_policy(policy, d, TrainSettings(steps=4, batch_size=8, event_cut=cut), progress=False,
                        event_key=("info", "event"))
        return policy.state_dict()

    cut, ref, uncut = fit(demos, True), fit(split, False), fit(demos, False)
    assert all(torch.equal(cut[k], ref[k]) for k in cut)
    assert not all(torch.equal(cut[k], uncut[k]) for k in cut)  # the cut changed what was learned
    with pytest.raises(ValueError, match="event_cut=True needs the task's event_key"):
        fit_base_policy(MixerFlowPolicy(obs_dim=OBS, action_dim=A, horizon=H, width=8, depth=1), demos,
                        TrainSettings(steps=1, batch_size=8, event_cut=True), progress=False)
