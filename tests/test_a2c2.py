"""A2C2 (Sendai et al. 2025): training pairs by hand, a head that learns, and the per-step hook in the delay transform."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv

from rfd_torchrl import keys
from rfd_torchrl.data.demos import Demonstrations, record_demonstrations
from rfd_torchrl.envs import DelayTransform, TraceDelay
from rfd_torchrl.models import MixerFlowPolicy
from rfd_torchrl.modules.a2c2 import A2C2Correction, CorrectionHead
from rfd_torchrl.objectives.a2c2 import A2C2_BASE_ACTION, A2C2_TARGET, A2C2_VALID, A2C2Loss
from rfd_torchrl.pipeline.methods import make_actor
from rfd_torchrl.tasks.embedded import EmbeddedDemonstrator, EmbeddedEnv, EmbeddedEnvConfig
from rfd_torchrl.training import TrainSettings, fit_base_policy
from rfd_torchrl.training.a2c2 import A2C2PairSampler, a2c2_pairs, fit_a2c2

H, S, A, OBS = 8, 3, 2, 7
CONFIG = EmbeddedEnvConfig(max_steps=60)


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


# -- (a) the pairs, by hand --------------------------------------------------------------
def _tiny_demos():
    """Episode ``e`` step ``t``: ``o = 10 e + t``, ``a = 100 e + t``; lengths 4 and 3."""
    eps = [TensorDict({"observation": (10.0 * e + torch.arange(n).float())[:, None],
                       "action": (100.0 * e + torch.arange(n).float())[:, None]}, [n]) for e, n in ((0, 4), (1, 3))]
    return Demonstrations.from_episodes(eps)


def _stand_in_vla(obs):
    """A deterministic "VLA": the chunk planned at ``o`` is ``B~[i] = o + 0.5 i`` (3 positions)."""
    return obs[:, None, :] + 0.5 * torch.arange(3.0).view(1, 3, 1)


def test_pairs_equal_a_hand_computed_example():
    demos = _tiny_demos()
    starts, positions = torch.tensor([0, 2, 5]), torch.tensor([2, 1, 2])  # flat 5 = episode 1, t = 1
    td = a2c2_pairs(demos, starts, positions, _stand_in_vla(demos.data["observation"][starts]))
    # (t0=0, k=2): o_2 = 2, B~[2] = 0 + 1.0, a_2 = 2 | (t0=2, k=1): o_3 = 3, B~[1] = 2.5, a_3 = 3
    # (episode 1, t0=1, k=2): t0 + k = 3 is past the episode (length 3): masked
    assert td["observation"].flatten().tolist()[:2] == [2.0, 3.0]
    assert td[A2C2_BASE_ACTION].flatten().tolist() == [1.0, 2.5, 12.0]
    assert td[A2C2_TARGET].flatten().tolist()[:2] == [2.0, 3.0]
    assert td[keys.CHUNK_POSITION].tolist() == [2, 1, 2]
    assert td[A2C2_VALID].tolist() == [True, True, False]
    head = CorrectionHead(1, 1, 3, hidden=(4,))  # zero head, unit scale: the loss is the targets' mean square
    assert A2C2Loss(head)(td)["loss_a2c2"].item() == pytest.approx((1.0 ** 2 + 0.5 ** 2) / 2)
    head.set_stats(action_loc=torch.tensor([7.0]), action_scale=torch.tensor([2.0]))  # targets (a - B~) / 2
    assert A2C2Loss(head)(td)["loss_a2c2"].item() == pytest.approx((0.5 ** 2 + 0.25 ** 2) / 2)


def test_an_image_and_state_observation_gives_the_vla_everything_and_the_head_its_state():
    """LIBERO's layout: the VLA's chunks are sampled from the whole observation, the head reads one vector entry."""
    obs = TensorDict({"state": torch.arange(4.0)[:, None] * torch.ones(4, 2), "image": torch.zeros(4, 3, 2, 2)}, [4])
    demos = Demonstrations.from_episodes([TensorDict({"observation": obs, "action": torch.arange(4.0)[:, None]}, [4])])
    seen = []

    def chunk_fn(observation):
        seen.append(observation)
        return torch.zeros(observation.batch_size[0], 3, 1)

    sampler = A2C2PairSampler(demos, chunk_fn, horizon=3, batch_size=5, head_key=("observation", "state"),
                              generator=torch.Generator().manual_seed(0))
    td = sampler(0)
    assert isinstance(seen[0], TensorDict) and set(seen[0].keys()) == {"state", "image"}
    step = torch.minimum(td[keys.CHUNK_POSITION] + seen[0]["state"][:, 0].long(), torch.tensor(3))
    assert torch.equal(td["observation"][:, 0], step.float())  # o_{t0 + k}'s state (episode of 4 steps: clipped)
    with pytest.raises(ValueError, match="not a tensor; name a vector entry with head_key="):
        a2c2_pairs(demos, torch.tensor([0]), torch.tensor([0]), torch.zeros(1, 3, 1))


@pytest.mark.parametrize("delays", [None, (1, 2)])
def test_sampled_pairs_follow_the_definition(delays):
    demos = _tiny_demos()
    sampler = A2C2PairSampler(demos, _stand_in_vla, horizon=3, batch_size=400, delays=delays, s=1,
                              generator=torch.Generator().manual_seed(0))
    td = sampler(0)
    k = td[keys.CHUNK_POSITION]
    allowed = {0, 1, 2} if delays is None else {1, 2}
    assert set(k.tolist()) == allowed
    base, obs, valid = td[A2C2_BASE_ACTION][:, 0], td["observation"][:, 0], td[A2C2_VALID]
    o_start = base - 0.5 * k  # the stand-in's chunk at o_{t0}, read back
    episode, t0 = (o_start // 10).long(), o_start % 10
    lengths = torch.tensor([4, 3])[episode]
    assert torch.equal(valid, t0 + k < lengths)
    assert torch.equal(obs[valid], (o_start + k)[valid])  # o_{t0+k}
    assert torch.equal(td[A2C2_TARGET][:, 0][valid], (o_start + k + 90 * episode)[valid])  # a_{t0+k}
    assert valid.any() and (~valid).any()


# -- (b) a head that learns on embedded-env demonstrations --------------------------------
@pytest.fixture(scope="module")
def trained():
    torch.set_num_threads(1)
    env = EmbeddedEnv(CONFIG, num_envs=4, seed=0)
    demos = record_demonstrations(env, EmbeddedDemonstrator(env, seed=0), 8, max_steps=60, seed=0, progress=False)
    torch.manual_seed(0)
    vla = MixerFlowPolicy(obs_dim=OBS, action_dim=A, horizon=H, width=16, depth=1, patch=2, time_dim=4)
    vla, _ = fit_base_policy(vla, demos, TrainSettings(steps=40, batch_size=32), progress=False)
    head = CorrectionHead(OBS, A, H, hidden=(64, 64))
    head, history = fit_a2c2(head, vla, demos, horizon=H, steps=300, batch_size=128, lr=3e-3, seed=0, num_steps=4,
                             episodes=torch.arange(6), log_every=50, progress=False)
    return demos, vla, head, history


def test_the_head_beats_the_zero_correction_on_held_out_episodes(trained):
    demos, vla, head, history = trained
    from rfd_torchrl.training.a2c2 import vla_chunk_fn

    held_out = A2C2PairSampler(demos, vla_chunk_fn(vla, num_steps=4, generator=torch.Generator().manual_seed(1)),
                               horizon=H, batch_size=2000, generator=torch.Generator().manual_seed(1),
                               episodes=torch.tensor([6, 7]))(0)
    zero = CorrectionHead(OBS, A, H, hidden=(4,))
    zero.load_state_dict({k: v for k, v in head.state_dict().items() if "net" not in k}, strict=False)
    with torch.no_grad():
        trained_loss = A2C2Loss(head)(held_out)["loss_a2c2"].item()
        baseline = A2C2Loss(zero)(held_out)["loss_a2c2"].item()
    assert baseline > 0.05
    assert trained_loss < 0.6 * baseline, (trained_loss, baseline)
    assert history[-1]["loss_a2c2"] < history[0]["loss_a2c2"]


# -- (c, d) through the delay transform --------------------------------------------------
class _RecordingEnv(EmbeddedEnv):
    """Logs the action each step receives."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.sent = []

    def _step(self, tensordict):
        self.sent.append(tensordict["action"].clone())
        return super()._step(tensordict)


