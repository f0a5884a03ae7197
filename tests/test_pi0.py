"""π0 and π0.5 through LeRobot as FlowPolicies: equivalence with LeRobot itself, the per-token time, and every
proposer, loss, resolver and the closed loop running on them unchanged (tiny models, offline)."""
from __future__ import annotations

import copy
import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict
from torch.nn import functional as F
from torchrl.data import Bounded
from torchrl.envs import Transform, TransformedEnv

from envs import IntegratorEnv, StateImage
from lerobot.policies.pi0.modeling_pi0 import make_att_2d_masks
from rfd_torchrl import keys
from rfd_torchrl.eval import evaluate
from rfd_torchrl.models.openpi_gemma import AdaptiveGemmaNorm
from rfd_torchrl.models.pi0 import PI0FlowPolicy, PI05FlowPolicy
from rfd_torchrl.models.pi0_tiny import load_tiny_pi0, save_pi0, tiny_observation, tiny_pi0
from rfd_torchrl.modules import Resolver, RFDProposer, RTCConfig, RTCProposer, TTRTCProposer
from rfd_torchrl.modules.sampler import sample_chunks
from rfd_torchrl.objectives import FlowMatchingLoss, ResolverLoss, RFDLoss, TeacherSampleLoss, TTRTCLoss
from rfd_torchrl.pipeline.methods import make_actor

A, H, MAX = 4, 8, 8
CLASSES = {"pi0": PI0FlowPolicy, "pi05": PI05FlowPolicy}
FAMILIES = pytest.mark.parametrize("family", ["pi0", "pi05"])


@pytest.fixture(scope="module")
def all_parts(tmp_path_factory):
    return {f: tiny_pi0(tmp_path_factory.mktemp(f), family=f, action_dim=A, chunk_size=H, max_dim=MAX)
            for f in CLASSES}


@pytest.fixture(scope="module")
def all_vlas(all_parts):
    return {f: CLASSES[f](*all_parts[f]) for f in CLASSES}


def _prefix_reference(vla, observation):
    """LeRobot's own prefix pass (as in ``sample_actions``): masks, KV cache, prefix output, inputs."""
    policy = vla.policy
    model = policy.model
    batch, _ = vla.lerobot_batch(observation)
    images, img_masks = policy._preprocess_images(batch)
    tokens, masks = batch["observation.language.tokens"], batch["observation.language.attention_mask"]
    embs, pad, att = model.embed_prefix(images, img_masks, tokens, masks)
    (out, _), cache = model.paligemma_with_expert.forward(
        attention_mask=model._prepare_attention_masks_4d(make_att_2d_masks(pad, att)),
        position_ids=torch.cumsum(pad, 1) - 1, past_key_values=None, inputs_embeds=[embs, None], use_cache=True)
    state = policy.prepare_state(batch) if vla.family == "pi0" else None
    return dict(pad=pad, cache=cache, out=out, images=images, img_masks=img_masks, tokens=tokens, masks=masks,
                state=state, batch=batch)


def _denoise(vla, ref, z, t):
    """LeRobot's ``denoise_step`` at a uniform time ``t [B]`` on zero-padded actions (first A coordinates)."""
    model = vla.policy.model
    zp = F.pad(z, (0, MAX - A))
    args = (ref["state"],) if vla.family == "pi0" else ()
    return model.denoise_step(*args, ref["pad"], ref["cache"], zp, t)[..., :A]


def _per_token_reference(vla, ref, z, tau):
    """LeRobot's expert on a per-token time, built from LeRobot's own ``embed_suffix`` at uniform times.

    π0: token ``j``'s embedding is LeRobot's uniform-``tau_j`` embedding of token ``j``. π0.5:
    the adaRMS condition of token ``j`` is LeRobot's uniform-``tau_j`` condition. The rest is
    LeRobot's ``denoise_step`` (its masks, positions and expert forward).
    """
    model = vla.policy.model
    zp = F.pad(z, (0, MAX - A))
    B = z.shape[0]
    rows, conds = [], []
    for j in range(H):
        args = (ref["state"], zp, tau[:, j]) if vla.family == "pi0" else (zp, tau[:, j])
        embs, suffix_pad, suffix_att, cond = model.embed_suffix(*args)
        rows.append(embs[:, -H + j])
        conds.append(cond)
    embs = torch.cat([embs[:, :-H], torch.stack(rows, 1)], 1)
    cond = None if vla.family == "pi0" else torch.stack(conds, 1)  # [B, H, D]: one condition row per token
    L = ref["pad"].shape[1]
    full = torch.cat([ref["pad"][:, None, :].expand(B, embs.shape[1], L), make_att_2d_masks(suffix_pad, suffix_att)], 2)
    position_ids = ref["pad"].sum(-1)[:, None] + torch.cumsum(suffix_pad, 1) - 1
    (_, out), _ = model.paligemma_with_expert.forward(
        attention_mask=model._prepare_attention_masks_4d(full), position_ids=position_ids,
        past_key_values=ref["cache"], inputs_embeds=[None, embs], use_cache=False, adarms_cond=[None, cond])
    return model.action_out_proj(out[:, -H:].float())[..., :A]


