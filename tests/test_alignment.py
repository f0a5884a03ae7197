"""Distribution-alignment states and metric (paper Sec. 5.1), against hand-written references."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import TransformedEnv

from rfd_torchrl import keys
from rfd_torchrl.data.demos import Demonstrations
from rfd_torchrl.envs.delay import DelayTransform
from envs import IntegratorEnv
from rfd_torchrl.eval.alignment import (
    HANDOFF_KEYS,
    VLAPlanActor,
    demonstration_states,
    rollout_states,
    support_alignment,
)
from rfd_torchrl.models import MixerFlowPolicy
from rfd_torchrl.modules.proposers import NaiveAsyncProposer, SynchronousProposer

A, H, S, OBS = 2, 8, 3, 2


def make_vla(obs_dim=OBS):
    torch.manual_seed(0)
    return MixerFlowPolicy(obs_dim=obs_dim, action_dim=A, horizon=H, width=8, depth=1).eval()


def gen(seed):
    return torch.Generator().manual_seed(seed)


def integrator(n):
    return IntegratorEnv(n, OBS, max_steps=10, init_scale=1.0, success_tol=0.0, fail_bound=100.0)


# -- demonstration states ---------------------------------------------------------------
def test_demonstration_states_previous_plan_is_the_demonstrated_chunk():
    L, d = 12, 3
    t_axis = torch.arange(float(L))
    demos = Demonstrations.from_episodes([TensorDict({"observation": torch.stack([t_axis, -t_axis], -1),
                                                      "action": torch.stack([t_axis, 100 + t_axis], -1)}, [L])])
    td = demonstration_states(demos, delay=d, horizon=H, num_states=40, seed=1)
    assert td[keys.DELAY].tolist() == [d] * 40
    for b in range(40):
        t = int(td[keys.OBS_PLUS][b, 0])  # o_t = t: the handoff time, read from the data itself
        assert int(td[keys.OBS_MINUS][b, 0]) == t - d
        for i in range(H):
            step = min(t - d + i, L - 1)  # the demonstration's action at t - d + i, its last one past the end
            assert td[keys.PREV_CHUNK][b, i].tolist() == [step, 100 + step]
            assert bool(td[keys.PREV_VALID][b, i]) == (t - d + i < L)
        for i in range(d):
            assert td[keys.PREFIX][b, i].tolist() == [t - d + i, 100 + t - d + i]
    assert not bool(td[keys.PREV_VALID].all())  # some chunks run past an episode's end
    again = demonstration_states(demos, delay=d, horizon=H, num_states=40, seed=1)
    assert torch.equal(again[keys.PREV_CHUNK], td[keys.PREV_CHUNK])


def test_demonstration_states_are_the_former_samplers_states():
    """The states (hence the alignment numbers) are those of the former HandoffSampler route, seed for seed."""
    from handoff_reference import HandoffSampler
    from rfd_torchrl.delays import DelayDistribution

    g = gen(0)
    eps = [TensorDict({"observation": torch.randn(n, OBS, generator=g), "action": torch.randn(n, A, generator=g)}, [n])
           for n in (5, 14, 9)]
    demos = Demonstrations.from_episodes(eps)
    for d, seed in ((0, 0), (2, 3)):
        td = demonstration_states(demos, delay=d, horizon=H, num_states=32, seed=seed)
        ref = HandoffSampler(demos, horizon=H, delays=DelayDistribution.fixed(d), batch_size=32, seed=seed).sample()
        assert set(td.keys(True, True)) == set(ref.keys(True, True)) | {keys.PREV_CHUNK, keys.PREV_VALID}
        for k in ref.keys(True, True):
            assert torch.equal(td[k], ref[k]), k
        assert torch.equal(td[keys.PREV_CHUNK], ref[keys.DEMO_CHUNK])


# -- the VLA's own plan through the delay transform -------------------------------------------
def test_vla_plan_actor_executes_the_synchronous_segment_behind_the_prefix():
    vla = make_vla()
    B = 4
    d = torch.tensor([0, 1, 2, 3])
    prefix = torch.randn(B, 3, A)
    td = TensorDict({keys.OBS_PLUS: torch.randn(B, OBS), keys.OBS_MINUS: torch.randn(B, OBS), keys.PREFIX: prefix,
                     keys.DELAY: d}, [B])
    chunk = VLAPlanActor(vla, generator=gen(5))(td.copy())[keys.ACTION_CHUNK]
    sync = SynchronousProposer(vla, num_samples=1, generator=gen(5))(td.copy())[keys.PROPOSALS][:, 0]
    for b in range(B):
        db = int(d[b])
        for i in range(H):
            expected = prefix[b, i] if i < db else sync[b, i - db]
            assert torch.equal(chunk[b, i], expected), (b, i)


# -- rollout states: the closed loop's collection path --------------------------------------
def reference_rollout_states(vla, *, delay, num_states, num_envs, seed, steps=15):
    """A plain ``env.rollout`` with auto-reset; keeps the next handoff of every env that goes on."""
    base = integrator(num_envs)
    base.set_seed(seed)
    env = TransformedEnv(base, DelayTransform(delay, s=S, H=H, seed=seed))
    actor = VLAPlanActor(vla, generator=gen(seed))
    with torch.no_grad():
        nxt = env.rollout(steps, actor, break_when_any_done=False)["next"]  # [E, T]
    kept, total = [], 0
    for t in range(steps):
        for e in range(num_envs):
            if not bool(nxt["done"][e, t].any()):
                kept.append(nxt[e, t].select(*HANDOFF_KEYS))
                total += 1
        if total >= num_states:
            break
    assert total >= num_states, f"the reference needs more than {steps} macro-steps"
    states = torch.stack(kept)
    return states[torch.randperm(len(states), generator=gen(seed))[:num_states]]


def test_rollout_states_match_a_plain_rollout_and_ignore_the_global_generator():
    vla = make_vla()
    kw = dict(delay=2, num_states=30, num_envs=5, seed=4)
    torch.manual_seed(123)
    states = rollout_states(integrator, vla, s=S, horizon=H, **kw)
    ref = reference_rollout_states(vla, **kw)
    assert states.batch_size == torch.Size([30])
    for key in HANDOFF_KEYS:
        assert torch.equal(states[key], ref[key]), key
    # only handoffs inside an episode: a previous plan exists (at a reset PREV_VALID is all False)
    assert bool(states[keys.PREV_VALID][:, 0].all())
    torch.manual_seed(999)  # another global state: the same states
    again = rollout_states(integrator, vla, s=S, horizon=H, **kw)
    assert all(torch.equal(again[k], states[k]) for k in HANDOFF_KEYS)
    other = rollout_states(integrator, vla, s=S, horizon=H, **dict(kw, seed=5))
    assert not torch.equal(other[keys.OBS_MINUS], states[keys.OBS_MINUS])


def test_rollout_states_validation():
    with pytest.raises(ValueError, match="0"):
        rollout_states(integrator, make_vla(), delay=1, s=S, horizon=H, num_states=0, num_envs=2)


# -- support alignment -----------------------------------------------------------------------
class ShiftedVLA(TensorDictModuleBase):
    """``K`` VLA chunks at ``o+`` behind the prefix: the executed segment ``B~[d:d+s]`` is ``B_VLA[0:s]``."""

    def __init__(self, vla, num_samples, generator):
        super().__init__()
        self.sync = SynchronousProposer(vla, num_samples=num_samples, generator=generator)
        self.in_keys, self.out_keys = [keys.OBS_PLUS, keys.DELAY], [keys.PROPOSALS]

    def forward(self, td):
        chunks = self.sync(td.copy())[keys.PROPOSALS]  # [B, K, H, A]
        out = torch.zeros_like(chunks)
        for b, db in enumerate(td[keys.DELAY].tolist()):
            out[b, :, db:] = chunks[b, :, : H - db]
        return td.set(keys.PROPOSALS, out)


def test_support_alignment_pairs_proposals_with_the_vla_banks():
    vla = make_vla()
    n, M, seed = 6, 16, 3
    states = TensorDict({keys.OBS_MINUS: torch.randn(n, OBS), keys.OBS_PLUS: torch.randn(n, OBS),
                         keys.DELAY: torch.tensor([0, 1, 2, 3, 4, 5])}, [n])
    # "bank" draws exactly the support bank (same generator seed) and shifts it behind the prefix: its
    # executed segments are the bank itself, so precision is 1 and recall equals the VLA's self-coverage.

    def proposers():
        return {"bank": ShiftedVLA(vla, M, gen(seed)), "naive": NaiveAsyncProposer(vla, num_samples=M, generator=gen(7))}

    torch.manual_seed(0)
    out = support_alignment(proposers(), vla, states, s=S, num_vla_samples=M, k=1, seed=seed, block=4,
                            progress=False, keep_samples=2)
    bank = out["bank"]
    assert bank["precision"].tolist() == [1.0] * n
    assert torch.equal(bank["recall"], bank["self_coverage"]) and bool((bank["self_coverage"] < 1).any())
    assert not torch.equal(out["naive"]["precision"], bank["precision"])
    assert torch.equal(out["_samples"]["bank"], out["_samples"]["vla"]) and out["_samples"]["vla"].shape == (2, M, S, A)
    # Seeded by its arguments, not by the global generator.
    torch.manual_seed(1)
    again = support_alignment(proposers(), vla, states, s=S, num_vla_samples=M, k=1, seed=seed, block=4,
                              progress=False)
    for name in ("bank", "naive"):
        for metric in ("precision", "recall", "self_coverage"):
            assert torch.equal(again[name][metric], out[name][metric]), (name, metric)
