"""SmolVLA through LeRobot as a FlowPolicy: equivalence with LeRobot itself, and every
proposer, loss, resolver and the closed loop running on it unchanged (tiny model, offline)."""
from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torch.nn import functional as F
from torchrl.data import Bounded
from torchrl.envs import Transform, TransformedEnv

from lerobot.policies.smolvla.modeling_smolvla import make_att_2d_masks  # noqa: E402

from rfd_torchrl import keys  # noqa: E402
from envs import IntegratorEnv, StateImage  # noqa: E402
from rfd_torchrl.eval import evaluate  # noqa: E402
from rfd_torchrl.models.smolvla import SmolVLAFlowPolicy  # noqa: E402
from rfd_torchrl.models.smolvla_tiny import save_smolvla, tiny_observation, tiny_smolvla  # noqa: E402
from rfd_torchrl.modules import Resolver, RFDProposer, RTCConfig, RTCProposer, TTRTCProposer  # noqa: E402
from rfd_torchrl.modules.sampler import sample_chunks  # noqa: E402
from rfd_torchrl.objectives import (  # noqa: E402
    FlowMatchingLoss,
    ResolverLoss,
    RFDLoss,
    TeacherSampleLoss,
    TTRTCLoss,
)
from rfd_torchrl.pipeline.methods import make_actor  # noqa: E402

A, H, CHUNK = 4, 8, 16


def test_lerobot_version():
    import lerobot

    assert lerobot.__version__ == "0.4.4"  # the version stack.md verified on this torch pin


@pytest.fixture(scope="module")
def parts(tmp_path_factory):
    return tiny_smolvla(tmp_path_factory.mktemp("smolvla"), action_dim=A, chunk_size=CHUNK)


@pytest.fixture(scope="module")
def vla(parts):
    return SmolVLAFlowPolicy(*parts)


def _prefix_reference(vla, observation):
    """LeRobot's own prefix pass (as in ``sample_actions``): pad masks, KV cache, prefix output, batch."""
    policy = vla.policy
    batch, _ = vla.lerobot_batch(observation)
    images, img_masks = policy.prepare_images(batch)
    state = policy.prepare_state(batch)
    model = policy.model
    embs, pad, att = model.embed_prefix(images, img_masks, batch["observation.language.tokens"],
                                        batch["observation.language.attention_mask"], state=state)
    (out, _), cache = model.vlm_with_expert.forward(
        attention_mask=make_att_2d_masks(pad, att), position_ids=torch.cumsum(pad, 1) - 1, past_key_values=None,
        inputs_embeds=[embs, None], use_cache=True, fill_kv_cache=True)
    return dict(pad=pad, cache=cache, out=out, images=images, img_masks=img_masks, state=state, batch=batch)


def _padded(vla, z):
    return F.pad(z, (0, vla.config.max_action_dim - vla.action_dim))


# ---------------------------------------------------------------- equivalence with LeRobot
@torch.no_grad()
def test_uniform_time_velocity_equals_denoise_step(vla):
    obs = tiny_observation(vla, 3)
    ref = _prefix_reference(vla, obs)
    ctx = vla.encode(obs)
    g = torch.Generator().manual_seed(1)
    for t in (1.0, 0.55, 0.1):
        z = torch.randn(3, CHUNK, A, generator=g)
        tau = torch.full((3,), t)
        expected = vla.policy.model.denoise_step(ref["pad"], ref["cache"], _padded(vla, z), tau)[..., :A]
        got = vla.velocity(z, tau[:, None].expand(3, CHUNK), ctx)
        torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-5)


@torch.no_grad()
def test_per_position_time_is_causal_and_per_token(vla):
    """Action tokens attend causally, so with times (t1 on 0:j, t2 after) positions 0:j see only t1:
    they equal LeRobot's uniform-t1 velocity there; later positions differ from it."""
    obs = tiny_observation(vla, 2, seed=3)
    ref = _prefix_reference(vla, obs)
    ctx = vla.encode(obs)
    z = torch.randn(2, CHUNK, A, generator=torch.Generator().manual_seed(2))
    j, t1, t2 = 5, 0.0, 0.8
    tau = torch.full((2, CHUNK), t2)
    tau[:, :j] = t1
    got = vla.velocity(z, tau, ctx)
    uniform = vla.policy.model.denoise_step(ref["pad"], ref["cache"], _padded(vla, z), torch.full((2,), t1))[..., :A]
    torch.testing.assert_close(got[:, :j], uniform[:, :j], rtol=1e-4, atol=1e-5)
    assert (got[:, j:] - uniform[:, j:]).abs().max() > 1e-3
    # the same per-position time given as equal entries is the uniform case
    torch.testing.assert_close(vla.velocity(z, torch.full((2, CHUNK), t1), ctx), uniform, rtol=1e-4, atol=1e-5)


