"""A named mend: LeRobot 0.4.4's π0 / π0.5 on the stock ``transformers`` 4.57 of this stack.

LeRobot's ``modeling_pi0`` / ``modeling_pi05`` are written against a patched transformers
(the ``fix/lerobot_openpi`` branch, i.e. openpi's ``transformers_replace`` files); PyPI's
transformers cannot run them. ``PI0Pytorch.__init__`` first refuses to build
(``ValueError: An incorrect transformer version is used``, because the module
``transformers.models.siglip.check`` does not exist), and past that check the stock Gemma
differs from what the π models expect in five places:

1. ``GemmaRMSNorm`` takes a condition and returns ``(normed, gate)``: adaptive RMSNorm
   (adaRMS, π0.5's time conditioning) is ``rms(x) * (1 + scale) + shift`` with
   ``scale, shift, gate = dense(cond)``, and the block's residuals are gated,
   ``x + y * gate``; without a condition it is the usual ``rms(x) * (1 + weight)``, gate ``None``.
2. The decoder layers and ``GemmaModel.forward`` pass ``adarms_cond`` to every norm.
3. ``GemmaModel.forward`` does not multiply the input embeddings by ``sqrt(width)`` (LeRobot
   scales the language embeddings itself).
4. With a cache and ``use_cache=False`` (the action expert in ``denoise_step``), the layer
   attends to ``cat(cache, own)`` without appending to the cache; stock 4.57 appends, so
   every Euler step would see the previous steps' action tokens.
5. ``PaliGemmaModel.get_image_features`` does not divide by ``sqrt(width)``.

:func:`install` applies exactly these changes to the imported transformers modules (once;
a no-op where the patched branch is installed). It changes Gemma in this process: stock
Gemma language models built afterwards follow openpi's semantics, as they would with
LeRobot's branch installed. One extension beyond openpi: the condition may carry one row
per token (``cond [N, T, C]`` against ``x [N, T, D]``), which is how
:class:`~rfd_torchrl.models.pi0.PI05FlowPolicy` gives each action position its own flow time.

It targets transformers 4.57.x with LeRobot 0.4.4; it can go when LeRobot's π models run on
the transformers release this stack pins (``transformers.models.siglip.check`` importable
without it).
"""
from __future__ import annotations

import sys
import types

import torch
from torch import nn

__all__ = ["install", "installed", "AdaptiveGemmaNorm"]

_STATE = {"installed": False}


class AdaptiveGemmaNorm(nn.Module):
    """Gemma's RMSNorm with adaRMS conditioning: ``rms(x) * (1 + scale) + shift`` and a gate.

    ``scale, shift, gate = dense(cond)`` split in three; ``cond`` is ``[N, C]`` (one per
    sequence, broadcast over tokens, as openpi) or ``[N, T, C]`` (one per token). Returns
    ``(normed, gate)``; the caller's residual is ``x + y * gate``.

    Example:
        >>> norm = AdaptiveGemmaNorm(4, cond_dim=3)
        >>> out, gate = norm(torch.randn(2, 5, 4), torch.randn(2, 5, 3))
        >>> out.shape, gate.shape
        (torch.Size([2, 5, 4]), torch.Size([2, 5, 4]))
    """

    def __init__(self, dim: int, eps: float = 1e-6, cond_dim: int | None = None):
        super().__init__()
        if cond_dim is None:
            raise ValueError("AdaptiveGemmaNorm needs cond_dim (use GemmaRMSNorm without a condition)")
        self.eps, self.dim, self.cond_dim = eps, dim, cond_dim
        self.dense = nn.Linear(cond_dim, 3 * dim)
        nn.init.zeros_(self.dense.weight)

    def forward(self, x, cond=None):
        if cond is None:
            raise ValueError("an adaptive (adaRMS) norm needs its condition (adarms_cond)")
        dtype = x.dtype
        normed = x * torch.rsqrt(x.float().square().mean(-1, keepdim=True) + self.eps)
        modulation = self.dense(cond)
        if modulation.ndim == x.ndim - 1:  # one condition per sequence
            modulation = modulation.unsqueeze(-2)
        scale, shift, gate = modulation.chunk(3, dim=-1)
        normed = normed * (1 + scale.float()) + shift.float()
        return normed.to(dtype), gate.to(dtype)


def installed() -> bool:
    """Whether LeRobot's π models can be built here (the mend or the patched branch is in place).

    Example:
        >>> install(); installed()
        True
    """
    try:
        from transformers.models.siglip import check

        return bool(check.check_whether_transformers_replace_is_installed_correctly())
    except ImportError:
        return False