class _Spy:
    """Wraps a step module; logs (observation, base action, position, chunk, returned action)."""

    def __init__(self, module):
        self.module, self.seen = module, []

    def __call__(self, td):
        obs, base = td["observation"].clone(), td["action"].clone()
        pos, chunk = td[keys.CHUNK_POSITION].clone(), td[keys.ACTION_CHUNK].clone()
        out = self.module(td)
        self.seen.append((obs, base, pos, chunk, out["action"].clone()))
        return out


def _run(vla, step_module, macro_steps=5):
    env = _RecordingEnv(CONFIG, num_envs=2, seed=3)
    tenv = TransformedEnv(env, DelayTransform(TraceDelay([2, 1, 2]), s=S, H=H, step_module=step_module))
    actor = make_actor("naive", {"vla": vla}, num_samples=1, s=S, num_steps=4, generator=torch.Generator().manual_seed(0))
    td = tenv.reset()
    observations = []
    for _ in range(macro_steps):
        td = tenv.step_mdp(tenv.step(actor(td)))
        observations.append(td["observation"].clone())
    return env.sent, observations


def test_the_executed_actions_are_the_chunk_plus_the_heads_output(trained):
    _, vla, head, _ = trained
    spy = _Spy(A2C2Correction(head))
    sent, _ = _run(vla, spy)
    assert len(sent) == len(spy.seen) == 5 * S
    delays = [0, 2, 1, 2, 2]  # d = 0 from reset, then the trace
    for i, (obs, base, pos, chunk, out) in enumerate(spy.seen):
        m, k = divmod(i, S)
        assert pos.tolist() == [delays[m] + k] * 2
        assert torch.equal(base, chunk[torch.arange(2), pos])  # the base action is the chunk's entry at k
        with torch.no_grad():  # the head's output, written out: Delta(std(o), (a - loc) / scale, phi(k))
            angle = pos.float() * (2 * torch.pi / H)
            x = torch.cat([(obs - head.obs_loc) / head.obs_scale, (base - head.action_loc) / head.action_scale,
                           torch.stack([angle.cos(), angle.sin()], -1)], -1)
            residual = head.net(x)
        assert torch.equal(sent[i], out)
        assert torch.equal(sent[i], base + residual * head.action_scale)
        assert (residual.abs() > 1e-4).any()


