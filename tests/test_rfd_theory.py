"""The paper's propositions on small problems with known answers.

* Appendix B: ``L_TSS = L_RFD + E[MSE(eps - B_V, T)]`` for any student, with an exact teacher.
* Appendix A's deterministic counterexample (Proposition 2 against Proposition 1's
  mismatch): TT-RTC continues the prefix's direction, RFD gives both continuations.
"""
from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict

from conftest import GaussianPolicy
from rfd_torchrl import keys
from rfd_torchrl.flow import prefix_mask, shift_right
from rfd_torchrl.models import MixerFlowPolicy
from rfd_torchrl.modules import sample_chunks
from rfd_torchrl.objectives import FlowMatchingLoss
from rfd_torchrl.objectives.flow_matching import masked_mean
from rfd_torchrl.objectives.rfd import RFDLoss
from rfd_torchrl.objectives.tss import TeacherSampleLoss
from rfd_torchrl.objectives.ttrtc import TTRTCLoss
from rfd_torchrl.training import OptimConfig
from loop import train


def _identity_terms(teacher, student, n=40_000, H=6, scale_teacher=1.0):
    g = torch.Generator().manual_seed(0)
    o_minus, o_plus = torch.randn(n, 2, generator=g), torch.randn(n, 2, generator=g)
    d = torch.randint(0, 4, (n,), generator=g)
    B_V = teacher.sample_exact(o_plus, generator=g)
    td = TensorDict(
        {keys.OBS_MINUS: o_minus, keys.OBS_PLUS: o_plus, keys.DELAY: d,
         keys.PREFIX: torch.randn(n, 3, 2, generator=g), keys.TEACHER_CHUNK: B_V,
         keys.FLOW_NOISE: torch.randn(n, H, 2, generator=g), keys.FLOW_TIME: torch.rand(n, generator=g) * 0.98 + 0.01},
        batch_size=[n],
    )
    rfd = RFDLoss(student, teacher)
    with torch.no_grad():
        l_rfd = float(rfd(td)["loss_rfd"])
        l_tss = float(TeacherSampleLoss(student)(td)["loss_tss"])
        z, tau, T = rfd.teacher_target(td)
        G = td[keys.FLOW_NOISE] - B_V
        valid = ~prefix_mask(d, H)
        gap = float(masked_mean((shift_right(G, d) - scale_teacher * shift_right(T, d)).pow(2).mean(-1), valid))
    return l_tss, l_rfd, gap


def test_tss_equals_rfd_plus_teacher_gap():
    teacher = GaussianPolicy()
    torch.manual_seed(0)
    student = MixerFlowPolicy(obs_dim=2, action_dim=2, horizon=6, width=16, depth=1)
    with torch.no_grad():
        for p in student.parameters():
            p.add_(0.2 * torch.randn_like(p))
    l_tss, l_rfd, gap = _identity_terms(teacher, student)
    # Monte-Carlo error of the vanishing cross term is ~0.003 at this n.
    assert l_tss == pytest.approx(l_rfd + gap, abs=0.02), (l_tss, l_rfd, gap)
    # The identity is specific to the exact teacher field: a wrong one breaks it.
    l_tss_w, l_rfd_w, gap_w = _identity_terms(teacher, student, scale_teacher=1.5)
    assert abs(l_tss_w - (l_rfd + gap_w)) > 0.2


def _counterexample_data():
    """Appendix A: O_{k+1} = O_k + a_k, d = s = 1, trajectories -1 -> 0 -> +1 and +1 -> 0 -> -1."""
    H = 2
    # Base-policy examples (o -> chunk): each trajectory's steps, chunks padded with the last action.
    obs = torch.tensor([[-1.0], [0.0], [1.0], [0.0]])
    chunks = torch.tensor([[1.0, 1.0], [1.0, 1.0], [-1.0, -1.0], [-1.0, -1.0]]).unsqueeze(-1)
    base = TensorDict({keys.OBSERVATION: obs, keys.ACTION_CHUNK: chunks}, batch_size=[4])
    # Handoff examples (o-, P, o+, B_D = a_{t-d:t-d+H}) with d = 1.
    handoff = TensorDict(
        {keys.OBS_MINUS: torch.tensor([[-1.0], [1.0]]), keys.OBS_PLUS: torch.tensor([[0.0], [0.0]]),
         keys.PREFIX: torch.tensor([[[1.0]], [[-1.0]]]), keys.DELAY: torch.tensor([1, 1]),
         keys.DEMO_CHUNK: torch.tensor([[1.0, 1.0], [-1.0, -1.0]]).unsqueeze(-1)},
        batch_size=[2],
    )
    return H, base, handoff


