"""RFDLoss: the paper's objective against a reference loop, a frozen teacher, keys."""
from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict

from rfd_torchrl import keys
from rfd_torchrl.models import MixerFlowPolicy
from rfd_torchrl.objectives.rfd import RFDLoss
from rfd_torchrl.training import OptimConfig
from loop import train


def _pair(H=8, A=2, obs_dim=3):
    torch.manual_seed(0)
    teacher = MixerFlowPolicy(obs_dim=obs_dim, action_dim=A, horizon=H, width=16, depth=2, time_dim=8)
    with torch.no_grad():
        for p in teacher.parameters():
            p.add_(0.1 * torch.randn_like(p))
    teacher.set_action_stats(torch.tensor([0.5, -1.0]), torch.tensor([2.0, 0.5]))
    student = copy.deepcopy(teacher)
    with torch.no_grad():
        for p in student.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return student, teacher


def _handoffs(n=6, H=8, A=2, obs_dim=3, d=(0, 1, 3, 5, 8, 2)):
    g = torch.Generator().manual_seed(2)
    return TensorDict(
        {
            keys.OBS_MINUS: torch.randn(n, obs_dim, generator=g),
            keys.OBS_PLUS: torch.randn(n, obs_dim, generator=g),
            keys.PREFIX: torch.randn(n, H, A, generator=g),
            keys.DELAY: torch.tensor(d),
            keys.TEACHER_CHUNK: torch.randn(n, H, A, generator=g),
            keys.FLOW_NOISE: torch.randn(n, H, A, generator=g),
            keys.FLOW_TIME: torch.rand(n, generator=g),
        },
        batch_size=[n],
    )


def test_rfd_loss_equals_reference_loop():
    student, teacher = _pair()
    td = _handoffs()
    loss = RFDLoss(student, teacher)(td)["loss_rfd"]
    H = 8
    total, count = 0.0, 0
    for i in range(6):
        d = int(td[keys.DELAY][i])
        B_V = teacher.normalize_action(td[keys.TEACHER_CHUNK][i])
        P = student.normalize_action(td[keys.PREFIX][i, :d])
        eps, tau = td[keys.FLOW_NOISE][i], td[keys.FLOW_TIME][i]
        z = tau * eps + (1 - tau) * B_V
        T = teacher.velocity(z[None], tau.expand(1, H), teacher.encode(td[keys.OBS_PLUS][i : i + 1]))[0]
        z_bar = torch.cat([P, z[: H - d]])
        times = torch.cat([torch.zeros(d), tau.expand(H - d)])
        v = student.velocity(z_bar[None], times[None], student.encode(td[keys.OBS_MINUS][i : i + 1]))[0]
        for h in range(d, H):
            total = total + ((v[h] - T[h - d]) ** 2).mean()
            count += 1
    torch.testing.assert_close(loss, total / count, atol=1e-6, rtol=1e-5)


def test_teacher_is_frozen_and_bit_identical_after_training():
    student, teacher = _pair()
    before = {k: v.clone() for k, v in teacher.state_dict().items()}
    student_before = copy.deepcopy(student.state_dict())
    loss_fn = RFDLoss(student, teacher)
    assert not any(p.requires_grad for p in teacher.parameters())
    td = _handoffs().exclude(keys.FLOW_NOISE, keys.FLOW_TIME)
    train(loss_fn, lambda step: td, steps=5, config=OptimConfig(lr=1e-2, warmup_steps=0), progress=False)
    loss_fn.train()
    assert not teacher.training and student.training
    for k, v in teacher.state_dict().items():
        assert torch.equal(v, before[k]), k
    assert any(not torch.equal(v, student_before[k]) for k, v in student.state_dict().items())


