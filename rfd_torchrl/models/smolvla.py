"""SmolVLA (LeRobot) as a :class:`~rfd_torchrl.models.FlowPolicy`: the paper's VLA.

:class:`SmolVLAFlowPolicy` wraps a LeRobot ``SmolVLAPolicy`` so that every proposer,
loss, resolver and evaluation of the library runs on it unchanged (paper Sec. 5: the VLA,
the RFD and TT-RTC students and every baseline are SmolVLA).

* :meth:`~SmolVLAFlowPolicy.encode` runs LeRobot's own processor pipeline (state
  normalisation, the ``"\\n"``-terminated task tokenised by the VLM's tokenizer), LeRobot's
  ``prepare_images`` / ``prepare_state`` / ``embed_prefix`` and **one** prefill pass of the
  VLM that fills the key/value cache. The context keeps, per expert layer, the keys and
  values the action expert attends to: the VLM's cached keys/values in self-attention
  layers and their projection by the expert's ``k_proj`` / ``v_proj`` in
  cross-attention layers (LeRobot recomputes that projection at every Euler step; here
  it is done once per observation). :meth:`~SmolVLAFlowPolicy.expand_context` shares the
  context across ``K`` proposals as stride-0 views, and :meth:`~SmolVLAFlowPolicy.velocity`
  attends ``K`` chunks to one copy of the cache (no ``repeat``).
* :meth:`~SmolVLAFlowPolicy.velocity` takes **one flow time per action position**: each
  action token is fused with its own sinusoidal time embedding by SmolVLA's action-time
  MLP, so a prefix-clamped chunk (``tau = 0`` on committed positions) is seen exactly. With
  a uniform time it equals LeRobot's ``denoise_step`` (tested).
* Actions: the policy's action space is the dataset's ``A`` coordinates, normalised by the
  affine map of LeRobot's own (un)normaliser for the policy's statistics (read off its
  post-processor, so it is exact for every normalisation mode). SmolVLA pads actions to
  ``max_action_dim`` with zeros; the adapter feeds zeros in the padded coordinates at every
  step. In the data those coordinates are zero, so their flow state is ``tau * noise``,
  independent of everything else: for the optimal network the velocity of the real
  coordinates does not depend on them and zero is their most likely value. LeRobot
  instead carries them from its noise; both agree when the padded velocity vanishes at
  zero (tested with such a network).
* :meth:`~SmolVLAFlowPolicy.features`: the VLM's final prefix hidden states, averaged over
  the valid (unpadded) prefix tokens, ``F`` = the VLM text hidden size (960 for
  SmolVLM2-500M): what the VLA "sees" at ``o+``, read by the resolver (Sec. 4.2).
* ``trainable=``: ``"expert"`` (default, the paper's fine-tuning): the action expert and the
  projection layers (state, action in/out, action-time MLP) train, the vision-language
  backbone is frozen; ``"all"``; ``"none"`` (a frozen teacher).

Observations are a :class:`~tensordict.TensorDictBase` (or a mapping) with batch ``[*B]``
holding the policy's input features (LeRobot names, or renamed by ``key_map``) and the
language either as ``"task"`` strings or as ``observation.language.tokens`` /
``observation.language.attention_mask`` (see :meth:`~SmolVLAFlowPolicy.tokenize`); a fixed
``task=`` serves envs that do not emit one. Images are float in ``[0, 1]``, channels first.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn
from torch.nn import functional as F

from rfd_torchrl import keys
from rfd_torchrl.models.interface import FlowPolicy
from rfd_torchrl.models.lerobot_common import (
    affine_from_postprocessor,
    base_context,
    check_key_map,
    gather_inputs,
    language_of,
    load_checkpoint,
    shared_prefix_attention,
)
from rfd_torchrl.utils.optional import missing_stack

__all__ = ["SmolVLAFlowPolicy", "TRAINABLE", "load_tokenizer"]

LANG_TOKENS = keys.LANG_TOKENS
LANG_MASK = keys.LANG_MASK
TRAINABLE = ("expert", "all", "none")
# the modules of VLAFlowMatching that train with the expert (paper: the projections)
_PROJECTIONS = ("state_proj", "action_in_proj", "action_out_proj", "action_time_mlp_in", "action_time_mlp_out")


def _lerobot():
    """Imports LeRobot lazily (its import takes seconds) with a clear error if absent."""
    try:
        from lerobot.policies.smolvla import modeling_smolvla, smolvlm_with_expert
        from lerobot.policies.smolvla.processor_smolvla import (
            SmolVLANewLineProcessor,
            make_smolvla_pre_post_processors,
        )
        from lerobot.processor import TokenizerProcessorStep
    except ImportError as err:
        raise missing_stack("smolvla", "SmolVLAFlowPolicy", err) from err
    return dict(modeling=modeling_smolvla, expert=smolvlm_with_expert, newline=SmolVLANewLineProcessor,
                tokenizer=TokenizerProcessorStep, make_processors=make_smolvla_pre_post_processors)


def _tokenize(text_steps, task: str | Sequence[str]) -> tuple[Tensor, Tensor]:
    """Tokens and mask of task strings through a SmolVLA pipeline's text steps (newline, tokenizer)."""
    from lerobot.processor.converters import create_transition
    from lerobot.processor.core import TransitionKey

    tasks = [task] if isinstance(task, str) else list(task)
    transition = create_transition(observation={}, complementary_data={"task": tasks})
    for step in text_steps:
        transition = step(transition)
    obs = transition[TransitionKey.OBSERVATION]
    return obs[LANG_TOKENS], obs[LANG_MASK].bool()