# ---------------------------------------------------------------- the stack
def test_stock_transformers_cannot_build_lerobot_pi_models(tmp_path):
    """Why the mend exists: in a fresh process without it, LeRobot's PI0Pytorch refuses transformers 4.57."""
    code = ("import inspect, transformers\n"
            "from transformers.models.gemma.modeling_gemma import GemmaRMSNorm\n"
            "print('version', transformers.__version__)\n"
            "print('norm takes a condition:', 'cond' in inspect.signature(GemmaRMSNorm.forward).parameters)\n"
            "from rfd_torchrl.models import openpi_gemma, pi0_tiny\n"
            "openpi_gemma.install = lambda: None\n"
            "try:\n"
            f"    pi0_tiny.tiny_pi0({str(tmp_path)!r})\n"
            "except ValueError as err:\n"
            "    print('refused:', err)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "version 4.57." in out.stdout and "norm takes a condition: False" in out.stdout
    assert "refused: An incorrect transformer version is used" in out.stdout


def test_adaptive_norm_per_token_condition_is_the_per_sequence_norm_row_by_row():
    torch.manual_seed(0)
    norm = AdaptiveGemmaNorm(6, cond_dim=5)
    torch.nn.init.normal_(norm.dense.weight)
    x, cond = torch.randn(2, 4, 6), torch.randn(2, 4, 5)
    out, gate = norm(x, cond)
    for j in range(4):
        row_out, row_gate = norm(x, cond[:, j])  # openpi's form: one condition per sequence
        torch.testing.assert_close(out[:, j], row_out[:, j])
        torch.testing.assert_close(gate[:, j], row_gate[:, 0])
    ms = x.square().mean(-1, keepdim=True)
    scale, shift, g = norm.dense(cond).chunk(3, -1)
    torch.testing.assert_close(out, x / torch.sqrt(ms + 1e-6) * (1 + scale) + shift)
    torch.testing.assert_close(gate, g)


# ---------------------------------------------------------------- equivalence with LeRobot
@FAMILIES
@torch.no_grad()
def test_uniform_time_velocity_equals_denoise_step(all_vlas, family):
    vla = all_vlas[family]
    obs = tiny_observation(vla, 3)
    ref = _prefix_reference(vla, obs)
    ctx = vla.encode(obs)
    g = torch.Generator().manual_seed(1)
    for t in (1.0, 0.55, 0.1):
        z = torch.randn(3, H, A, generator=g)
        tau = torch.full((3,), t)
        got = vla.velocity(z, tau[:, None].expand(3, H), ctx)
        torch.testing.assert_close(got, _denoise(vla, ref, z, tau), rtol=1e-4, atol=1e-5)


@FAMILIES
@torch.no_grad()
def test_per_position_time_is_per_token(all_vlas, family):
    """A time per position equals LeRobot's expert fed LeRobot's own per-time embeddings token by token
    (π0: the action-time MLP; π0.5: the adaRMS condition), and is not the uniform-time velocity."""
    vla = all_vlas[family]
    obs = tiny_observation(vla, 2, seed=3)
    ref = _prefix_reference(vla, obs)
    ctx = vla.encode(obs)
    g = torch.Generator().manual_seed(2)
    z = torch.randn(2, H, A, generator=g)
    tau = torch.rand(2, H, generator=g)
    tau[:, :3] = 0.0  # a committed prefix
    got = vla.velocity(z, tau, ctx)
    torch.testing.assert_close(got, _per_token_reference(vla, ref, z, tau), rtol=1e-4, atol=1e-5)
    for t in (0.0, 0.9):  # neither uniform time explains it
        assert (got - _denoise(vla, ref, z, torch.full((2,), t))).abs().max() > 1e-3


@FAMILIES
@torch.no_grad()
def test_a_time_change_at_one_position_reaches_exactly_what_lerobots_mask_allows(all_vlas, family):
    """Changing tau_j changes token j's time input only; through the expert's attention it reaches the
    positions that LeRobot's suffix mask lets attend to token j (all action tokens: the mask is
    bidirectional), and nothing of the encoded context."""
    vla = all_vlas[family]
    obs = tiny_observation(vla, 2, seed=4)
    ref = _prefix_reference(vla, obs)
    ctx = vla.encode(obs)
    model = vla.policy.model
    z, tau = torch.randn(2, H, A), torch.full((2, H), 0.4)
    j = 5
    tau2 = tau.clone()
    tau2[:, j] = 0.9
    (x1, c1), (x2, c2) = vla._embed_suffix(z, tau), vla._embed_suffix(z, tau2)
    changed = (x1 - x2).abs().amax(-1) if family == "pi0" else (c1 - c2).abs().amax(-1)
    assert changed[:, j].min() > 1e-4 and torch.all(changed[:, torch.arange(H) != j] == 0)
    if family == "pi05":
        assert torch.equal(x1, x2)  # π0.5's time enters only through the condition
    args = (ref["state"], F.pad(z, (0, MAX - A)), tau[:, 0]) if family == "pi0" else (F.pad(z, (0, MAX - A)), tau[:, 0])
    _, suffix_pad, suffix_att, _ = model.embed_suffix(*args)
    sees_j = make_att_2d_masks(suffix_pad, suffix_att)[:, -H:, -H + j]  # which action tokens attend to token j
    moved = (vla.velocity(z, tau, ctx) - vla.velocity(z, tau2, ctx)).abs().amax(-1) > 1e-6
    assert torch.equal(moved, sees_j) and sees_j.all()
    torch.testing.assert_close(vla.encode(obs), ctx)


@FAMILIES
@torch.no_grad()
def test_sampled_chunk_equals_lerobot_sample_actions(all_parts, family):
    """With the padded coordinates' velocity zero at zero (true of the optimal network, whose padded data
    are zero), LeRobot's Euler loop from zero-padded noise is the adapter's sampler exactly."""
    parts = all_parts[family]
    policy = copy.deepcopy(parts[0])
    policy.model.action_out_proj.weight[A:] = 0
    policy.model.action_out_proj.bias[A:] = 0
    vla = CLASSES[family](policy, *parts[1:])
    obs = tiny_observation(vla, 3, seed=5)
    ref = _prefix_reference(vla, obs)
    noise = torch.randn(3, H, A, generator=torch.Generator().manual_seed(4))
    args = (ref["images"], ref["img_masks"], ref["tokens"], ref["masks"]) + ((ref["state"],) if family == "pi0" else ())
    expected = policy.model.sample_actions(*args, noise=F.pad(noise, (0, MAX - A)))[..., :A]
    got = sample_chunks(vla, vla.encode(obs), num_steps=vla.config.num_inference_steps, noise=noise)
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-5)
    # and through LeRobot's public predict path, unnormalised by its post-processor
    batch = {k: v.clone() if torch.is_tensor(v) else v for k, v in ref["batch"].items()}
    chunk = parts[2](policy.predict_action_chunk(batch, noise=F.pad(noise, (0, MAX - A))))
    torch.testing.assert_close(vla.unnormalize_action(got), chunk, rtol=1e-4, atol=1e-4)