@torch.no_grad()
def test_sampled_chunk_equals_lerobot_sample_actions(parts):
    """With the padded coordinates' velocity zero at zero (true of the optimal network, whose padded
    data are zero), LeRobot's Euler loop from zero-padded noise is the adapter's sampler exactly."""
    policy = copy.deepcopy(parts[0])
    policy.model.action_out_proj.weight[A:] = 0
    policy.model.action_out_proj.bias[A:] = 0
    vla = SmolVLAFlowPolicy(policy, *parts[1:])
    obs = tiny_observation(vla, 3, seed=5)
    ref = _prefix_reference(vla, obs)
    noise = torch.randn(3, CHUNK, A, generator=torch.Generator().manual_seed(4))
    expected = policy.model.sample_actions(ref["images"], ref["img_masks"], ref["batch"]["observation.language.tokens"],
                                           ref["batch"]["observation.language.attention_mask"], ref["state"],
                                           noise=_padded(vla, noise))[..., :A]
    got = sample_chunks(vla, vla.encode(obs), num_steps=vla.config.num_steps, noise=noise)
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-5)
    # and through LeRobot's public predict path, unnormalised by its post-processor
    batch = {k: v.clone() if torch.is_tensor(v) else v for k, v in ref["batch"].items()}
    chunk = parts[2](policy.predict_action_chunk(batch, noise=_padded(vla, noise)))
    torch.testing.assert_close(vla.unnormalize_action(got), chunk, rtol=1e-4, atol=1e-4)


@torch.no_grad()
def test_prefix_clamped_sample_keeps_committed_prefix_exactly(vla):
    obs = tiny_observation(vla, 2, seed=6)
    d = torch.tensor([2, 3])
    prefix = torch.randn(2, 3, A)
    td = TensorDict({keys.OBS_MINUS: obs, keys.PREFIX: prefix, keys.DELAY: d}, [2])
    for proposer in (TTRTCProposer(vla.eval(), num_samples=3, num_steps=4),
                     RFDProposer(vla, num_samples=3, num_steps=4)):
        out = proposer(td.clone())[keys.PROPOSALS]
        assert out.shape == (2, 3, CHUNK, A)
        for b in range(2):
            assert torch.equal(out[b, :, : d[b]], prefix[b, : d[b]].expand(3, -1, -1))
        assert not torch.equal(out[0, :, 2], prefix[0, 2].expand(3, -1))


