"""A tiny SmolVLA built offline (random weights): for tests, docs and CPU benchmarks.

:func:`tiny_smolvla` writes a small SmolVLM directory (a Llama text tower of width 64
and 4 layers, a 2-layer SigLIP vision tower of width 32 on 64-pixel images, a byte-level
BPE tokenizer with SmolVLM's special tokens, the processor files; about 40 KB) and builds a
LeRobot ``SmolVLAPolicy`` on it with ``load_vlm_weights=False``, so nothing is downloaded
(LeRobot's versions: ``requirements/lerobot.txt``). It is the real LeRobot code path at a size that runs in
milliseconds on a CPU. :func:`smolvla_base_config` is the full-size ``smolvla_base``
architecture written out by hand, for benchmarks with random weights on a GPU.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
from pathlib import Path

import torch
from tensordict import NonTensorStack, TensorDict

from rfd_torchrl.utils.optional import optional_stack

__all__ = ["write_tiny_vlm", "tiny_smolvla", "tiny_observation", "save_smolvla", "smolvla_base_config",
           "write_smolvlm2_500m_config", "TASKS"]

TASKS = ("pick up the red block and place it in the bowl", "open the top drawer", "push the cube to the goal")
_SPECIAL = ("<|endoftext|>", "<|im_start|>", "<fake_token_around_image>", "<image>", "<global-img>",
            "<end_of_utterance>")


def write_tiny_vlm(directory: str | os.PathLike, *, hidden: int = 64, layers: int = 4, image_size: int = 64,
                   corpus=TASKS) -> Path:
    """Writes a tiny SmolVLM (config, tokenizer, processor files) into ``directory``; idempotent.

    Example:
        >>> import tempfile
        >>> d = write_tiny_vlm(tempfile.mkdtemp())
        >>> sorted(p.name for p in d.iterdir())[:2]
        ['config.json', 'preprocessor_config.json']
    """
    with optional_stack("smolvla", "write_tiny_vlm"):
        from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
        from transformers import PreTrainedTokenizerFast, SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor
        from transformers.models.smolvlm.video_processing_smolvlm import SmolVLMVideoProcessor

    directory = Path(directory)
    if (directory / "config.json").exists():
        return directory
    directory.mkdir(parents=True, exist_ok=True)
    bpe = Tokenizer(models.BPE(unk_token=None))
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    bpe.train_from_iterator([t + "\n" for t in corpus], trainers.BpeTrainer(
        vocab_size=400, special_tokens=list(_SPECIAL), initial_alphabet=pre_tokenizers.ByteLevel.alphabet()))
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=bpe, pad_token="<|endoftext|>", bos_token="<|im_start|>", eos_token="<end_of_utterance>",
        extra_special_tokens={"fake_image_token": "<fake_token_around_image>", "image_token": "<image>",
                              "global_image_token": "<global-img>", "end_of_utterance_token": "<end_of_utterance>"})
    heads, kv_heads = 4, 2
    config = SmolVLMConfig(
        text_config=dict(model_type="llama", hidden_size=hidden, intermediate_size=2 * hidden, num_hidden_layers=layers,
                         num_attention_heads=heads, num_key_value_heads=kv_heads, head_dim=hidden // heads,
                         vocab_size=len(tokenizer), max_position_embeddings=1024, pad_token_id=tokenizer.pad_token_id),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                           image_size=image_size, patch_size=16),
        scale_factor=2, image_token_id=tokenizer.convert_tokens_to_ids("<image>"), vocab_size=len(tokenizer))
    config.save_pretrained(directory)
    size = {"longest_edge": image_size}
    SmolVLMProcessor(image_processor=SmolVLMImageProcessor(size=size, max_image_size=size, do_image_splitting=False),
                     tokenizer=tokenizer, video_processor=SmolVLMVideoProcessor(size=size, max_image_size=size),
                     image_seq_len=4).save_pretrained(directory)
    return directory


def tiny_smolvla(directory: str | os.PathLike, *, state_dim: int = 6, action_dim: int = 4,
                 image_keys=("observation.images.image",), image_size: int = 64, chunk_size: int = 16,
                 n_action_steps: int | None = None, num_steps: int = 10, max_dim: int = 8, num_vlm_layers: int = 4,
                 seed: int = 0, dataset_stats: dict | None = None, device: str = "cpu", **config_overrides):
    """A random-weight LeRobot ``SmolVLAPolicy`` on a tiny SmolVLM, and its processors.

    Returns ``(policy, preprocessor, postprocessor)``: pass them to
    :class:`~rfd_torchrl.models.smolvla.SmolVLAFlowPolicy`. Weights are seeded by ``seed``
    (the global RNG is left as it was). ``dataset_stats`` defaults to seeded MEAN_STD
    statistics for state and action. ``device`` is where LeRobot's processors put the
    observations (move the policy there too). Other keywords go to ``SmolVLAConfig``.

    Example:
        >>> import tempfile
        >>> policy, pre, post = tiny_smolvla(tempfile.mkdtemp(), action_dim=3)
        >>> policy.config.action_feature.shape
        (3,)
    """
    with optional_stack("smolvla", "tiny_smolvla"):
        from lerobot.configs.types import FeatureType, PolicyFeature
        from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
        from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
        from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    directory = Path(directory)
    vlm = write_tiny_vlm(directory / "vlm", image_size=image_size)  # kept if already written (e.g. full size)
    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (state_dim,))}
    inputs.update({k: PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)) for k in image_keys})
    config = SmolVLAConfig(
        vlm_model_name=str(vlm), load_vlm_weights=False, device=device, resize_imgs_with_padding=(image_size, image_size),
        chunk_size=chunk_size, n_action_steps=chunk_size if n_action_steps is None else n_action_steps,
        num_steps=num_steps, num_vlm_layers=num_vlm_layers, max_state_dim=max_dim, max_action_dim=max_dim, input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))}, **config_overrides)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        with contextlib.redirect_stdout(io.StringIO()):  # LeRobot prints layer counts
            policy = SmolVLAPolicy(config)
        if dataset_stats is None:
            g = torch.Generator().manual_seed(seed)
            dataset_stats = {
                "observation.state": {"mean": torch.randn(state_dim, generator=g),
                                      "std": torch.rand(state_dim, generator=g) + 0.5},
                "action": {"mean": torch.randn(action_dim, generator=g), "std": torch.rand(action_dim, generator=g) + 0.5},
            }
    policy.eval()
    pre, post = make_smolvla_pre_post_processors(config, dataset_stats)
    return policy, pre, post


def tiny_observation(policy, *batch: int, seed: int = 0, tasks=TASKS) -> TensorDict:
    """A random observation ``[*batch]`` for a (tiny) SmolVLA: images in ``[0, 1]``, state, task strings.

    ``policy`` is a :class:`~rfd_torchrl.models.smolvla.SmolVLAFlowPolicy` or a
    ``SmolVLAPolicy``; keys follow the adapter's ``key_map`` when it has one.

    Example:
        >>> import tempfile
        >>> td = tiny_observation(tiny_smolvla(tempfile.mkdtemp())[0], 2)
        >>> td["observation.images.image"].shape, list(td["task"])
        (torch.Size([2, 3, 64, 64]), ['pick up the red block and place it in the bowl', 'open the top drawer'])
    """
    config = policy.config
    key_map = getattr(policy, "key_map", {})
    g = torch.Generator().manual_seed(seed)
    shape = torch.Size(batch)
    out = TensorDict({}, batch_size=shape)
    for k, feature in config.input_features.items():
        if feature.type.name == "VISUAL":
            value = torch.rand(*shape, *feature.shape, generator=g)
        elif feature.type.name == "STATE":
            value = torch.randn(*shape, *feature.shape, generator=g)
        else:
            continue
        out.set(key_map.get(k, k), value)
    n = shape.numel()
    names = [tasks[i % len(tasks)] for i in range(n)]
    out.set("task", NonTensorStack.from_list(names).reshape(shape) if shape else names[0])
    return out


def save_smolvla(directory: str | os.PathLike, policy, preprocessor, postprocessor) -> Path:
    """Saves a SmolVLA policy and its processors as LeRobot does (``from_pretrained`` reads it back).

    Example:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> (save_smolvla(d + "/ckpt", *tiny_smolvla(d)) / "config.json").exists()
        True
    """
    directory = Path(directory)
    policy.save_pretrained(directory)
    preprocessor.save_pretrained(directory)
    postprocessor.save_pretrained(directory)
    return directory


def smolvla_base_config(**overrides) -> dict:
    """Keyword arguments of :func:`tiny_smolvla` for the full-size ``smolvla_base`` architecture.

    SmolVLM2-500M (16 of its 32 text layers, hidden 960, 15 heads / 5 key-value heads of
    64), an action expert at 0.75 width with cross-attention and self-attention every
    second layer, chunk 50, 10 Euler steps, 512-pixel images, state and action padded to 32.
    Write the SmolVLM2-500M architecture first (:func:`write_smolvlm2_500m_config` into
    ``directory / "vlm"``), then call ``tiny_smolvla(directory, **smolvla_base_config())``.

    Example:
        >>> smolvla_base_config()["num_vlm_layers"]
        16
    """
    config = dict(chunk_size=50, num_steps=10, num_vlm_layers=16, expert_width_multiplier=0.75, max_dim=32,
                  attention_mode="cross_attn", self_attn_every_n_layers=2, image_size=512, tokenizer_max_length=48)
    config.update(overrides)
    return config


def write_smolvlm2_500m_config(directory: str | os.PathLike) -> Path:
    """Writes a SmolVLM directory with SmolVLM2-500M's architecture and a tiny tokenizer (random weights).

    Text tower: Llama, hidden 960, 32 layers, 15 heads, 5 key-value heads, head 64,
    intermediate 2560; vision: SigLIP hidden 768, 12 layers, 12 heads, 512 px, patch 16;
    pixel-shuffle scale 4 (64 image tokens per camera).

    Example:
        >>> import tempfile
        >>> cfg = json.loads((write_smolvlm2_500m_config(tempfile.mkdtemp()) / "config.json").read_text())
        >>> cfg["text_config"]["hidden_size"], cfg["vision_config"]["image_size"]
        (960, 512)
    """
    directory = write_tiny_vlm(directory, image_size=512)
    path = directory / "config.json"
    cfg = json.loads(path.read_text())
    cfg["text_config"].update(hidden_size=960, intermediate_size=2560, num_hidden_layers=32, num_attention_heads=15,
                              num_key_value_heads=5, head_dim=64, rms_norm_eps=1e-5, rope_theta=100000.0)
    cfg["vision_config"].update(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12,
                                image_size=512, patch_size=16)
    cfg["scale_factor"] = 4
    path.write_text(json.dumps(cfg, indent=2))
    return directory