@FAMILIES
@torch.no_grad()
def test_prefix_clamped_sample_keeps_committed_prefix_exactly(all_vlas, family):
    vla = all_vlas[family]
    obs = tiny_observation(vla, 2, seed=6)
    d = torch.tensor([2, 3])
    prefix = torch.randn(2, 3, A)
    td = TensorDict({keys.OBS_MINUS: obs, keys.PREFIX: prefix, keys.DELAY: d}, [2])
    for proposer in (TTRTCProposer(vla, num_samples=3, num_steps=4), RFDProposer(vla, num_samples=3, num_steps=4)):
        out = proposer(td.clone())[keys.PROPOSALS]
        assert out.shape == (2, 3, H, A)
        for b in range(2):
            assert torch.equal(out[b, :, : d[b]], prefix[b, : d[b]].expand(3, -1, -1))
        assert not torch.equal(out[0, :, 2], prefix[0, 2].expand(3, -1))


@FAMILIES
@torch.no_grad()
def test_action_normalisation_matches_lerobot_normaliser(all_parts, all_vlas, family):
    vla, pre = all_vlas[family], all_parts[family][1]
    assert vla.config.normalization_mapping["ACTION"].name == {"pi0": "MEAN_STD", "pi05": "QUANTILES"}[family]
    actions = torch.randn(5, A) * 3
    obs = tiny_observation(vla, 5)
    batch = {"action": actions.clone(), "task": list(obs["task"]), **{k: obs[k] for k in vla.input_keys}}
    normalised = pre(batch)["action"]
    torch.testing.assert_close(vla.normalize_action(actions), normalised, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(vla.unnormalize_action(normalised), all_parts[family][2](normalised.clone()),
                               rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------- context, features, training
@FAMILIES
@torch.no_grad()
def test_expand_context_shares_the_cache(all_vlas, family):
    vla = all_vlas[family]
    ctx = vla.encode(tiny_observation(vla, 2, seed=7))
    big = vla.expand_context(ctx, 6)
    assert big["keys"].stride(1) == 0 and big["keys"].data_ptr() == ctx["keys"].data_ptr()
    z, tau = torch.randn(2, 6, H, A), torch.rand(2, 6, H)
    shared = vla.velocity(z, tau, big)
    copied = vla.velocity(z.reshape(12, H, A), tau.reshape(12, H), big.contiguous().reshape(12))
    torch.testing.assert_close(shared.reshape(12, H, A), copied, rtol=1e-5, atol=1e-6)


@FAMILIES
@torch.no_grad()
def test_features_are_the_masked_mean_of_the_prefix_output(all_vlas, family):
    vla = all_vlas[family]
    obs = tiny_observation(vla, 3, seed=8)
    ref = _prefix_reference(vla, obs)
    valid = ref["pad"].float().unsqueeze(-1)
    features = vla.features(vla.encode(obs))
    assert features.shape == (3, vla.feature_dim) and vla.feature_dim == 32
    torch.testing.assert_close(features, (ref["out"] * valid).sum(1) / valid.sum(1))


@FAMILIES
@pytest.mark.parametrize("trainable", ["expert", "all", "none"])
def test_trainable_parameters_receive_gradients(all_parts, family, trainable):
    parts = all_parts[family]
    vla = CLASSES[family](copy.deepcopy(parts[0]), *parts[1:], trainable=trainable)
    td = TensorDict({"observation": tiny_observation(vla, 4), ("vla_action", "chunk"): torch.randn(4, H, A)}, [4])
    loss = FlowMatchingLoss(vla)(td)["loss_flow"]
    if trainable == "none":
        assert not loss.requires_grad
        return
    loss.backward()
    names = {n for n, p in vla.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    expected = {"pi0": ("action_in_proj", "action_out_proj", "action_time_mlp_in", "action_time_mlp_out", "state_proj"),
                "pi05": ("action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out")}[family]
    for module in expected:
        assert any(f"model.{module}." in n for n in names), module
    assert any(".gemma_expert.model.layers." in n for n in names)
    if family == "pi05":
        assert any(".input_layernorm.dense." in n for n in names)  # adaRMS trains with the expert
    backbone = {n for n in names if ".paligemma." in n}
    if trainable == "expert":
        assert not backbone
        assert not any(p.requires_grad for n, p in vla.named_parameters() if ".paligemma." in n)
    else:
        assert any("vision_tower" in n for n in backbone) and any("language_model" in n for n in backbone)


@FAMILIES
def test_from_pretrained_round_trip_and_offline_errors(all_parts, all_vlas, family, tmp_path):
    vla = all_vlas[family]
    path = save_pi0(tmp_path / "ckpt", *all_parts[family])
    loaded = load_tiny_pi0(path)
    assert type(loaded) is CLASSES[family]
    obs = tiny_observation(vla, 2, seed=9)
    z, tau = torch.randn(2, H, A), torch.rand(2, H)
    with torch.no_grad():
        torch.testing.assert_close(loaded.velocity(z, tau, loaded.encode(obs)), vla.velocity(z, tau, vla.encode(obs)))
    torch.testing.assert_close(loaded.action_scale, vla.action_scale)
    with pytest.raises(OSError, match="huggingface-cli download"):
        CLASSES[family].from_pretrained(str(tmp_path / "missing"))
    (path / "model.safetensors").unlink()  # LeRobot alone would return random weights
    with pytest.raises(OSError, match="no weights found"):
        load_tiny_pi0(path)


@FAMILIES
def test_bad_inputs_are_named(all_vlas, family):
    vla = all_vlas[family]
    obs = tiny_observation(vla, 2)
    with pytest.raises(KeyError, match="observation.images.image"):
        vla.encode(obs.exclude("observation.images.image"))
    with pytest.raises(ValueError, match=r"\(2, 3, 16, 16\)"):
        vla.encode(obs.set("observation.images.image", torch.rand(2, 3, 16, 16)))
    with pytest.raises(KeyError, match="task"):
        vla.encode(tiny_observation(vla, 2).exclude("task"))
    with pytest.raises(ValueError, match="'bogus'"):
        vla.set_trainable("bogus")
    with pytest.raises(KeyError, match="nonexistent"):
        CLASSES[family](vla.policy, vla.preprocessor, vla.postprocessor, key_map={"nonexistent": "x"})
    with pytest.raises(TypeError, match="PI0Policy" if family == "pi0" else "PI05Policy"):
        CLASSES["pi05" if family == "pi0" else "pi0"](vla.policy, vla.preprocessor, vla.postprocessor)


@FAMILIES
@torch.no_grad()
def test_pretokenised_language_equals_strings(all_vlas, family):
    vla = all_vlas[family]
    obs = tiny_observation(vla, 3, seed=10)
    tokens, mask = vla.tokenize(list(obs["task"]), state=obs["observation.state"])
    pre = obs.exclude("task").set("observation.language.tokens", tokens).set("observation.language.attention_mask", mask)
    torch.testing.assert_close(vla.encode(pre)["features"], vla.encode(obs)["features"])
    if family == "pi05":  # the prompt carries the discretised state: another state, other tokens
        other, _ = vla.tokenize(list(obs["task"]), state=obs["observation.state"] + 1.0)
        assert not torch.equal(other, tokens)
        with pytest.raises(ValueError, match="state="):
            vla.tokenize(["open the drawer"])


# ---------------------------------------------------------------- everything else runs on them
def _handoff_batch(vla, n=4, seed=11):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        keys.OBS_MINUS: tiny_observation(vla, n, seed=seed), keys.OBS_PLUS: tiny_observation(vla, n, seed=seed + 1),
        keys.PREFIX: torch.randn(n, 3, A, generator=g), keys.DELAY: torch.tensor([0, 1, 2, 3])[:n],
        keys.DEMO_CHUNK: torch.randn(n, H, A, generator=g), keys.TEACHER_CHUNK: torch.randn(n, H, A, generator=g),
        "observation": tiny_observation(vla, n, seed=seed + 2), ("vla_action", "chunk"): torch.randn(n, H, A, generator=g),
        keys.RESOLVER_TARGET_LOC: torch.zeros(n, 4, A), keys.RESOLVER_TARGET_SCALE: torch.ones(n, 4, A),
    }, [n])


@FAMILIES
@pytest.mark.parametrize("name", ["flow", "ttrtc", "tss", "rfd", "resolver"])
def test_losses_run_and_train(all_vlas, family, name):
    vla = all_vlas[family]
    student = copy.deepcopy(vla).train()
    teacher = copy.deepcopy(vla)
    with torch.no_grad():  # a student that starts away from its teacher
        student.policy.model.action_out_proj.weight.mul_(-1.0)
    loss_fn = {
        "flow": lambda: FlowMatchingLoss(student), "ttrtc": lambda: TTRTCLoss(student),
        "tss": lambda: TeacherSampleLoss(student), "rfd": lambda: RFDLoss(student, teacher),
        "resolver": lambda: ResolverLoss(Resolver(teacher, s=4, hidden=(32,))),
    }[name]()
    td = _handoff_batch(vla)
    if name == "flow":  # base flow matching reads (o_t, a_t:t+H), never a handoff tuple
        td = td.select("observation", ("vla_action", "chunk"))
    opt = torch.optim.Adam([p for p in loss_fn.parameters() if p.requires_grad], lr=1e-3)
    first = None
    for _ in range(15):  # fixed batch, fixed noise: the loss must fall
        torch.manual_seed(0)
        out = loss_fn(td)
        loss = sum(v for k, v in out.items() if k.startswith("loss_"))
        first = float(loss) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss) < first
    if name == "rfd":
        assert not any(p.requires_grad for p in loss_fn.teacher.parameters())


