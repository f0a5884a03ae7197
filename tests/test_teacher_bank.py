"""Teacher banks: exact contents, resumption without recomputation, reuse by fingerprint."""
from __future__ import annotations

import pytest
import torch

from rfd_torchrl.data.teacher_bank import TeacherBank, teacher_fingerprint
from rfd_torchrl.models import MixerFlowPolicy


def _teacher():
    torch.manual_seed(0)
    return MixerFlowPolicy(obs_dim=3, action_dim=2, horizon=6, width=16, depth=1)


def test_bank_holds_exact_teacher_samples(point_mass_policy, tmp_path):
    # The point-mass teacher's samples are its target, whatever the noise.
    policy = point_mass_policy
    policy.set_action_stats(torch.tensor([1.0, -1.0]), torch.tensor([2.0, 0.5]))
    obs = torch.randn(7, 3)
    bank = TeacherBank.build(policy, obs, num_samples=4, root=tmp_path, batch_size=3, progress=False)
    target = policy.unnormalize_action(policy.encode(obs)["target"])
    torch.testing.assert_close(bank.chunks[:], target.unsqueeze(1).expand(7, 4, 6, 2), atol=1e-4, rtol=1e-4)
    assert bank.complete and bank.meta["num_samples"] == 4


def test_interrupted_bank_resumes_without_recomputing(tmp_path):
    teacher = _teacher()
    obs = torch.randn(10, 3)
    calls = []
    original = teacher.encode

    def counting_encode(o):
        calls.append(len(o))
        return original(o)

    teacher.encode = counting_encode
    partial = TeacherBank.build(teacher, obs, num_samples=2, root=tmp_path / "a", batch_size=3, progress=False, max_batches=2)
    assert not partial.complete and calls == [3, 3]
    with pytest.raises(RuntimeError, match="incomplete"):
        partial.sample(torch.tensor([0]))
    first_rows = partial.chunks[:6].clone()
    calls.clear()
    resumed = TeacherBank.build(teacher, obs, num_samples=2, root=tmp_path / "a", batch_size=3, progress=False)
    assert resumed.complete and calls == [3, 1]  # only the two unfinished batches
    assert torch.equal(resumed.chunks[:6], first_rows)
    # Identical to an uninterrupted build elsewhere, bit for bit (per-batch seeds).
    calls.clear()
    fresh = TeacherBank.build(teacher, obs, num_samples=2, root=tmp_path / "b", batch_size=3, progress=False)
    assert torch.equal(fresh.chunks[:], resumed.chunks[:])
    # Reuse: nothing left to compute.
    calls.clear()
    again = TeacherBank.build(teacher, obs, num_samples=2, root=tmp_path / "a", batch_size=3, progress=False)
    assert calls == [] and again.path == resumed.path


def test_bank_is_keyed_by_teacher_weights(tmp_path):
    a, b = _teacher(), _teacher()
    assert teacher_fingerprint(a) == teacher_fingerprint(b)
    with torch.no_grad():
        b.action_out.bias.add_(1.0)
    assert teacher_fingerprint(a) != teacher_fingerprint(b)
    obs = torch.randn(4, 3)
    bank_a = TeacherBank.build(a, obs, num_samples=2, root=tmp_path, batch_size=4, progress=False)
    bank_b = TeacherBank.build(b, obs, num_samples=2, root=tmp_path, batch_size=4, progress=False)
    assert bank_a.path != bank_b.path
    picks = bank_a.sample(torch.tensor([0, 1, 1, 3]), generator=torch.Generator().manual_seed(0))
    assert picks.shape == (4, 6, 2)
    for row, i in zip(picks, [0, 1, 1, 3]):
        assert any(torch.equal(row, bank_a.chunks[i, m]) for m in range(2))


def test_bank_validates_arguments(tmp_path):
    with pytest.raises(ValueError, match=r"num_samples \(M\) must be an integer >= 1, got 0"):
        TeacherBank.build(_teacher(), torch.randn(2, 3), num_samples=0, root=tmp_path, progress=False)
    with pytest.raises(ValueError, match="batch_size must be an integer >= 1, got 2.5"):
        TeacherBank.build(_teacher(), torch.randn(2, 3), num_samples=2, root=tmp_path, batch_size=2.5, progress=False)
    with pytest.raises(ValueError, match="max_batches must be an integer >= 0, got -1"):
        TeacherBank.build(_teacher(), torch.randn(2, 3), num_samples=2, root=tmp_path, progress=False, max_batches=-1)
    with pytest.raises(ValueError, match="at least one observation to build a teacher bank, got 0"):
        TeacherBank.build(_teacher(), torch.randn(0, 3), num_samples=2, root=tmp_path, progress=False)
    bank = TeacherBank.build(_teacher(), torch.randn(2, 3), num_samples=2, root=tmp_path, progress=False)
    with pytest.raises(ValueError, match=r"num_samples must be in \[1, M=2\], got 3; a bank cannot serve more"):
        bank.sample(torch.tensor([0]), num_samples=3)
    with pytest.raises(ValueError, match="num_samples must be an integer >= 1, got 0"):
        bank.sample(torch.tensor([0]), num_samples=0)
    with pytest.raises(FileNotFoundError, match="meta.json"):
        TeacherBank(tmp_path / "nothing")
