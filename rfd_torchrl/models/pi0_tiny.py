"""Tiny π0 / π0.5 built offline (random weights): for tests, docs and CPU benchmarks.

LeRobot builds π0 / π0.5 only at PaliGemma's size: its ``get_gemma_config`` knows two Gemma
variants (``gemma_2b``, ``gemma_300m``), and ``PaliGemmaWithExpertModel`` fixes the
SigLIP tower (400 M parameters), the projection width (2048) and the 257 152-token
vocabulary. :func:`tiny_architecture` is a context in which those two variant names stand
for a tiny Gemma (width 32 for the VLM, 16 for the action expert, 2 layers, 8 heads of 8,
one key/value head; 8 heads because LeRobot's joint forward hard-codes 8), the SigLIP tower
is one layer of width 16 on 32-pixel images (4 image tokens per camera) and the vocabulary
is a byte-level BPE trained on a few instructions (:func:`write_tiny_tokenizer`). Everything
else is LeRobot's own code: ``PI0Policy`` / ``PI05Policy``, their processors,
``sample_actions``, ``denoise_step``, saving and loading.

:func:`tiny_pi0` returns ``(policy, preprocessor, postprocessor)`` for
:class:`~rfd_torchrl.models.pi0.PI0FlowPolicy` (``family="pi0"``) or
:class:`~rfd_torchrl.models.pi0.PI05FlowPolicy` (``family="pi05"``); :func:`save_pi0` writes a
checkpoint with its architecture file, which ``from_pretrained`` (and :func:`load_tiny_pi0`) read back.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
from pathlib import Path

import torch

from rfd_torchrl.models.smolvla_tiny import TASKS, tiny_observation
from rfd_torchrl.utils.optional import optional_stack

__all__ = ["TINY_ARCH", "tiny_architecture", "write_tiny_tokenizer", "tiny_pi0", "tiny_observation", "save_pi0",
           "load_tiny_pi0", "FAMILIES"]

FAMILIES = ("pi0", "pi05")
#: the tiny architecture: Gemma for the VLM ("gemma_2b") and the expert ("gemma_300m"), SigLIP, vocabulary
TINY_ARCH = {
    "gemma_2b": dict(width=32, depth=2, mlp_dim=64, num_heads=8, num_kv_heads=1, head_dim=8),
    "gemma_300m": dict(width=16, depth=2, mlp_dim=32, num_heads=8, num_kv_heads=1, head_dim=8),
    "vision": dict(hidden_size=16, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2, patch_size=16),
}
_ARCH_FILE = "tiny_architecture.json"
_SPECIAL = ("<pad>", "<bos>", "<eos>")


def _modeling():
    with optional_stack("smolvla", "tiny_pi0"):
        from lerobot.policies.pi0 import modeling_pi0
        from lerobot.policies.pi05 import modeling_pi05
    return modeling_pi0, modeling_pi05


@contextlib.contextmanager
def tiny_architecture(arch: dict | None = None, *, vocab_size: int):
    """A context in which LeRobot's π0 / π0.5 build at the tiny size ``arch`` (default :data:`TINY_ARCH`).

    Loading a tiny checkpoint needs the same context (:func:`load_tiny_pi0` opens it).

    Example:
        >>> with tiny_architecture(vocab_size=300):
        ...     from lerobot.policies.pi0 import modeling_pi0
        ...     modeling_pi0.get_gemma_config("gemma_300m").width
        16
    """
    from rfd_torchrl.models import openpi_gemma

    openpi_gemma.install()
    arch = TINY_ARCH if arch is None else arch
    m0, m5 = _modeling()
    from lerobot.policies.pi0.modeling_pi0 import GemmaConfig
    from transformers.models.gemma.modeling_gemma import GemmaForCausalLM
    from transformers.models.paligemma.modeling_paligemma import PaliGemmaForConditionalGeneration

    def get_config(variant):
        if variant not in ("gemma_2b", "gemma_300m"):
            raise ValueError(f"Unknown variant: {variant}")
        return GemmaConfig(**arch[variant])

    def paligemma(config):
        config.text_config.vocab_size = vocab_size
        config._vocab_size = vocab_size
        config.image_token_index = vocab_size - 1
        config.vision_config.update(arch["vision"])
        config.vision_config.projection_dim = config.text_config.hidden_size
        return PaliGemmaForConditionalGeneration(config)

    def expert(config):
        config.vocab_size = vocab_size
        return GemmaForCausalLM(config)

    saved = [(m, {k: getattr(m, k) for k in ("get_gemma_config", "PaliGemmaForConditionalGeneration",
                                             "GemmaForCausalLM")}) for m in (m0, m5)]
    for m in (m0, m5):
        m.get_gemma_config, m.PaliGemmaForConditionalGeneration, m.GemmaForCausalLM = get_config, paligemma, expert
    try:
        yield
    finally:
        for m, attrs in saved:
            for k, v in attrs.items():
                setattr(m, k, v)


def write_tiny_tokenizer(directory: str | os.PathLike, corpus=TASKS) -> Path:
    """Writes a byte-level BPE tokenizer (vocabulary ~300) into ``directory``; idempotent.

    It stands in for PaliGemma's tokenizer: every string tokenises (bytes), including
    π0.5's prompts with the discretised state.

    Example:
        >>> import tempfile
        >>> from transformers import AutoTokenizer
        >>> len(AutoTokenizer.from_pretrained(str(write_tiny_tokenizer(tempfile.mkdtemp())))) > 256
        True
    """
    with optional_stack("smolvla", "write_tiny_tokenizer"):
        from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
        from transformers import PreTrainedTokenizerFast

    directory = Path(directory)
    if (directory / "tokenizer.json").exists():
        return directory
    directory.mkdir(parents=True, exist_ok=True)
    bpe = Tokenizer(models.BPE(unk_token=None))
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    prompts = [f"Task: {t}, State: 1 22 128 255;\nAction: " for t in corpus] + [t + "\n" for t in corpus]
    bpe.train_from_iterator(prompts, trainers.BpeTrainer(vocab_size=320, special_tokens=list(_SPECIAL),
                                                         initial_alphabet=pre_tokenizers.ByteLevel.alphabet()))
    PreTrainedTokenizerFast(tokenizer_object=bpe, pad_token="<pad>", bos_token="<bos>",
                            eos_token="<eos>").save_pretrained(directory)
    return directory


def _stats(state_dim: int, action_dim: int, seed: int) -> dict:
    """Seeded statistics for every normalisation mode π0 (MEAN_STD) and π0.5 (QUANTILES) use."""
    g = torch.Generator().manual_seed(seed + 1000)  # not tiny_observation's stream
    out = {}
    for key, dim in (("observation.state", state_dim), ("action", action_dim)):
        mean, std = torch.randn(dim, generator=g), torch.rand(dim, generator=g) + 0.5
        out[key] = {"mean": mean, "std": std, "q01": mean - 2 * std, "q99": mean + 2 * std,
                    "min": mean - 3 * std, "max": mean + 3 * std}
    return out


def tiny_pi0(directory: str | os.PathLike, *, family: str = "pi0", state_dim: int = 6, action_dim: int = 4,
             image_keys=("observation.images.image",), image_size: int = 32, resolution: int | None = None,
             chunk_size: int = 8,
             num_steps: int = 10, max_dim: int = 8, tokenizer_max_length: int = 48, seed: int = 0,
             dataset_stats: dict | None = None, arch: dict | None = None, device: str = "cpu", **config_overrides):
    """A random-weight LeRobot ``PI0Policy`` (``family="pi0"``) or ``PI05Policy`` (``"pi05"``) and its processors.

    Returns ``(policy, preprocessor, postprocessor)``. State and action are padded to
    ``max_dim`` (π0's ``max_state_dim`` / ``max_action_dim``, 32 at full size). Cameras are
    ``image_size`` pixels; the model resizes them to ``resolution`` (default the same), as
    LeRobot's π models do. Weights are
    seeded by ``seed``, and the adaRMS layers of π0.5 get random (not zero) weights so the
    time conditioning is exercised. ``dataset_stats`` defaults to seeded statistics for
    every mode. The tokenizer is written into ``directory / "tokenizer"``.

    Example:
        >>> import tempfile
        >>> policy, pre, post = tiny_pi0(tempfile.mkdtemp(), family="pi05", action_dim=3)
        >>> type(policy).__name__, policy.config.max_action_dim
        ('PI05Policy', 8)
    """
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
    with optional_stack("smolvla", "tiny_pi0"):
        from lerobot.configs.types import FeatureType, PolicyFeature
        from transformers import AutoTokenizer

        if family == "pi0":
            from lerobot.policies.pi0.configuration_pi0 import PI0Config as Config
            from lerobot.policies.pi0.modeling_pi0 import PI0Policy as Policy
            from lerobot.policies.pi0.processor_pi0 import make_pi0_pre_post_processors as make_processors
        else:
            from lerobot.policies.pi05.configuration_pi05 import PI05Config as Config
            from lerobot.policies.pi05.modeling_pi05 import PI05Policy as Policy
            from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors as make_processors
    directory = Path(directory)
    tokenizer_dir = write_tiny_tokenizer(directory / "tokenizer")
    vocab_size = len(AutoTokenizer.from_pretrained(str(tokenizer_dir)))
    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (state_dim,))}
    inputs.update({k: PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)) for k in image_keys})
    config = Config(device=device, chunk_size=chunk_size, n_action_steps=chunk_size, num_inference_steps=num_steps,
                    max_state_dim=max_dim, max_action_dim=max_dim,
                    image_resolution=(resolution or image_size,) * 2,
                    tokenizer_max_length=tokenizer_max_length, input_features=inputs,
                    output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))}, **config_overrides)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        with tiny_architecture(arch, vocab_size=vocab_size), contextlib.redirect_stdout(io.StringIO()):
            policy = Policy(config)
        with torch.no_grad():
            for name, p in policy.named_parameters():
                if ".dense." in name:  # adaRMS modulation: zero at init upstream; random here
                    p.normal_(0.0, 0.2)
    policy.eval()
    if dataset_stats is None:
        dataset_stats = _stats(state_dim, action_dim, seed)
    pre, post = _processors(make_processors, config, dataset_stats, str(tokenizer_dir))
    policy.tiny_architecture = dict(arch or TINY_ARCH, vocab_size=vocab_size)
    return policy, pre, post


def _processors(make_processors, config, stats, tokenizer_dir):
    """LeRobot's pipelines with the tokenizer step pointing at the tiny tokenizer (built without the hub)."""
    from lerobot.processor import TokenizerProcessorStep

    real_init = TokenizerProcessorStep.__post_init__

    def post_init(self):  # the factory names PaliGemma's hub tokenizer: load the tiny one instead
        self.tokenizer_name = tokenizer_dir
        real_init(self)

    TokenizerProcessorStep.__post_init__ = post_init
    try:
        return make_processors(config, stats)
    finally:
        TokenizerProcessorStep.__post_init__ = real_init


def save_pi0(directory: str | os.PathLike, policy, preprocessor, postprocessor) -> Path:
    """Saves a (tiny) π0 / π0.5 policy, its processors and its architecture file (:func:`load_tiny_pi0`).

    Example:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> (save_pi0(d + "/ckpt", *tiny_pi0(d)) / "tiny_architecture.json").exists()
        True
    """
    directory = Path(directory)
    policy.save_pretrained(directory)
    preprocessor.save_pretrained(directory)
    postprocessor.save_pretrained(directory)
    arch = getattr(policy, "tiny_architecture", None)
    if arch is not None:
        (directory / _ARCH_FILE).write_text(json.dumps(arch, indent=2))
    return directory


def load_tiny_pi0(directory: str | os.PathLike, **kwargs):
    """The ``PI0FlowPolicy`` / ``PI05FlowPolicy`` of a checkpoint saved by :func:`save_pi0` (its family read off it).

    ``from_pretrained`` itself builds a checkpoint that holds ``tiny_architecture.json`` at its size.

    Example:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> load_tiny_pi0(save_pi0(d + "/ckpt", *tiny_pi0(d, family="pi05"))).family
        'pi05'
    """
    from rfd_torchrl.models.pi0 import PI0FlowPolicy, PI05FlowPolicy

    directory = Path(directory)
    family = json.loads((directory / "config.json").read_text())["type"]
    return {"pi0": PI0FlowPolicy, "pi05": PI05FlowPolicy}[family].from_pretrained(str(directory), **kwargs)