def test_online_teacher_chunk_and_target_come_from_o_plus():
    """Without a bank chunk, B_V is sampled from the teacher at o+ (not o-) and T is its field there.

    The teacher is the exact point-mass field of ``B(o) = W o`` (``v = (z - B(o)) / tau``):
    Euler sampling reaches ``B(o+)`` exactly, and on the path of that chunk the teacher's
    velocity is exactly the regression target ``eps - B(o+)``. Drawing ``B_V`` at ``o-``
    instead would move ``z`` by ``(1 - tau) (B(o-) - B(o+))`` and the target by
    ``(1 - tau) / tau`` times that.
    """
    from policies import PointMassPolicy

    teacher = PointMassPolicy(obs_dim=3, action_dim=2, horizon=8)
    student = MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=8, width=16, depth=1)
    td = _handoffs().exclude(keys.TEACHER_CHUNK)
    td[keys.FLOW_TIME] = 0.1 + 0.8 * td[keys.FLOW_TIME]
    loss_fn = RFDLoss(student, teacher, teacher_num_steps=4)
    z, tau, T = loss_fn.teacher_target(td)
    eps, t = td[keys.FLOW_NOISE], td[keys.FLOW_TIME][:, None, None]
    at_plus = teacher.encode(td[keys.OBS_PLUS])["target"]
    at_minus = teacher.encode(td[keys.OBS_MINUS])["target"]
    torch.testing.assert_close(z, t * eps + (1 - t) * at_plus, atol=1e-5, rtol=1e-5)
    assert float((z - (t * eps + (1 - t) * at_minus)).abs().max()) > 0.5
    torch.testing.assert_close(T, eps - at_plus, atol=1e-4, rtol=1e-4)
    # The loss is the one of a bank chunk B(o+), and not of B(o-).
    out = loss_fn(td)
    assert out["loss_rfd"].requires_grad
    torch.testing.assert_close(out["loss_rfd"], loss_fn(td.update({keys.TEACHER_CHUNK: at_plus}))["loss_rfd"],
                               atol=1e-5, rtol=1e-5)
    wrong = loss_fn(td.update({keys.TEACHER_CHUNK: at_minus}))["loss_rfd"]
    assert not torch.allclose(wrong, out["loss_rfd"], rtol=1e-2)


def test_padding_and_set_keys():
    student, teacher = _pair()
    td = _handoffs()
    loss_fn = RFDLoss(student, teacher)
    pad = torch.zeros(6, 8, dtype=torch.bool)
    pad[:, 6:] = True
    td_pad = td.clone()
    td_pad[keys.TEACHER_IS_PAD] = pad
    assert not torch.allclose(loss_fn(td_pad)["loss_rfd"], loss_fn(td)["loss_rfd"])
    # A demonstration's padding describes the demonstrated chunk and is ignored.
    td_demo_pad = td.clone()
    td_demo_pad[keys.DEMO_IS_PAD] = pad
    td_demo_pad[keys.ACTION_IS_PAD] = pad
    torch.testing.assert_close(loss_fn(td_demo_pad)["loss_rfd"], loss_fn(td)["loss_rfd"])
    renamed = td.clone()
    renamed["o_minus"] = renamed.pop(keys.OBS_MINUS)
    loss_fn.set_keys(observation="o_minus")  # one field name for o- across RFD, TT-RTC and TSS
    torch.testing.assert_close(loss_fn(renamed)["loss_rfd"], RFDLoss(copy.deepcopy(student), copy.deepcopy(teacher))(td)["loss_rfd"])
    with pytest.raises(ValueError, match="bogus"):
        loss_fn.set_keys(bogus="x")
    with pytest.raises(ValueError, match=r"'obs_minus' is now called 'observation'.*observation='o_minus'"):
        loss_fn.set_keys(obs_minus="o_minus")


def test_one_field_name_and_one_network_attribute_across_losses():
    from rfd_torchrl.objectives import FlowMatchingLoss, TeacherSampleLoss, TTRTCLoss

    student, teacher = _pair()
    losses = [RFDLoss(student, teacher), TTRTCLoss(student), TeacherSampleLoss(student), FlowMatchingLoss(student)]
    assert all(loss.policy is student for loss in losses)
    assert all(not hasattr(loss, "student") for loss in losses)
    assert {loss.tensor_keys.observation for loss in losses[:3]} == {keys.OBS_MINUS}


