"""π0 and π0.5 (LeRobot) as :class:`~rfd_torchrl.models.FlowPolicy`: PaliGemma prefix, Gemma action expert.

:class:`PI0FlowPolicy` wraps a LeRobot ``PI0Policy`` and :class:`PI05FlowPolicy` a
``PI05Policy`` so that every proposer, loss, resolver and evaluation of the library runs on
them unchanged, as :class:`~rfd_torchrl.models.SmolVLAFlowPolicy` does for SmolVLA. Both
families share one flow convention with the library (``x_t = t * noise + (1 - t) * actions``,
Euler from ``t = 1`` to ``0``) and one structure:

* :meth:`~PI0FlowPolicy.encode` runs LeRobot's processor pipeline (normalisation, the
  instruction tokenised by PaliGemma's tokenizer; for π0.5 the normalised state is
  discretised into the prompt by LeRobot's own step), LeRobot's ``_preprocess_images`` /
  ``embed_prefix`` and **one** prefill pass of PaliGemma that fills the key/value cache. π0
  also feeds the state as one expert token that attends to the prefix and itself only, so
  its keys/values are computed here once and appended to the cache (LeRobot recomputes that
  token at every Euler step). :meth:`~PI0FlowPolicy.expand_context` shares the context
  across ``K`` proposals as stride-0 views; :meth:`~PI0FlowPolicy.velocity` attends ``K``
  chunks to one copy of the cache (no ``repeat``).
* :meth:`~PI0FlowPolicy.velocity` takes **one flow time per action position** ``tau [*B, H]``.
  π0: each action token is fused with its own sinusoidal time embedding by the action-time
  MLP (``action_time_mlp_in/out`` on ``[action_in_proj(z_j), emb(tau_j)]``). π0.5: the time
  conditions the expert through adaRMS; the time MLP (``time_mlp_in/out``) maps each
  ``emb(tau_j)`` to a condition row of token ``j``, and every expert norm (two per layer and
  the final one) modulates token ``j`` with its own row: ``rms(x_j) * (1 + scale_j) +
  shift_j`` and gated residuals ``x_j + y_j * gate_j``. With a uniform time both equal
  LeRobot's ``denoise_step`` (tested). The action tokens of both families attend to each
  other **bidirectionally** (LeRobot's suffix mask ``[1, 0, ..., 0]``): a time change at
  one position reaches every position's velocity, and the horizon is the whole chunk
  (``H = chunk_size``; a shorter chunk would be another network).
* Actions: the policy's ``A`` dataset coordinates, normalised by the affine map of LeRobot's
  own (un)normaliser (MEAN_STD for π0, QUANTILES for π0.5 by default; read off its
  post-processor, so exact for every mode). LeRobot pads actions to ``max_action_dim`` (32
  in the released checkpoints) with zeros; the adapter feeds zeros in the padded
  coordinates at every step and returns the first ``A`` coordinates of the velocity.
  LeRobot instead carries the padded coordinates from its noise; the two agree when the
  padded velocity vanishes at zero (true of the optimal network, whose padded data are
  zero; tested with such a network).
* :meth:`~PI0FlowPolicy.features`: PaliGemma's final prefix hidden states averaged over the
  valid prefix tokens, ``F`` = the VLM width (2048 for PaliGemma-3B).
* ``trainable=``: ``"expert"`` (default): the Gemma action expert and the projections
  (action in/out, the time MLPs, π0's state projection) train, PaliGemma is frozen;
  ``"all"``; ``"none"`` (a frozen teacher).

LeRobot's π modelling needs a patched transformers; on this stack's transformers 4.57
:mod:`rfd_torchrl.models.openpi_gemma` supplies the difference (installed on first use).
Observations follow :class:`~rfd_torchrl.models.SmolVLAFlowPolicy`'s conventions (LeRobot
feature names or a ``key_map``; ``"task"`` strings, stored tokens or a default ``task=``;
images float in ``[0, 1]`` or ``uint8``, channels first).
"""
from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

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