def load_tokenizer(repo_or_dir: str):
    """``SmolVLAFlowPolicy.from_pretrained(repo_or_dir).tokenize`` without loading the weights.

    Reads only the saved pre-processor (``policy_preprocessor.json``): envs that emit the
    tokenised instruction (LIBERO's) build their tokens with it in any process.

    Example:
        >>> import tempfile
        >>> from rfd_torchrl.models.smolvla_tiny import tiny_smolvla, save_smolvla
        >>> d = tempfile.mkdtemp()
        >>> path = str(save_smolvla(d + "/ckpt", *tiny_smolvla(d + "/vlm", action_dim=2)))
        >>> tokens, _ = load_tokenizer(path)(["open the drawer"])
        >>> torch.equal(tokens, SmolVLAFlowPolicy.from_pretrained(path).tokenize(["open the drawer"])[0])
        True
    """
    from lerobot.processor import PolicyProcessorPipeline

    lr = _lerobot()
    try:
        pre = PolicyProcessorPipeline.from_pretrained(repo_or_dir, config_filename="policy_preprocessor.json")
    except (OSError, ValueError) as err:
        raise OSError(f"could not load the SmolVLA pre-processor of {repo_or_dir!r} ({err}); without network "
                      f"access download it first (`huggingface-cli download {repo_or_dir}`)") from err
    steps = [s for s in pre.steps if isinstance(s, (lr["newline"], lr["tokenizer"]))]
    if not any(isinstance(s, lr["tokenizer"]) for s in steps):
        raise ValueError(f"{repo_or_dir!r} has no TokenizerProcessorStep; it is not a SmolVLA pipeline")
    return lambda task: _tokenize(steps, task)


def _rope_tables(positions: Tensor, head_dim: int, max_wavelength: float = 10_000.0) -> tuple[Tensor, Tensor]:
    """``sin, cos`` ``[N, L, 1, head_dim / 2]`` of SmolVLA's rotary embedding at integer ``positions [N, L]``."""
    half = head_dim // 2
    exponent = (2.0 / head_dim) * torch.arange(half, dtype=torch.float32, device=positions.device)
    radians = positions[..., None].to(torch.float32) / (max_wavelength ** exponent)
    return torch.sin(radians).unsqueeze(-2), torch.cos(radians).unsqueeze(-2)