def install() -> None:
    """Applies the five changes of the module docstring to transformers' Gemma / PaliGemma (idempotent).

    Example:
        >>> install()
        >>> from transformers.models.gemma.modeling_gemma import GemmaRMSNorm
        >>> out, gate = GemmaRMSNorm(4)(torch.randn(2, 4))
        >>> gate is None
        True
    """
    if _STATE["installed"] or installed():
        return
    import transformers
    from transformers.models.gemma import modeling_gemma as mg
    from transformers.models.paligemma import modeling_paligemma as mp

    if not transformers.__version__.startswith("4.57."):
        raise ImportError(f"rfd_torchrl's openpi mend targets transformers 4.57.x, found {transformers.__version__}; "
                          "install LeRobot's branch (`pip install 'lerobot[pi]'` from source) instead")

    # the marker LeRobot's PI0Pytorch checks
    check = types.ModuleType("transformers.models.siglip.check")
    check.check_whether_transformers_replace_is_installed_correctly = lambda: True
    sys.modules[check.__name__] = check
    transformers.models.siglip.check = check

    def norm_forward(self, x, cond=None):  # (1): a plain norm returns (normed, None)
        out = self._norm(x.float()) * (1.0 + self.weight.float())
        return out.type_as(x), None

    def gated_residual(x, y, gate):
        return x + y if gate is None else x + y * gate

    def adaptive(config):
        return getattr(config, "adarms_cond_dim", None) if getattr(config, "use_adarms", False) else None

    layer_init = mg.GemmaDecoderLayer.__init__
    model_init = mg.GemmaModel.__init__

    def decoder_init(self, config, layer_idx):
        layer_init(self, config, layer_idx)
        if adaptive(config):
            self.input_layernorm = AdaptiveGemmaNorm(config.hidden_size, config.rms_norm_eps, adaptive(config))
            self.post_attention_layernorm = AdaptiveGemmaNorm(config.hidden_size, config.rms_norm_eps,
                                                              adaptive(config))

    def gemma_init(self, config):
        model_init(self, config)
        if adaptive(config):
            self.norm = AdaptiveGemmaNorm(config.hidden_size, config.rms_norm_eps, adaptive(config))

    def attention_forward(self, hidden_states, position_embeddings, attention_mask, past_key_values=None,
                          cache_position=None, use_cache=False, **kwargs):  # (4)
        shape = (*hidden_states.shape[:-1], -1, self.head_dim)
        q = self.q_proj(hidden_states).view(shape).transpose(1, 2)
        k = self.k_proj(hidden_states).view(shape).transpose(1, 2)
        v = self.v_proj(hidden_states).view(shape).transpose(1, 2)
        q, k = mg.apply_rotary_pos_emb(q, k, *position_embeddings)
        if past_key_values is not None:
            if use_cache:
                k, v = past_key_values.update(k, v, self.layer_idx, {"cache_position": cache_position})
            else:
                layer = past_key_values.layers[self.layer_idx]
                k, v = torch.cat([layer.keys, k], dim=2), torch.cat([layer.values, v], dim=2)
        out, weights = mg.eager_attention_forward(self, q, k, v, attention_mask, scaling=self.scaling,
                                                  dropout=0.0 if not self.training else self.attention_dropout)
        return self.o_proj(out.reshape(*hidden_states.shape[:-1], -1).contiguous()), weights

    def decoder_forward(self, hidden_states, attention_mask=None, position_ids=None, past_key_values=None,
                        use_cache=False, cache_position=None, position_embeddings=None, adarms_cond=None, **kwargs):
        h, gate = self.input_layernorm(hidden_states, adarms_cond)  # (2)
        h, _ = self.self_attn(hidden_states=h, position_embeddings=position_embeddings, attention_mask=attention_mask,
                              past_key_values=past_key_values, cache_position=cache_position, use_cache=use_cache)
        hidden_states = gated_residual(hidden_states, h, gate)
        h, gate = self.post_attention_layernorm(hidden_states, adarms_cond)
        return gated_residual(hidden_states, self.mlp(h), gate)

    def model_forward(self, input_ids=None, attention_mask=None, position_ids=None, past_key_values=None,
                      inputs_embeds=None, use_cache=None, cache_position=None, adarms_cond=None, **kwargs):
        from transformers.cache_utils import DynamicCache
        from transformers.masking_utils import create_causal_mask
        from transformers.modeling_outputs import BaseModelOutputWithPast

        if (input_ids is None) == (inputs_embeds is None):
            raise ValueError("give exactly one of input_ids or inputs_embeds")
        if inputs_embeds is None:
            inputs_embeds = self.embed_tokens(input_ids)
        use_cache = self.config.use_cache if use_cache is None else use_cache
        if use_cache and past_key_values is None:
            past_key_values = DynamicCache(config=self.config)
        if cache_position is None:
            seen = past_key_values.get_seq_length() if past_key_values is not None else 0
            cache_position = torch.arange(seen, seen + inputs_embeds.shape[1], device=inputs_embeds.device)
        if position_ids is None:
            position_ids = cache_position.unsqueeze(0)
        mask = attention_mask
        if mask is None or mask.ndim != 4:  # LeRobot passes its own additive 4-D mask
            mask = create_causal_mask(config=self.config, input_embeds=inputs_embeds, attention_mask=attention_mask,
                                      cache_position=cache_position, past_key_values=past_key_values,
                                      position_ids=position_ids)
        h = inputs_embeds
        if len(self.layers) and self.layers[0].self_attn.q_proj.weight.dtype == torch.bfloat16:
            h = h.to(torch.bfloat16)
        rope = self.rotary_emb(h, position_ids)
        for layer in self.layers[: self.config.num_hidden_layers]:  # (3): no sqrt(width) input scaling
            h = layer(h, attention_mask=mask, position_ids=position_ids, past_key_values=past_key_values,
                      use_cache=use_cache, cache_position=cache_position, position_embeddings=rope,
                      adarms_cond=adarms_cond)
        h, _ = self.norm(h, adarms_cond)
        return BaseModelOutputWithPast(last_hidden_state=h, past_key_values=past_key_values if use_cache else None)

    def image_features(self, pixel_values):  # (5)
        return self.multi_modal_projector(self.vision_tower(pixel_values).last_hidden_state)

    mg.GemmaRMSNorm.forward = norm_forward
    mg._gated_residual = gated_residual
    mg.GemmaDecoderLayer.__init__ = decoder_init
    mg.GemmaModel.__init__ = gemma_init
    mg.GemmaAttention.forward = attention_forward
    mg.GemmaDecoderLayer.forward = decoder_forward
    mg.GemmaModel.forward = model_forward
    mp.PaliGemmaModel.get_image_features = image_features
    _STATE["installed"] = True