__all__ = ["PI0FlowPolicy", "PI05FlowPolicy", "TRAINABLE", "LANGUAGE", "utf8_codes", "load_instruction_encoder"]

TRAINABLE = ("expert", "all", "none")
LANGUAGE = ("tokens", "utf8")
UTF8_LENGTH = 256  # bytes of an instruction stored as UTF-8 codes (LIBERO's are under 200)
_NO_WEIGHTS = "Returning model without loading pretrained weights"  # LeRobot's π fallback to random weights


def _lerobot(family: str):
    """LeRobot's π modelling for ``family`` (imported lazily), with the transformers mend installed."""
    try:
        from lerobot.processor import TokenizerProcessorStep
        from lerobot.processor.converters import create_transition
        from lerobot.processor.core import TransitionKey

        from rfd_torchrl.models import openpi_gemma

        openpi_gemma.install()
        if family == "pi0":
            from lerobot.policies.pi0 import modeling_pi0 as modeling
            from lerobot.policies.pi0.processor_pi0 import Pi0NewLineProcessor as text_step
            from lerobot.policies.pi0.processor_pi0 import make_pi0_pre_post_processors as make_processors
            policy_cls = modeling.PI0Policy
        else:
            from lerobot.policies.pi05 import modeling_pi05 as modeling
            from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep as text_step
            from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors as make_processors
            policy_cls = modeling.PI05Policy
    except ImportError as err:
        raise missing_stack("smolvla", "PI0FlowPolicy / PI05FlowPolicy", err) from err
    return dict(modeling=modeling, policy=policy_cls, make_processors=make_processors,
                text_steps=(text_step, TokenizerProcessorStep), transition=create_transition, key=TransitionKey)


def utf8_codes(texts: str | Sequence[str], length: int = UTF8_LENGTH) -> tuple[Tensor, Tensor]:
    """Instructions as their UTF-8 bytes ``[N, length]`` and a validity mask: a lossless, model-free encoding.

    π0.5's prompt holds the discretised state, so its model tokens cannot be stored once per
    instruction; data and envs store these codes instead and a policy built with
    ``language="utf8"`` rebuilds the prompt per observation (:func:`decode_utf8` inverts it).

    Example:
        >>> codes, mask = utf8_codes(["open", "go"], length=6)
        >>> codes.tolist()[1], mask.tolist()[1], decode_utf8(codes, mask)
        ([103, 111, 0, 0, 0, 0], [True, True, False, False, False, False], ['open', 'go'])
    """
    texts = [texts] if isinstance(texts, str) else list(texts)
    codes = torch.zeros(len(texts), length, dtype=torch.long)
    mask = torch.zeros(len(texts), length, dtype=torch.bool)
    for i, text in enumerate(texts):
        raw = text.encode("utf-8")
        if len(raw) > length:
            raise ValueError(f"instruction {text!r} is {len(raw)} UTF-8 bytes, more than length = {length}")
        codes[i, : len(raw)] = torch.tensor(list(raw), dtype=torch.long)
        mask[i, : len(raw)] = True
    return codes, mask


def decode_utf8(codes: Tensor, mask: Tensor) -> list[str]:
    """The instructions of :func:`utf8_codes` ``(codes [N, L], mask [N, L])``.

    Example:
        >>> decode_utf8(*utf8_codes(["push the cube"]))
        ['push the cube']
    """
    return [bytes(row[m].tolist()).decode("utf-8") for row, m in zip(codes.cpu(), mask.bool().cpu())]