@FAMILIES
@torch.no_grad()
def test_rtc_guidance_uses_the_expert_jacobian(all_vlas, family):
    vla = all_vlas[family]
    td = _handoff_batch(vla).select(keys.OBS_MINUS, keys.PREFIX, keys.DELAY)
    td[keys.PREV_CHUNK] = torch.randn(4, H, A)
    td[keys.PREV_VALID] = torch.ones(4, H, dtype=torch.bool)
    outs = {}
    for stop in (False, True):
        prop = RTCProposer(vla, RTCConfig(s=4, stop_gradient=stop), num_samples=2, num_steps=4,
                           generator=torch.Generator().manual_seed(0))
        outs[stop] = prop(td.clone())[keys.PROPOSALS]
    assert torch.isfinite(outs[False]).all() and (outs[False] - outs[True]).abs().max() > 1e-4


class _Obs6(Transform):
    """The tiny policy reads a 6-dim state: the integrator's 4 plus two zeros."""

    def __init__(self):
        super().__init__(in_keys=["observation"], out_keys=["obs6"])

    def _apply_transform(self, obs):
        return F.pad(obs, (0, 2))

    def _reset(self, td, td_reset):
        return self._call(td_reset)

    def transform_observation_spec(self, spec):
        spec["obs6"] = Bounded(-10.0, 10.0, shape=(*spec["observation"].shape[:-1], 6), dtype=torch.float32)
        return spec