def test_state_dict_names_the_trained_network_policy_and_old_checkpoints_load():
    student, teacher = _pair()
    loss_fn = RFDLoss(student, teacher)
    state = loss_fn.state_dict()
    assert any(k.startswith("policy.") for k in state) and not any(k.startswith("student.") for k in state)
    # A state dict saved when the network was registered as ``student`` (a checkpoint of a killed run) still loads.
    old = {("student." + k[len("policy."):] if k.startswith("policy.") else k): v.clone() + 1.0
           for k, v in state.items() if v.is_floating_point()}
    old.update({k: v for k, v in state.items() if not v.is_floating_point()})
    fresh = RFDLoss(copy.deepcopy(student), copy.deepcopy(teacher))
    fresh.load_state_dict(old)
    for k, v in fresh.policy.state_dict().items():
        if v.is_floating_point():
            assert torch.equal(v, student.state_dict()[k] + 1.0), k


@pytest.mark.parametrize("kind", ["rfd", "ttrtc", "tss"])
def test_a_base_batch_names_the_missing_handoff_entries(kind):
    from rfd_torchrl.objectives import TeacherSampleLoss, TTRTCLoss

    student, teacher = _pair()
    loss_fn = {"rfd": lambda: RFDLoss(student, teacher), "ttrtc": lambda: TTRTCLoss(student),
               "tss": lambda: TeacherSampleLoss(student)}[kind]()
    base = TensorDict({keys.OBSERVATION: torch.randn(4, 3), keys.ACTION_CHUNK: torch.randn(4, 8, 2)}, [4])
    with pytest.raises(KeyError, match=r"needs the entries \[\('handoff', 'obs_minus'\).*make_training_buffer.*delays="):
        loss_fn(base)
    if kind == "rfd":  # every missing handoff key is named
        with pytest.raises(KeyError, match=r"'obs_plus'.*'prefix'.*'delay'"):
            loss_fn(base)


def test_seeded_generator_makes_the_loss_reproducible_whatever_the_global_seed():
    student, teacher = _pair()
    td = _handoffs().exclude(keys.FLOW_NOISE, keys.FLOW_TIME, keys.TEACHER_CHUNK)  # noise, time, B_V all drawn
    values = []
    for global_seed in (0, 1):
        torch.manual_seed(global_seed)
        before = torch.get_rng_state()
        loss_fn = RFDLoss(student, teacher, teacher_num_steps=2, generator=torch.Generator().manual_seed(7))
        values.append(loss_fn(td)["loss_rfd"].detach())
        assert torch.equal(torch.get_rng_state(), before)  # the global RNG was not drawn from
    assert torch.equal(values[0], values[1])
    other = RFDLoss(student, teacher, teacher_num_steps=2, generator=torch.Generator().manual_seed(8))(td)["loss_rfd"]
    assert not torch.equal(other.detach(), values[0])
    # Without a generator the loss draws from the global RNG, exactly as before.
    torch.manual_seed(3)
    a = RFDLoss(student, teacher, teacher_num_steps=2)(td)["loss_rfd"]
    torch.manual_seed(3)
    assert torch.equal(a, RFDLoss(student, teacher, teacher_num_steps=2)(td)["loss_rfd"])
    with pytest.raises(TypeError, match="generator must be a torch.Generator.*got int: 3"):
        RFDLoss(student, teacher, generator=3)


def test_incompatible_student_teacher_raise():
    student, teacher = _pair()
    other = copy.deepcopy(student)
    other.set_action_stats(torch.zeros(2), torch.ones(2))
    with pytest.raises(ValueError, match="normalisation"):
        RFDLoss(other, teacher)
    with pytest.raises(ValueError, match="H=4"):
        RFDLoss(MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=4, width=8, depth=1), teacher)
    with pytest.raises(ValueError, match="distinct"):
        RFDLoss(teacher, teacher)