def load_instruction_encoder(repo_or_dir: str, family: str):
    """What envs and datasets store for an instruction, for a π checkpoint, without loading its weights.

    π0: the instruction's model tokens (the saved pre-processor's newline and tokenizer
    steps; pair with ``language="tokens"``). π0.5: :func:`utf8_codes` (pair with
    ``language="utf8"``), since its tokens depend on the state.

    Example:
        >>> codes, _ = load_instruction_encoder("unused", "pi05")(["open the drawer"])
        >>> codes.shape
        torch.Size([1, 256])
    """
    if family == "pi05":
        return utf8_codes
    if family != "pi0":
        raise ValueError(f"family must be 'pi0' or 'pi05', got {family!r}")
    from lerobot.processor import PolicyProcessorPipeline

    lr = _lerobot(family)
    try:
        pre = PolicyProcessorPipeline.from_pretrained(repo_or_dir, config_filename="policy_preprocessor.json")
    except (OSError, ValueError) as err:
        raise OSError(f"could not load the π0 pre-processor of {repo_or_dir!r} ({err}); without network access "
                      f"download it first (`huggingface-cli download {repo_or_dir}`)") from err
    steps = [st for st in pre.steps if isinstance(st, lr["text_steps"])]

    def encode(texts):
        transition = lr["transition"](observation={}, complementary_data={"task": list(texts)})
        for step in steps:
            transition = step(transition)
        out = transition[lr["key"].OBSERVATION]
        return out[keys.LANG_TOKENS], out[keys.LANG_MASK].bool()

    return encode