@FAMILIES
@pytest.mark.parametrize("method", ["sync", "naive", "rtc", "ttrtc", "paint", "rfd"])
@pytest.mark.parametrize("num_samples", [1, 4])
def test_closed_loop_under_delay_transform(all_parts, family, method, num_samples):
    """From ``reset``: the DelayTransform's o-/o+ (state and camera) go through the adapter for every method."""
    vla = CLASSES[family](*all_parts[family], key_map={"observation.state": "obs6", "observation.images.image": "image"},
                          task="push the cube to the goal")
    resolver = Resolver(vla, s=4, hidden=(16,)) if num_samples > 1 else None
    actor = make_actor(method, {"vla": vla, "ttrtc": vla, "rfd": vla}, num_samples=num_samples, s=4,
                       resolver=resolver, num_steps=3, generator=torch.Generator().manual_seed(0))

    def make_env(n):
        env = IntegratorEnv(n, A, max_steps=12, success_tol=0.0, fail_bound=1e9, action_bound=10.0)
        return TransformedEnv(env, _Obs6()).append_transform(StateImage(32))

    with torch.no_grad():
        result = evaluate(make_env, actor, episodes=2, delay=2, s=4, H=H, seed=0, progress=False,
                          transform_kwargs={"obs_keys": ["obs6", "image"]})
    assert result.episodes == 2 and result.mean_length == 12.0