def _policy(H):
    return MixerFlowPolicy(obs_dim=1, action_dim=1, horizon=H, width=32, depth=2, time_dim=16)


def _continuations(policy, o_minus, prefix, n=400, seed=0):
    ctx = policy.expand_context(policy.encode(o_minus), n)
    mask = prefix_mask(torch.ones(1, n, dtype=torch.long), policy.horizon)
    noise = torch.randn(1, n, policy.horizon, 1, generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        out = sample_chunks(policy, ctx, num_steps=10, noise=noise, prefix=prefix.expand(1, n, 1, 1), mask=mask)
    return out[0, :, 1, 0]  # U = B~[d:d+s] = position 1




def test_counterexample_ttrtc_continues_prefix_rfd_gives_both(one_thread):
    """Appendix A: from (o-, P) both continuations are possible at o+ = 0; TT-RTC keeps one, RFD both.

    The students start from the VLA, which at ``o- = -1`` continues ``+1`` deterministically,
    so TT-RTC passes by staying put while RFD must move to about 50/50. Sample sizes: 1,024
    VLA samples and 400 per student and state (binomial s.e. <= 0.025 at p = 1/2); the
    bands are >= 6 s.e. wide, and four seeds of this setup gave 0.44-0.54 for RFD and
    >= 0.995 for TT-RTC. The teacher's chunks at ``o+`` come from a bank of VLA samples
    (the online path of ``RFDLoss`` is pinned in ``tests/test_rfd.py``).
    """
    torch.manual_seed(0)
    H, base, handoff = _counterexample_data()
    config = OptimConfig(lr=3e-3, warmup_steps=30)
    batch = 64

    def repeat(td):
        return td[torch.arange(batch) % len(td)]

    vla = _policy(H)
    train(FlowMatchingLoss(vla, time_sampler="uniform"), lambda s: repeat(base), steps=300, config=config,
          progress=False)
    # The VLA at o+ = 0 is bimodal: both continuations, equally likely.
    with torch.no_grad():
        bank = sample_chunks(vla, vla.expand_context(vla.encode(torch.zeros(1, 1)), 1024), num_steps=10,
                             noise=torch.randn(1, 1024, H, 1, generator=torch.Generator().manual_seed(1)))[0]
    assert 0.35 < float((bank[:, 0, 0] > 0).float().mean()) < 0.65

    ttrtc = copy.deepcopy(vla)
    train(TTRTCLoss(ttrtc, time_sampler="uniform"), lambda s: repeat(handoff), steps=200, config=config, progress=False)
    g = torch.Generator().manual_seed(2)

    def rfd_batch(step):
        td = repeat(handoff)
        td[keys.TEACHER_CHUNK] = vla.unnormalize_action(bank[torch.randint(0, len(bank), (batch,), generator=g)])
        return td

    rfd = copy.deepcopy(vla)
    train(RFDLoss(rfd, copy.deepcopy(vla), time_sampler="uniform"), rfd_batch, steps=200, config=config, progress=False)

    for o_minus, p, sign in ((-1.0, 1.0, 1.0), (1.0, -1.0, -1.0)):
        obs, prefix = torch.tensor([[o_minus]]), torch.tensor([[[p]]]).view(1, 1, 1, 1)
        u_tt = _continuations(ttrtc, obs, prefix)
        u_rfd = _continuations(rfd, obs, prefix)
        same_tt = float((u_tt * sign > 0).float().mean())
        same_rfd = float((u_rfd * sign > 0).float().mean())
        # TT-RTC repeats the prefix's direction almost always (p(U | o-, P) = delta).
        assert same_tt > 0.9, same_tt
        # RFD represents both continuations in about equal proportion (pi_VLA(. | o+ = 0)).
        assert 0.3 < same_rfd < 0.7, same_rfd
        # Both stay on the data's support {-1, +1}.
        assert float((u_rfd.abs() - 1).abs().median()) < 0.25