class PI0FlowPolicy(FlowPolicy):
    """A LeRobot ``PI0Policy`` as a flow chunk policy with per-position flow times (see the module docstring).

    Args:
        policy: a ``lerobot.policies.pi0.PI0Policy`` (``PI05Policy`` for :class:`PI05FlowPolicy`).

    Keyword Args:
        preprocessor, postprocessor: LeRobot's processor pipelines of this policy
            (LeRobot's factory with ``dataset_stats`` when omitted; it loads PaliGemma's
            tokenizer from the hub).
        dataset_stats: normalisation statistics for the default pipelines.
        key_map: ``{lerobot_feature: observation_key}`` renaming the policy's input features.
        task: the instruction used when an observation carries none.
        trainable: ``"expert"``, ``"all"`` or ``"none"``.
        language: what stored ``observation.language.tokens`` hold: ``"tokens"`` (the model's
            tokens of the whole prompt) or ``"utf8"`` (:func:`utf8_codes` of the instruction;
            the prompt is then built per observation, as π0.5 needs).

    Example:
        >>> import tempfile
        >>> from rfd_torchrl.models.pi0_tiny import tiny_pi0, tiny_observation
        >>> policy = PI0FlowPolicy(*tiny_pi0(tempfile.mkdtemp(), action_dim=2, chunk_size=8))
        >>> ctx = policy.expand_context(policy.encode(tiny_observation(policy, 3)), 4)
        >>> v = policy.velocity(torch.randn(3, 4, 8, 2), torch.rand(3, 4, 8), ctx)
        >>> v.shape, policy.features(ctx).shape
        (torch.Size([3, 4, 8, 2]), torch.Size([3, 4, 32]))
    """

    family = "pi0"

    def __init__(self, policy: nn.Module, preprocessor=None, postprocessor=None, *, dataset_stats=None,
                 key_map: Mapping[str, object] | None = None, task: str | None = None, trainable: str = "expert",
                 language: str = "tokens"):
        lr = _lerobot(self.family)
        if language not in LANGUAGE:
            raise ValueError(f"language must be one of {LANGUAGE}, got {language!r}")
        if not isinstance(policy, lr["policy"]):
            raise TypeError(f"policy must be a LeRobot {lr['policy'].__name__}, got {type(policy).__name__}")
        config = policy.config
        super().__init__(horizon=int(config.chunk_size), action_dim=int(config.action_feature.shape[0]))
        self.policy, self.config = policy, config
        self.language = language
        if preprocessor is None or postprocessor is None:
            pre, post = lr["make_processors"](config, dataset_stats)
            preprocessor = pre if preprocessor is None else preprocessor
            postprocessor = post if postprocessor is None else postprocessor
        self.preprocessor, self.postprocessor = preprocessor, postprocessor
        text_steps = lr["text_steps"]
        for step in preprocessor.steps:
            # LeRobot 0.4.4 defect: Pi05PrepareStateTokenizerProcessorStep saves no config, so a reloaded
            # pipeline pads the state to 32 whatever the policy's max_state_dim (it can go when the
            # step's get_config returns max_state_dim)
            if hasattr(step, "max_state_dim") and type(step).__name__.startswith("Pi05PrepareState"):
                step.max_state_dim = int(config.max_state_dim)
        if not any(isinstance(s, text_steps[1]) for s in preprocessor.steps):
            raise ValueError(f"the preprocessor has no TokenizerProcessorStep; it is not a {self.family} pipeline")
        # with stored tokens, the pipeline runs without its text steps
        self._obs_pipeline = type(preprocessor)(
            steps=[s for s in preprocessor.steps if not isinstance(s, text_steps)], name=preprocessor.name,
            to_transition=preprocessor.to_transition, to_output=preprocessor.to_output)
        self._text_steps = [s for s in preprocessor.steps if isinstance(s, text_steps)
                            or (self.family == "pi05" and type(s).__name__ == "NormalizerProcessorStep")]
        self.input_keys = [k for k, f in config.input_features.items() if f.type.name in ("STATE", "VISUAL")]
        self.key_map = check_key_map(key_map, self.input_keys)
        self.task = task
        self._time_embedding = lr["modeling"].create_sinusoidal_pos_embedding
        self._make_att_2d_masks = lr["modeling"].make_att_2d_masks
        self._transition, self._obs_key = lr["transition"], lr["key"].OBSERVATION
        self.set_trainable(trainable)
        loc, scale = affine_from_postprocessor(self.postprocessor, self.action_dim)
        self.set_action_stats(loc, scale, min_scale=torch.finfo(torch.float32).tiny)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_pretrained(cls, repo_or_dir: str, **kwargs) -> "PI0FlowPolicy":
        """Loads the LeRobot policy of ``repo_or_dir`` (e.g. ``lerobot/pi05_libero``) and its saved processors.

        A local directory or a hub id; a missing or weightless checkpoint is an ``OSError``
        that says how to download it (LeRobot itself would return random weights).
        Keyword arguments go to the constructor.

        Example:
            >>> import tempfile
            >>> from rfd_torchrl.models.pi0_tiny import tiny_pi0, save_pi0, load_tiny_pi0
            >>> d = tempfile.mkdtemp()
            >>> load_tiny_pi0(save_pi0(d + "/ckpt", *tiny_pi0(d, action_dim=2))).action_dim
            2
        """
        lr = _lerobot(cls.family)
        arch_file = Path(repo_or_dir) / "tiny_architecture.json"
        size = contextlib.nullcontext()
        if arch_file.is_file():  # written by rfd_torchrl.models.pi0_tiny.save_pi0: build it at its size
            from rfd_torchrl.models.pi0_tiny import tiny_architecture

            arch = json.loads(arch_file.read_text())
            size = tiny_architecture(arch, vocab_size=arch.pop("vocab_size"))
        with size:
            policy, pre, post = load_checkpoint(lr["policy"], repo_or_dir, cls.family, weights_marker=_NO_WEIGHTS)
        return cls(policy, pre, post, **kwargs)

    def _trainable_modules(self) -> list[nn.Module]:
        model = self.policy.model
        names = ["action_in_proj", "action_out_proj", "state_proj", "action_time_mlp_in", "action_time_mlp_out"]
        return [model.paligemma_with_expert.gemma_expert.model] + [getattr(model, n) for n in names]

    def set_trainable(self, trainable: str) -> None:
        """Sets which parameters train: ``"expert"`` (Gemma expert + projections), ``"all"``, ``"none"``.

        Example:
            >>> import tempfile
            >>> from rfd_torchrl.models.pi0_tiny import tiny_pi0
            >>> p = PI0FlowPolicy(*tiny_pi0(tempfile.mkdtemp(), action_dim=2), trainable="none")
            >>> any(q.requires_grad for q in p.parameters())
            False
        """
        if trainable not in TRAINABLE:
            raise ValueError(f"trainable must be one of {TRAINABLE}, got {trainable!r}")
        for p in self.policy.parameters():
            p.requires_grad_(trainable == "all")
        if trainable == "expert":
            for module in self._trainable_modules():
                for p in module.parameters():
                    p.requires_grad_(True)
        self.trainable = trainable

    # ------------------------------------------------------------------ observations
    def tokenize(self, task: str | Sequence[str], state: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Tokens and attention mask ``[N, T]`` of task strings, through LeRobot's text steps.

        π0.5's prompt carries the discretised normalised state, so it needs the raw
        ``state [N, S]`` too; π0 ignores it.

        Example:
            >>> import tempfile
            >>> from rfd_torchrl.models.pi0_tiny import tiny_pi0
            >>> p = PI0FlowPolicy(*tiny_pi0(tempfile.mkdtemp(), action_dim=2))
            >>> tokens, mask = p.tokenize(["open the drawer", "push the cube"])
            >>> tokens.shape == mask.shape, mask.dtype
            (True, torch.bool)
        """
        tasks = [task] if isinstance(task, str) else list(task)
        obs = {}
        if self.family == "pi05":
            if state is None:
                raise ValueError("π0.5 tokenises the state with the task: pass state=")
            obs["observation.state"] = state.to(torch.float32)
        transition = self._transition(observation=obs, complementary_data={"task": tasks})
        for step in self._text_steps:
            transition = step(transition)
        out = transition[self._obs_key]
        return out[keys.LANG_TOKENS], out[keys.LANG_MASK].bool()

    def lerobot_batch(self, observation) -> tuple[dict, torch.Size]:
        """The preprocessed LeRobot batch (flat ``[N]``) of an observation ``[*B]``, and ``B``.

        Example:
            >>> import tempfile
            >>> from rfd_torchrl.models.pi0_tiny import tiny_pi0, tiny_observation
            >>> p = PI0FlowPolicy(*tiny_pi0(tempfile.mkdtemp(), action_dim=2))
            >>> batch, shape = p.lerobot_batch(tiny_observation(p, 2, 3))
            >>> batch["observation.language.tokens"].shape[0], shape
            (6, torch.Size([2, 3]))
        """
        batch, shape = gather_inputs(observation, self.key_map, self.config)
        language = language_of(observation, math.prod(shape), self.task)
        if language[0] == "tokens" and self.language == "tokens":
            batch[keys.LANG_TOKENS], batch[keys.LANG_MASK] = language[1:]
            return self._obs_pipeline(batch), shape
        batch["task"] = decode_utf8(*language[1:]) if language[0] == "tokens" else language[1]
        return self.preprocessor(batch), shape

    # ------------------------------------------------------------------ the interface
    def encode(self, observation) -> TensorDictBase:
        """Prefix pass: embeds images and language (π0.5: and the state prompt), fills the expert's key/value cache."""
        model = self.policy.model
        pwe = model.paligemma_with_expert
        batch, shape = self.lerobot_batch(observation)
        images, img_masks = self.policy._preprocess_images(batch)
        embs, pad_masks, att_masks = model.embed_prefix(images, img_masks, batch[keys.LANG_TOKENS],
                                                       batch[keys.LANG_MASK])
        att_4d = model._prepare_attention_masks_4d(self._make_att_2d_masks(pad_masks, att_masks))
        position_ids = torch.cumsum(pad_masks, dim=1) - 1
        pwe.paligemma.language_model.config._attn_implementation = "eager"
        (prefix_out, _), cache = pwe.forward(attention_mask=att_4d, position_ids=position_ids, past_key_values=None,
                                             inputs_embeds=[embs, None], use_cache=True)
        keys_, values = (torch.stack([getattr(layer, a) for layer in cache.layers], 1) for a in ("keys", "values"))
        valid = pad_masks.to(prefix_out.dtype).unsqueeze(-1)
        features = (prefix_out * valid).sum(1) / valid.sum(1).clamp_min(1.0)
        context = TensorDict({"keys": keys_, "values": values, "pad_mask": pad_masks,  # keys [N, layers, kv, L, hd]
                              "offset": pad_masks.sum(-1), "features": features.to(torch.float32)},
                             batch_size=[pad_masks.shape[0]])
        context = self._extend_prefix(context, batch)
        return context.reshape(shape)

    def _extend_prefix(self, context: TensorDictBase, batch: dict) -> TensorDictBase:
        """π0: the state token (it attends to the prefix and itself only) joins the cache once per observation."""
        model = self.policy.model
        state = self.policy.prepare_state(batch).to(model.state_proj.weight.dtype)
        x = model.state_proj(state)[:, None]  # [N, 1, D]
        own = []
        self._expert(x, context, 1, cond=None, own_out=own)
        context = context.clone(recurse=False)
        context.set("keys", torch.cat([context.get("keys"), torch.stack([k for k, _ in own], 1)], dim=-2))
        context.set("values", torch.cat([context.get("values"), torch.stack([v for _, v in own], 1)], dim=-2))
        context.set("pad_mask", F.pad(context.get("pad_mask"), (0, 1), value=True))
        context.set("offset", context.get("offset") + 1)
        return context

    def velocity(self, z: Tensor, tau: Tensor, context: TensorDictBase) -> Tensor:
        """The Gemma action expert over the cached prefix, one flow time per position ``tau [*B, H]``."""
        batch = z.shape[:-2]
        if z.shape[-2:] != (self.horizon, self.action_dim) or tau.shape != z.shape[:-1]:
            raise ValueError(f"expected z [*B, {self.horizon}, {self.action_dim}] and tau [*B, {self.horizon}], "
                             f"got {tuple(z.shape)} and {tuple(tau.shape)}")
        base, group = base_context(context, batch)  # group: chunks per cached prefix
        x, cond = self._embed_suffix(z.reshape(-1, *z.shape[-2:]), tau.reshape(-1, tau.shape[-1]))
        x = self._expert(x, base, group, cond=cond)
        v = self.policy.model.action_out_proj(x.to(torch.float32))
        return v[..., : self.action_dim].reshape(z.shape)

    def features(self, context: TensorDictBase) -> Tensor:
        """Mean of PaliGemma's final prefix hidden states over valid tokens ``[*B, F]``."""
        return context.get("features")

    @property
    def feature_dim(self) -> int:
        """``F`` of :meth:`features`: PaliGemma's text width (2048 for PaliGemma-3B, 32 for the tiny model)."""
        return int(self.policy.model.paligemma_with_expert.paligemma.config.text_config.hidden_size)

    # ------------------------------------------------------------------ the expert
    def _time(self, tau: Tensor, width: int) -> Tensor:
        """LeRobot's sinusoidal time embedding of every entry of ``tau [N, H]`` -> ``[N, H, width]``."""
        emb = self._time_embedding(tau.reshape(-1), width, self.config.min_period, self.config.max_period,
                                   device=tau.device)
        return emb.to(tau.dtype).reshape(*tau.shape, width)

    def _embed_suffix(self, z: Tensor, tau: Tensor) -> tuple[Tensor, Tensor | None]:
        """π0: action tokens fused with their own time embedding by the action-time MLP; no condition."""
        model = self.policy.model
        action = model.action_in_proj(F.pad(z, (0, self.config.max_action_dim - self.action_dim)))
        time = self._time(tau.to(torch.float32), action.shape[-1]).to(action.dtype)
        h = F.silu(model.action_time_mlp_in(torch.cat([action, time], dim=-1)))
        return model.action_time_mlp_out(h), None

    def _expert(self, x: Tensor, ctx: TensorDictBase, group: int, *, cond: Tensor | None, own_out=None) -> Tensor:
        """Runs the Gemma expert on tokens ``x [N*S, T, D]`` over ``N`` cached prefixes, ``S = group``.

        Tokens attend to the valid prefix and to all ``T`` tokens of their own chunk; ``cond``
        (``[N*S, T, C]`` or ``None``) is the adaRMS condition of each token. ``own_out``, a
        list, receives each layer's own keys/values ``[N, kv, T, hd]`` (``group = 1``).
        """
        from transformers.models.gemma.modeling_gemma import apply_rotary_pos_emb

        expert = self.policy.model.paligemma_with_expert.gemma_expert.model
        n_chunks, T, _ = x.shape
        positions = ctx.get("offset").repeat_interleave(group)[:, None] + torch.arange(T, device=x.device)
        cos, sin = expert.rotary_emb(x, positions)  # [N*S, T, hd]
        valid = ctx.get("pad_mask")
        for j, layer in enumerate(expert.layers):
            attn = layer.self_attn
            h, gate = layer.input_layernorm(x, cond)
            h = h.to(attn.q_proj.weight.dtype)
            q, k = (p(h).unflatten(-1, (-1, attn.head_dim)) for p in (attn.q_proj, attn.k_proj))
            q, k = apply_rotary_pos_emb(q, k, cos, sin, unsqueeze_dim=2)
            v = attn.v_proj(h).unflatten(-1, (-1, attn.head_dim))
            if own_out is not None:
                own_out.append((k.transpose(1, 2), v.transpose(1, 2)))
            out = shared_prefix_attention(q, ctx.get("keys")[:, j], ctx.get("values")[:, j], valid, (k, v), group,
                                          causal=False)
            out = attn.o_proj(out.to(attn.o_proj.weight.dtype))
            x = x + out if gate is None else x + out * gate
            h, gate = layer.post_attention_layernorm(x, cond)
            out = layer.mlp(h)
            x = x + out if gate is None else x + out * gate
        return expert.norm(x, cond)[0]


class PI05FlowPolicy(PI0FlowPolicy):
    """A LeRobot ``PI05Policy`` as a flow chunk policy: per-position time through adaRMS (module docstring).

    Same arguments as :class:`PI0FlowPolicy`. The state is not an expert token: LeRobot's
    processor writes it, normalised and discretised into 256 bins, into the prompt.

    Example:
        >>> import tempfile
        >>> from rfd_torchrl.models.pi0_tiny import tiny_pi0, tiny_observation
        >>> policy = PI05FlowPolicy(*tiny_pi0(tempfile.mkdtemp(), family="pi05", action_dim=2))
        >>> ctx = policy.encode(tiny_observation(policy, 3))
        >>> policy.velocity(torch.randn(3, 8, 2), torch.rand(3, 8), ctx).shape
        torch.Size([3, 8, 2])
    """

    family = "pi05"

    def _trainable_modules(self) -> list[nn.Module]:
        model = self.policy.model
        names = ["action_in_proj", "action_out_proj", "time_mlp_in", "time_mlp_out"]
        return [model.paligemma_with_expert.gemma_expert.model] + [getattr(model, n) for n in names]

    def _extend_prefix(self, context: TensorDictBase, batch: dict) -> TensorDictBase:
        return context  # the state is in the prompt

    def _embed_suffix(self, z: Tensor, tau: Tensor) -> tuple[Tensor, Tensor]:
        """π0.5: action tokens, and one adaRMS condition row per token from the time MLP."""
        model = self.policy.model
        action = model.action_in_proj(F.pad(z, (0, self.config.max_action_dim - self.action_dim)))
        time = self._time(tau.to(torch.float32), action.shape[-1])
        cond = F.silu(model.time_mlp_out(F.silu(model.time_mlp_in(time))))
        return action, cond