@FAMILIES
def test_students_fine_tune_the_expert_only_and_read_uint8_frames(all_parts, family):
    """fit_student on a frozen π model: the action expert and projections move, PaliGemma does not."""
    from rfd_torchrl.data import Demonstrations
    from rfd_torchrl.delays import DelayDistribution
    from rfd_torchrl.training.fit import TrainSettings, fit_student

    vla = CLASSES[family](*all_parts[family], trainable="none", task="open the drawer")
    obs = tiny_observation(vla, 12, seed=3)
    frames = (obs["observation.images.image"] * 255).round().to(torch.uint8)
    as_float = TensorDict({"observation.state": obs["observation.state"],
                           "observation.images.image": frames.float() / 255}, [12])
    as_uint8 = TensorDict({"observation.state": obs["observation.state"], "observation.images.image": frames}, [12])
    with torch.no_grad():
        torch.testing.assert_close(vla.features(vla.encode(as_uint8)), vla.features(vla.encode(as_float)))
    demos = Demonstrations.from_episodes([TensorDict({"observation": as_uint8, "action": torch.randn(12, A)}, [12])])
    student, _ = fit_student("ttrtc", vla, demos, TrainSettings(steps=3, batch_size=4, lr=1e-2, warmup_steps=1),
                             delays=DelayDistribution.uniform(2), progress=False)
    before, after = dict(vla.named_parameters()), dict(student.named_parameters())
    moved = {name for name in before if not torch.equal(before[name], after[name])}
    assert moved and not any(".paligemma." in name for name in moved), sorted(moved)[:5]
    assert any(".gemma_expert.model.layers." in name for name in moved)