@torch.no_grad()
def test_action_normalisation_matches_lerobot_normaliser(parts, tmp_path):
    vla = SmolVLAFlowPolicy(*parts)
    actions = torch.randn(5, A) * 3
    pre = parts[1]
    obs = tiny_observation(vla, 5)
    batch = {"action": actions.clone(), **{k: obs[k] for k in obs.keys()}}
    normalised = pre(batch)["action"]
    torch.testing.assert_close(vla.normalize_action(actions), normalised, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(vla.unnormalize_action(normalised), actions, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(vla.unnormalize_action(normalised), parts[2](normalised.clone()), rtol=1e-6, atol=1e-6)
    # another mode: MIN_MAX statistics, read off the same way
    from lerobot.configs.types import NormalizationMode

    stats = {"action": {"min": -torch.arange(1.0, A + 1), "max": torch.arange(1.0, A + 1) * 2},
             "observation.state": {"min": -torch.ones(6), "max": torch.ones(6)}}
    mm = tiny_smolvla(tmp_path, action_dim=A, chunk_size=CHUNK, dataset_stats=stats,
                      normalization_mapping={"VISUAL": NormalizationMode.IDENTITY, "STATE": NormalizationMode.MIN_MAX,
                                             "ACTION": NormalizationMode.MIN_MAX})
    vla_mm = SmolVLAFlowPolicy(*mm)
    lo, hi = stats["action"]["min"], stats["action"]["max"]
    torch.testing.assert_close(vla_mm.normalize_action(lo), -torch.ones(A), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(vla_mm.normalize_action(hi), torch.ones(A), rtol=1e-6, atol=1e-6)


# ---------------------------------------------------------------- context, features, training
@torch.no_grad()
def test_expand_context_shares_the_cache(vla):
    ctx = vla.encode(tiny_observation(vla, 2, seed=7))
    big = vla.expand_context(ctx, 6)
    assert big["keys"].stride(1) == 0 and big["keys"].data_ptr() == ctx["keys"].data_ptr()
    z, tau = torch.randn(2, 6, CHUNK, A), torch.rand(2, 6, CHUNK)
    shared = vla.velocity(z, tau, big)
    copied = vla.velocity(z.reshape(12, CHUNK, A), tau.reshape(12, CHUNK), big.contiguous().reshape(12))
    torch.testing.assert_close(shared.reshape(12, CHUNK, A), copied, rtol=1e-5, atol=1e-6)


@torch.no_grad()
def test_features_are_the_masked_mean_of_the_prefix_output(vla):
    obs = tiny_observation(vla, 3, seed=8)
    ref = _prefix_reference(vla, obs)
    valid = ref["pad"].float().unsqueeze(-1)
    expected = (ref["out"] * valid).sum(1) / valid.sum(1)
    features = vla.features(vla.encode(obs))
    assert features.shape == (3, vla.feature_dim) and vla.feature_dim == 64
    torch.testing.assert_close(features, expected)


@pytest.mark.parametrize("trainable", ["expert", "all", "none"])
def test_trainable_parameters_receive_gradients(parts, trainable):
    vla = SmolVLAFlowPolicy(copy.deepcopy(parts[0]), *parts[1:], trainable=trainable)
    td = TensorDict({"observation": tiny_observation(vla, 4), ("vla_action", "chunk"): torch.randn(4, CHUNK, A)}, [4])
    loss = FlowMatchingLoss(vla)(td)["loss_flow"]
    if trainable == "none":
        assert not loss.requires_grad
        return
    loss.backward()
    names = {n for n, p in vla.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    expert = {n for n in names if ".lm_expert." in n}
    projections = {n for n in names if any(f"model.{m}." in n for m in ("state_proj", "action_in_proj",
                                                                          "action_out_proj", "action_time_mlp_in"))}
    backbone = {n for n in names if ".vlm_with_expert.vlm." in n}
    assert expert and len(projections) >= 4 * 2 - 2  # weights and biases (state_proj's may be tiny but non-zero)
    if trainable == "expert":
        assert not backbone
        frozen = [n for n, p in vla.named_parameters() if ".vlm_with_expert.vlm." in n]
        assert frozen and not any(p.requires_grad for n, p in vla.named_parameters() if n in frozen)
    else:
        assert any(".vision_model." in n for n in backbone) and any(".text_model." in n for n in backbone)


def test_from_pretrained_round_trip(parts, tmp_path, vla):
    save_smolvla(tmp_path / "ckpt", *parts)
    loaded = SmolVLAFlowPolicy.from_pretrained(str(tmp_path / "ckpt"))
    obs = tiny_observation(vla, 2, seed=9)
    z, tau = torch.randn(2, CHUNK, A), torch.rand(2, CHUNK)
    with torch.no_grad():
        torch.testing.assert_close(loaded.velocity(z, tau, loaded.encode(obs)), vla.velocity(z, tau, vla.encode(obs)))
    torch.testing.assert_close(loaded.action_scale, vla.action_scale)
    with pytest.raises(OSError, match="huggingface-cli download"):
        SmolVLAFlowPolicy.from_pretrained(str(tmp_path / "missing"))


def test_bad_observations_are_named(vla):
    obs = tiny_observation(vla, 2)
    with pytest.raises(KeyError, match="observation.images.image"):
        vla.encode(obs.exclude("observation.images.image"))
    with pytest.raises(ValueError, match=r"\(2, 3, 32, 32\)"):
        vla.encode(obs.set("observation.images.image", torch.rand(2, 3, 32, 32)))
    with pytest.raises(KeyError, match="task"):
        vla.encode(tiny_observation(vla, 2).exclude("task"))
    with pytest.raises(ValueError, match="'bogus'"):
        vla.set_trainable("bogus")
    with pytest.raises(KeyError, match="nonexistent"):
        SmolVLAFlowPolicy(vla.policy, vla.preprocessor, vla.postprocessor, key_map={"nonexistent": "x"})


@torch.no_grad()
def test_pretokenised_language_equals_strings(vla):
    obs = tiny_observation(vla, 3, seed=10)
    tokens, mask = vla.tokenize(list(obs["task"]))
    pre = obs.exclude("task").set("observation.language.tokens", tokens).set("observation.language.attention_mask", mask)
    torch.testing.assert_close(vla.encode(pre)["features"], vla.encode(obs)["features"])


# ---------------------------------------------------------------- everything else runs on it
def _handoff_batch(vla, n=4, seed=11):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        keys.OBS_MINUS: tiny_observation(vla, n, seed=seed), keys.OBS_PLUS: tiny_observation(vla, n, seed=seed + 1),
        keys.PREFIX: torch.randn(n, 3, A, generator=g), keys.DELAY: torch.tensor([0, 1, 2, 3])[:n],
        keys.DEMO_CHUNK: torch.randn(n, H, A, generator=g), keys.TEACHER_CHUNK: torch.randn(n, H, A, generator=g),
        "observation": tiny_observation(vla, n, seed=seed + 2), ("vla_action", "chunk"): torch.randn(n, H, A, generator=g),
        keys.RESOLVER_TARGET_LOC: torch.zeros(n, 4, A), keys.RESOLVER_TARGET_SCALE: torch.ones(n, 4, A),
    }, [n])


@pytest.fixture(scope="module")
def short(parts):
    """The tiny VLA with an 8-step horizon (the first 8 of its 16 positions)."""
    return SmolVLAFlowPolicy(*parts, horizon=H)


@pytest.mark.parametrize("name", ["flow", "ttrtc", "tss", "rfd", "resolver"])
def test_losses_run_and_train_on_smolvla(short, name):
    student = copy.deepcopy(short).train()
    teacher = copy.deepcopy(short)
    with torch.no_grad():  # a student that starts away from its teacher
        student.policy.model.action_out_proj.weight.mul_(-1.0)
    loss_fn = {
        "flow": lambda: FlowMatchingLoss(student), "ttrtc": lambda: TTRTCLoss(student),
        "tss": lambda: TeacherSampleLoss(student), "rfd": lambda: RFDLoss(student, teacher),
        "resolver": lambda: ResolverLoss(Resolver(teacher, s=4, hidden=(32,))),
    }[name]()
    td = _handoff_batch(short)
    if name == "flow":  # base flow matching reads (o_t, a_t:t+H), never a handoff tuple
        td = td.select("observation", ("vla_action", "chunk"))
    params = [p for p in loss_fn.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=1e-3)
    torch.manual_seed(0)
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


@torch.no_grad()
def test_rtc_guidance_uses_the_expert_jacobian(short):
    td = _handoff_batch(short).select(keys.OBS_MINUS, keys.PREFIX, keys.DELAY)
    td[keys.PREV_CHUNK] = torch.randn(4, H, A)
    td[keys.PREV_VALID] = torch.ones(4, H, dtype=torch.bool)
    outs = {}
    for stop in (False, True):
        prop = RTCProposer(short, RTCConfig(s=4, stop_gradient=stop), num_samples=2, num_steps=4,
                           generator=torch.Generator().manual_seed(0))
        outs[stop] = prop(td.clone())[keys.PROPOSALS]
    assert torch.isfinite(outs[False]).all() and (outs[False] - outs[True]).abs().max() > 1e-4


@pytest.mark.parametrize("method", ["sync", "naive", "rtc", "ttrtc", "paint", "rfd"])
@pytest.mark.parametrize("num_samples", [1, 4])
def test_closed_loop_on_smolvla_under_delay_transform(parts, method, num_samples):
    """From ``reset``: the DelayTransform's o-/o+ (state and camera) go through the adapter for every method."""
    vla = SmolVLAFlowPolicy(*parts, horizon=H, key_map={"observation.state": "obs6", "observation.images.image": "image"},
                            task="push the cube to the goal")
    policies = {"vla": vla, "ttrtc": vla, "rfd": vla}
    resolver = Resolver(vla, s=4, hidden=(16,)) if num_samples > 1 else None
    actor = make_actor(method, policies, num_samples=num_samples, s=4, resolver=resolver, num_steps=3,
                       generator=torch.Generator().manual_seed(0))

    class Obs6(Transform):  # the tiny policy reads a 6-dim state: the integrator's 4 plus two zeros
        def __init__(self):
            super().__init__(in_keys=["observation"], out_keys=["obs6"])

        def _apply_transform(self, obs):
            return F.pad(obs, (0, 2))

        def _reset(self, td, td_reset):
            return self._call(td_reset)

        def transform_observation_spec(self, spec):
            spec["obs6"] = Bounded(-10.0, 10.0, shape=(*spec["observation"].shape[:-1], 6), dtype=torch.float32)
            return spec

    def make_env(n):
        return TransformedEnv(IntegratorEnv(n, A, max_steps=12, success_tol=0.0, fail_bound=1e9, action_bound=10.0), Obs6()).append_transform(
            StateImage())

    with torch.no_grad():
        result = evaluate(make_env, actor, episodes=2, delay=2, s=4, H=H, seed=0, progress=False,
                          transform_kwargs={"obs_keys": ["obs6", "image"]})
    assert result.episodes == 2 and result.mean_length == 12.0


def test_students_fine_tune_the_expert_only_and_read_uint8_frames(parts):
    """fit_student on a frozen SmolVLA: the action expert and projections move, the VLM does not (paper App. D).

    The demonstrations store camera frames as uint8, as LIBERO's do; the adapter reads them
    as the same frames in [0, 1].
    """
    from rfd_torchrl.data import Demonstrations
    from rfd_torchrl.delays import DelayDistribution
    from rfd_torchrl.training.fit import TrainSettings, fit_student

    vla = SmolVLAFlowPolicy(*parts, horizon=H, trainable="none", task="open the drawer")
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
    assert moved and all("lm_expert" in name or any(p in name for p in ("state_proj", "action_in_proj",
                         "action_out_proj", "action_time_mlp")) for name in moved), sorted(moved)[:5]
    assert any("lm_expert" in name for name in moved)