def _apply_rope(x: Tensor, sin: Tensor, cos: Tensor) -> Tensor:
    """Rotates the two halves of ``x [N, L, heads, head_dim]`` (in float32, as SmolVLA's ``apply_rope``)."""
    dtype = x.dtype
    x1, x2 = x.to(torch.float32).chunk(2, dim=-1)
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1).to(dtype)


class SmolVLAFlowPolicy(FlowPolicy):
    """A LeRobot ``SmolVLAPolicy`` as a flow chunk policy with per-position flow times.

    Args:
        policy: a ``lerobot.policies.smolvla.SmolVLAPolicy``.

    Keyword Args:
        preprocessor, postprocessor: LeRobot's processor pipelines of this policy
            (``make_smolvla_pre_post_processors`` with ``dataset_stats`` when omitted).
        dataset_stats: normalisation statistics for the default pipelines.
        key_map: ``{lerobot_feature: observation_key}`` renaming the policy's input
            features (default: the LeRobot names themselves).
        task: the instruction used when an observation carries none.
        trainable: ``"expert"``, ``"all"`` or ``"none"`` (see the module docstring).
        horizon: chunk length ``H`` (default the policy's ``chunk_size``; shorter uses
            the first ``H`` positions, which is exact since action tokens attend causally).

    Example:
        >>> import tempfile
        >>> from rfd_torchrl.models.smolvla_tiny import tiny_smolvla, tiny_observation
        >>> policy = SmolVLAFlowPolicy(*tiny_smolvla(tempfile.mkdtemp(), action_dim=2, chunk_size=8))
        >>> ctx = policy.expand_context(policy.encode(tiny_observation(policy, 3)), 4)
        >>> v = policy.velocity(torch.randn(3, 4, 8, 2), torch.rand(3, 4, 8), ctx)
        >>> v.shape, policy.features(ctx).shape
        (torch.Size([3, 4, 8, 2]), torch.Size([3, 4, 64]))
    """

    def __init__(self, policy: nn.Module, preprocessor=None, postprocessor=None, *, dataset_stats=None,
                 key_map: Mapping[str, object] | None = None, task: str | None = None,
                 trainable: str = "expert", horizon: int | None = None):
        lr = _lerobot()
        if not isinstance(policy, lr["modeling"].SmolVLAPolicy):
            raise TypeError(f"policy must be a LeRobot SmolVLAPolicy, got {type(policy).__name__}")
        config = policy.config
        action_dim = int(config.action_feature.shape[0])
        horizon = int(config.chunk_size if horizon is None else horizon)
        if not 1 <= horizon <= config.chunk_size:
            raise ValueError(f"horizon must be in [1, chunk_size={config.chunk_size}], got {horizon!r}")
        super().__init__(horizon=horizon, action_dim=action_dim)
        self.policy = policy
        self.config = config
        if preprocessor is None or postprocessor is None:
            pre, post = lr["make_processors"](config, dataset_stats)
            preprocessor = pre if preprocessor is None else preprocessor
            postprocessor = post if postprocessor is None else postprocessor
        self.preprocessor, self.postprocessor = preprocessor, postprocessor
        text_steps = (lr["newline"], lr["tokenizer"])
        self._text_steps = [s for s in preprocessor.steps if isinstance(s, text_steps)]
        if not any(isinstance(s, lr["tokenizer"]) for s in self._text_steps):
            raise ValueError("the preprocessor has no TokenizerProcessorStep; it is not a SmolVLA pipeline")
        self._obs_pipeline = type(preprocessor)(
            steps=[s for s in preprocessor.steps if not isinstance(s, text_steps)], name=preprocessor.name,
            to_transition=preprocessor.to_transition, to_output=preprocessor.to_output)
        self.input_keys = [k for k, f in config.input_features.items() if f.type.name in ("STATE", "VISUAL")]
        self.key_map = check_key_map(key_map, self.input_keys)
        self.task = task
        self._time_embedding = lr["modeling"].create_sinusoidal_pos_embedding
        self._make_att_2d_masks = lr["modeling"].make_att_2d_masks
        self.set_trainable(trainable)
        self._set_stats_from_postprocessor()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_pretrained(cls, repo_or_dir: str, **kwargs) -> "SmolVLAFlowPolicy":
        """Loads ``SmolVLAPolicy.from_pretrained(repo_or_dir)`` and its saved processors.

        A local directory or a hub id; the processors saved beside the weights
        (``policy_preprocessor.json`` / ``policy_postprocessor.json``) carry the dataset
        statistics. Keyword arguments go to the constructor.

        Example:
            >>> import tempfile
            >>> from rfd_torchrl.models.smolvla_tiny import tiny_smolvla, save_smolvla
            >>> d = tempfile.mkdtemp()
            >>> _ = save_smolvla(d + "/ckpt", *tiny_smolvla(d + "/vlm", action_dim=2))
            >>> SmolVLAFlowPolicy.from_pretrained(d + "/ckpt").action_dim
            2
        """
        policy, pre, post = load_checkpoint(_lerobot()["modeling"].SmolVLAPolicy, repo_or_dir, "SmolVLA")
        return cls(policy, pre, post, **kwargs)

    def set_trainable(self, trainable: str) -> None:
        """Sets which parameters train: ``"expert"`` (expert + projections), ``"all"``, ``"none"``.

        Example:
            >>> import tempfile
            >>> from rfd_torchrl.models.smolvla_tiny import tiny_smolvla
            >>> p = SmolVLAFlowPolicy(*tiny_smolvla(tempfile.mkdtemp(), action_dim=2), trainable="none")
            >>> any(q.requires_grad for q in p.parameters())
            False
        """
        if trainable not in TRAINABLE:
            raise ValueError(f"trainable must be one of {TRAINABLE}, got {trainable!r}")
        model = self.policy.model
        for p in self.policy.parameters():
            p.requires_grad_(trainable == "all")
        if trainable == "expert":
            for p in model.vlm_with_expert.lm_expert.parameters():
                p.requires_grad_(True)
            for name in _PROJECTIONS:
                for p in getattr(model, name).parameters():
                    p.requires_grad_(True)
        self.trainable = trainable

    @torch.no_grad()
    def _set_stats_from_postprocessor(self) -> None:
        """Reads the affine action map off LeRobot's unnormaliser: ``a = scale * x + loc``."""
        loc, scale = affine_from_postprocessor(self.postprocessor, self.action_dim)
        self.set_action_stats(loc, scale, min_scale=torch.finfo(torch.float32).tiny)

    # ------------------------------------------------------------------ observations
    def tokenize(self, task: str | Sequence[str]) -> tuple[Tensor, Tensor]:
        """Tokens and attention mask ``[N, T]`` of task strings, through LeRobot's pipeline steps.

        Storing these in data (``observation.language.tokens`` / ``.attention_mask``) avoids
        tokenising in every ``encode``.

        Example:
            >>> import tempfile
            >>> from rfd_torchrl.models.smolvla_tiny import tiny_smolvla
            >>> p = SmolVLAFlowPolicy(*tiny_smolvla(tempfile.mkdtemp(), action_dim=2))
            >>> tokens, mask = p.tokenize(["open the drawer", "push the cube"])
            >>> tokens.shape == mask.shape, mask.dtype
            (True, torch.bool)
        """
        return _tokenize(self._text_steps, task)

    def lerobot_batch(self, observation) -> tuple[dict, torch.Size]:
        """The preprocessed LeRobot batch (flat ``[N]``) of an observation ``[*B]``, and ``B``.

        Example:
            >>> import tempfile
            >>> from rfd_torchrl.models.smolvla_tiny import tiny_smolvla, tiny_observation
            >>> p = SmolVLAFlowPolicy(*tiny_smolvla(tempfile.mkdtemp(), action_dim=2))
            >>> batch, shape = p.lerobot_batch(tiny_observation(p, 2, 3))
            >>> batch["observation.state"].shape[0], shape
            (6, torch.Size([2, 3]))
        """
        batch, shape = gather_inputs(observation, self.key_map, self.config)
        language = language_of(observation, math.prod(shape), self.task)
        if language[0] == "tokens":
            batch[LANG_TOKENS], batch[LANG_MASK] = language[1:]
        else:
            batch[LANG_TOKENS], batch[LANG_MASK] = self.tokenize(language[1])
        out = self._obs_pipeline(batch)
        return out, shape

    # ------------------------------------------------------------------ the interface
    def encode(self, observation) -> TensorDictBase:
        """Prefix pass: embeds images, language and state and fills the expert's key/value cache."""
        model = self.policy.model
        vlm = model.vlm_with_expert
        batch, shape = self.lerobot_batch(observation)
        images, img_masks = self.policy.prepare_images(batch)
        state = self.policy.prepare_state(batch)
        embs, pad_masks, att_masks = model.embed_prefix(images, img_masks, batch[LANG_TOKENS], batch[LANG_MASK],
                                                       state=state)
        att_2d = self._make_att_2d_masks(pad_masks, att_masks)
        position_ids = torch.cumsum(pad_masks, dim=1) - 1
        (prefix_out, _), cache = vlm.forward(attention_mask=att_2d, position_ids=position_ids, past_key_values=None,
                                             inputs_embeds=[embs, None], use_cache=True, fill_kv_cache=True)
        keys, values = [], []
        for layer_idx, layer, self_attn in self._expert_layers():
            k, v = cache[layer_idx]["key_states"], cache[layer_idx]["value_states"]
            if not self_attn:  # cross-attention: the expert projects the cache
                attn = layer.self_attn
                k = attn.k_proj(k.to(attn.k_proj.weight.dtype).flatten(-2)).unflatten(-1, (-1, attn.head_dim))
                v = attn.v_proj(v.to(attn.v_proj.weight.dtype).flatten(-2)).unflatten(-1, (-1, attn.head_dim))
            keys.append(k.transpose(1, 2))  # [N, kv_heads, L, head_dim]
            values.append(v.transpose(1, 2))
        valid = pad_masks.to(prefix_out.dtype).unsqueeze(-1)
        features = (prefix_out * valid).sum(1) / valid.sum(1).clamp_min(1.0)
        n = pad_masks.shape[0]
        context = TensorDict({
            "keys": torch.stack(keys, 1), "values": torch.stack(values, 1),
            "pad_mask": pad_masks, "offset": pad_masks.sum(-1), "features": features.to(torch.float32),
        }, batch_size=[n])
        return context.reshape(shape)

    def velocity(self, z: Tensor, tau: Tensor, context: TensorDictBase) -> Tensor:
        """SmolVLA's action expert over the cached prefix, one flow time per position ``tau [*B, H]``."""
        batch = z.shape[:-2]
        if z.shape[-2:] != (self.horizon, self.action_dim) or tau.shape != z.shape[:-1]:
            raise ValueError(f"expected z [*B, {self.horizon}, {self.action_dim}] and tau [*B, {self.horizon}], "
                             f"got {tuple(z.shape)} and {tuple(tau.shape)}")
        base, group = base_context(context, batch)  # group: chunks per cached prefix
        x = self._embed_suffix(z.reshape(-1, *z.shape[-2:]), tau.reshape(-1, tau.shape[-1]))
        x = self._expert(x, base, group)
        v = self.policy.model.action_out_proj(x.to(torch.float32))
        return v[..., : self.action_dim].reshape(z.shape)

    def features(self, context: TensorDictBase) -> Tensor:
        """Mean of the VLM's final prefix hidden states over valid tokens ``[*B, F]``."""
        return context.get("features")

    @property
    def feature_dim(self) -> int:
        return int(self.policy.model.vlm_with_expert.config.text_config.hidden_size)

    # ------------------------------------------------------------------ the expert
    def _expert_layers(self):
        """``(vlm_layer_index, expert_layer, self_attention)`` for the layers the expert runs (fixed: built once)."""
        if getattr(self, "_layer_plan", None) is None:
            vlm = self.policy.model.vlm_with_expert
            layers = vlm.get_model_layers([vlm.get_vlm_model().text_model, vlm.lm_expert])[1]
            self._layer_plan = [(i, layer, self._is_self_attention(i)) for i, layer in enumerate(layers)
                                if layer is not None]
        return self._layer_plan

    def _is_self_attention(self, layer_idx: int) -> bool:
        vlm = self.policy.model.vlm_with_expert
        every = vlm.self_attn_every_n_layers
        return "cross" not in vlm.attention_mode or (every > 0 and layer_idx % every == 0)

    def _embed_suffix(self, z: Tensor, tau: Tensor) -> Tensor:
        """Action tokens fused with their own time embedding: ``[N, H, A], [N, H] -> [N, H, D]``."""
        model = self.policy.model
        z = F.pad(z, (0, self.config.max_action_dim - self.action_dim))
        action = model.action_in_proj(z)
        width = model.vlm_with_expert.expert_hidden_size
        time = self._time_embedding(tau.reshape(-1), width, self.config.min_period, self.config.max_period,
                                    device=z.device).to(action.dtype).reshape(*tau.shape, width)
        h = F.silu(model.action_time_mlp_in(torch.cat([action, time], dim=-1)))
        return model.action_time_mlp_out(h)

    def _expert(self, x: Tensor, ctx: TensorDictBase, group: int) -> Tensor:
        """Runs the expert layers on tokens ``x [N*S, H, D]`` over ``N`` prefixes, ``S = group``."""
        vlm = self.policy.model.vlm_with_expert
        n_chunks, H, _ = x.shape
        offset = ctx.get("offset").repeat_interleave(group)
        own = torch.arange(H, device=x.device)
        head_dim = self._expert_layers()[0][1].self_attn.head_dim
        # rotary tables, once per call: self-attention layers continue the prefix's positions,
        # cross-attention layers number the action tokens from 0 (as SmolVLA does)
        rope = {True: _rope_tables(offset[:, None] + own, head_dim), False: _rope_tables(own.expand(n_chunks, H), head_dim)}
        prefix_valid = ctx.get("pad_mask")
        for j, (_, layer, self_attn) in enumerate(self._expert_layers()):
            attn = layer.self_attn
            h = layer.input_layernorm(x).to(attn.q_proj.weight.dtype)
            q = _apply_rope(attn.q_proj(h).unflatten(-1, (-1, attn.head_dim)), *rope[self_attn])
            own_kv = None
            if self_attn:
                k = _apply_rope(attn.k_proj(h).unflatten(-1, (-1, attn.head_dim)), *rope[True])
                own_kv = (k, attn.v_proj(h).unflatten(-1, (-1, attn.head_dim)))
            out = self._attention(q, ctx.get("keys")[:, j], ctx.get("values")[:, j], prefix_valid, own_kv, group)
            out = attn.o_proj(out.to(attn.o_proj.weight.dtype)) + x
            x = layer.mlp(layer.post_attention_layernorm(out)) + out
        return vlm.lm_expert.norm(x)

    @staticmethod
    def _attention(q: Tensor, kp: Tensor, vp: Tensor, valid: Tensor, own_kv, group: int) -> Tensor:
        """:func:`~rfd_torchrl.models.lerobot_common.shared_prefix_attention` with causal action tokens."""
        return shared_prefix_attention(q, kp, vp, valid, own_kv, group, causal=True)