@pytest.mark.parametrize("causal", [True, False])
def test_shared_prefix_attention_equals_per_chunk_softmax_attention(causal):
    """The K-chunks-per-prefix attention (no copies of the prefix) against an explicit per-chunk loop over
    concatenated keys, values and grads included (the causal mask is SmolVLA's, the full one π's)."""
    from rfd_torchrl.models.lerobot_common import shared_prefix_attention

    g = torch.Generator().manual_seed(0)
    N, S, T, heads, kv, hd, L = 2, 3, 5, 4, 2, 3, 7
    q = torch.randn(N * S, T, heads, hd, generator=g, requires_grad=True)
    kp, vp = (torch.randn(N, kv, L, hd, generator=g, requires_grad=True) for _ in range(2))
    own = tuple(torch.randn(N * S, T, kv, hd, generator=g, requires_grad=True) for _ in range(2))
    valid = torch.ones(N, L, dtype=torch.bool)
    valid[0, -2:] = False
    got = shared_prefix_attention(q, kp, vp, valid, own, S, causal=causal)
    rows = []
    for i in range(N * S):
        b = i // S
        k = torch.cat([kp[b], own[0][i].transpose(0, 1)], 1).repeat_interleave(heads // kv, 0)
        v = torch.cat([vp[b], own[1][i].transpose(0, 1)], 1).repeat_interleave(heads // kv, 0)
        own_mask = torch.ones(T, T, dtype=torch.bool)
        mask = torch.cat([valid[b].expand(T, L), own_mask.tril() if causal else own_mask], 1)
        scores = (q[i].transpose(0, 1) @ k.transpose(-1, -2) * hd ** -0.5).masked_fill(~mask, -1e30)
        rows.append((scores.softmax(-1) @ v).transpose(0, 1).reshape(T, -1))
    expected = torch.stack(rows)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
    w = torch.randn(got.shape, generator=g)
    inputs = [q, kp, vp, *own]
    for a, b in zip(torch.autograd.grad((got * w).sum(), inputs), torch.autograd.grad((expected * w).sum(), inputs)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


@torch.no_grad()
def test_utf8_language_rebuilds_pi05_prompts_per_observation(all_parts, all_vlas):
    """π0.5 with language="utf8": stored instruction bytes give the prompt of the strings, with each
    observation's own state (the encoding is what LIBERO's env and datasets store for π0.5)."""
    from rfd_torchrl.models.pi0 import load_instruction_encoder

    vla = all_vlas["pi05"]
    utf8 = PI05FlowPolicy(*all_parts["pi05"], language="utf8")
    obs = tiny_observation(vla, 3, seed=12)
    codes, mask = load_instruction_encoder("unused", "pi05")(list(obs["task"]))
    stored = obs.exclude("task").set("observation.language.tokens", codes).set("observation.language.attention_mask", mask)
    torch.testing.assert_close(utf8.encode(stored)["features"], vla.encode(obs)["features"])
    with pytest.raises(ValueError, match="language"):
        PI05FlowPolicy(*all_parts["pi05"], language="bytes")


def test_pi0_instruction_encoder_is_the_checkpoints_tokenizer(all_parts, all_vlas, tmp_path):
    from rfd_torchrl.models.pi0 import load_instruction_encoder

    path = save_pi0(tmp_path / "ckpt", *all_parts["pi0"])
    tasks = ["open the top drawer", "push the cube to the goal"]
    tokens, mask = load_instruction_encoder(str(path), "pi0")(tasks)
    expected = all_vlas["pi0"].tokenize(tasks)
    assert torch.equal(tokens, expected[0]) and torch.equal(mask, expected[1])