def test_a_zero_head_is_bit_identical_to_no_step_module(trained):
    _, vla, head, _ = trained
    zero = CorrectionHead(OBS, A, H, hidden=(8,))
    zero.set_stats(action_loc=head.action_loc, action_scale=head.action_scale, obs_loc=head.obs_loc,
                   obs_scale=head.obs_scale)
    sent_plain, obs_plain = _run(vla, None)
    sent_zero, obs_zero = _run(vla, A2C2Correction(zero))
    assert len(sent_plain) == len(sent_zero) == 5 * S
    assert all(torch.equal(a, b) for a, b in zip(sent_plain, sent_zero))
    assert all(torch.equal(a, b) for a, b in zip(obs_plain, obs_zero))
    sent_corrected, _ = _run(vla, A2C2Correction(head))
    assert not all(torch.equal(a, b) for a, b in zip(sent_plain, sent_corrected))


def test_in_the_real_time_runner_a_zero_head_changes_nothing_and_a_trained_one_corrects(trained):
    from rfd_torchrl.runtime import FixedEstimator, Latency, RealTimeRunner, VirtualClock

    _, vla, head, _ = trained
    zero = CorrectionHead(OBS, A, H, hidden=(8,))
    zero.set_stats(action_loc=head.action_loc, action_scale=head.action_scale)

    def run(step_module):
        actor = make_actor("naive", {"vla": vla}, num_samples=1, s=S, num_steps=4,
                           generator=torch.Generator().manual_seed(0))
        env = EmbeddedEnv(EmbeddedEnvConfig(max_steps=20), num_envs=2, seed=3)
        return RealTimeRunner(env, actor, s=S, H=H, clock=VirtualClock(period=0.05), estimator=FixedEstimator(2),
                              latency=Latency.trace([2], unit="ticks", period=0.05), record_actions=True,
                              step_module=step_module).run().actions

    plain, with_zero = run(None), run(A2C2Correction(zero))
    spy = _Spy(A2C2Correction(head))
    corrected = run(spy)
    assert torch.equal(plain.nan_to_num(99.0), with_zero.nan_to_num(99.0))
    assert spy.seen and not torch.equal(plain.nan_to_num(99.0), corrected.nan_to_num(99.0))
    for obs, base, pos, chunk, out in spy.seen:  # every tick: the chunk's action at k plus the head's output
        assert torch.equal(base, chunk[torch.arange(2), pos])
        assert torch.equal(out, head.correct(obs, base, pos))
