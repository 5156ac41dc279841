"""A tiny, randomly initialised SmolVLM written as a local model directory (config + processor).

SmolVLA builds its VLM from `vlm_model_name`, a hub id or a local directory. Nothing may download here, and
no package ships a SmolVLM, so tests, benchmarks and a first try of the plugin use this: the SmolVLM2
architecture at the sizes that keep SmolVLA's token geometry (512 px images, 16 px patches, pixel shuffle
4 -> 8 x 8 tokens per camera) and shrink everything else, with a word-level tokenizer over a given
vocabulary. Random weights: it exercises the code path a real checkpoint takes, nothing more.
`write_full_size_smolvlm` writes the same directory at SmolVLM2-500M's published sizes.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

# The special tokens SmolVLM's processor and SmolVLA read (`fake_image_token_id`, `global_image_token_id`).
SPECIAL = {
    "pad_token": "<pad>",
    "unk_token": "<unk>",
    "bos_token": "<|im_start|>",
    "eos_token": "<end_of_utterance>",
}
EXTRA = {
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}


def words_of(texts: list[str]) -> list[str]:
    return sorted({w for t in texts for w in re.findall(r"\w+|[^\w\s]", t.lower())})


def write_tiny_smolvlm(
    out: Path,
    texts: list[str],
    *,
    text_hidden: int = 64,
    text_layers: int = 2,
    heads: int = 4,
    kv_heads: int = 2,
    vision_hidden: int = 32,
    vision_layers: int = 1,
    image_size: int = 512,
    patch_size: int = 16,
    scale_factor: int = 4,
    text_intermediate: int | None = None,
    vision_intermediate: int | None = None,
    vision_heads: int = 2,
    vocab_size: int | None = None,
    rope_theta: float = 10000.0,
    max_positions: int = 1024,
) -> Path:
    """Write the directory; `texts` (e.g. the dataset's tasks) give the vocabulary. Returns `out`.

    Intermediate sizes default to twice the widths; `vocab_size` to the word vocabulary's size (a larger
    one only adds embedding rows no token uses)."""
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers
    from transformers import (
        PreTrainedTokenizerFast,
        SmolVLMConfig,
        SmolVLMImageProcessor,
        SmolVLMProcessor,
    )
    from transformers.models.smolvlm.video_processing_smolvlm import SmolVLMVideoProcessor

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    specials = list(dict.fromkeys([*SPECIAL.values(), *EXTRA.values()]))
    vocab = {tok: i for i, tok in enumerate([*specials, *words_of(texts)])}
    core = Tokenizer(models.WordLevel(vocab=vocab, unk_token=SPECIAL["unk_token"]))
    core.normalizer = normalizers.Lowercase()
    core.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=core, **SPECIAL, extra_special_tokens=EXTRA, model_max_length=512
    )
    image_processor = SmolVLMImageProcessor(
        do_resize=False, do_image_splitting=False, max_image_size={"longest_edge": image_size}
    )
    tokens = (image_size // patch_size) ** 2 // scale_factor**2
    processor = SmolVLMProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        video_processor=SmolVLMVideoProcessor(),
        image_seq_len=tokens,
    )
    head_dim = text_hidden // heads
    # transformers 5 generates the config's keyword-only __init__ with a decorator mypy cannot see through
    # (it sees only PreTrainedConfig's), so the fields below look unexpected to it; they are SmolVLMConfig's.
    config = SmolVLMConfig(  # type: ignore[call-arg]
        vision_config={
            "hidden_size": vision_hidden,
            "intermediate_size": vision_intermediate or 2 * vision_hidden,
            "num_hidden_layers": vision_layers,
            "num_attention_heads": vision_heads,
            "image_size": image_size,
            "patch_size": patch_size,
        },
        text_config={
            "model_type": "llama",
            "hidden_size": text_hidden,
            "intermediate_size": text_intermediate or 2 * text_hidden,
            "num_hidden_layers": text_layers,
            "num_attention_heads": heads,
            "num_key_value_heads": kv_heads,
            "head_dim": head_dim,
            "vocab_size": max(vocab_size or 0, len(vocab)),
            "max_position_embeddings": max_positions,
            "rope_theta": rope_theta,
            "pad_token_id": vocab[SPECIAL["pad_token"]],
            "tie_word_embeddings": False,
        },
        scale_factor=scale_factor,
        image_token_id=vocab[EXTRA["image_token"]],
        pad_token_id=vocab[SPECIAL["pad_token"]],
        tie_word_embeddings=False,
    )
    config.save_pretrained(out)
    processor.save_pretrained(out)
    return out


# SmolVLM2-500M-Video-Instruct (SmolVLA's default `vlm_model_name`) as published. Where each value was read
# (with the `search` tool; nothing was downloaded):
# - HF commit edf555f of HuggingFaceTB/SmolVLM2-500M-Video-Instruct's config.json ("Add missing config value
#   (num_hidden_layers)"): text_config model_type llama, num_attention_heads 15, num_key_value_heads 5,
#   num_hidden_layers 32;
# - its processor_config.json: image_seq_len 64, i.e. (512 / 16)^2 / 4^2 tokens per image (scale factor 4);
# - vidore/ColSmolVLM-Instruct-500M-base's config.json (built on the same SmolVLM-500M): text hidden_size
#   960, intermediate_size 2560, head_dim 64, max_position_embeddings 8192, scale_factor 4;
# - HuggingFaceTB/SmolLM2-360M's config.json (the text model): 960 / 2560 / 15 heads / 5 KV heads,
#   rope_theta 100000, rms_norm_eps 1e-5 (transformers' default);
# - the vision tower SigLIP base-patch16-512 (the SmolVLM paper: SigLIP-B/16 for the 500M), and vocab_size
#   49280: the mintlify "meganeura" SmolVLM2 page, which lists the 500M's vision config (hidden 768, 12
#   heads, 12 layers, MLP 3072, 512 px, patch 16) and vocab; its scale factor (2) contradicts
#   image_seq_len 64 and is not used.
SMOLVLM2_500M: dict[str, Any] = dict(
    text_hidden=960,
    text_layers=32,
    heads=15,
    kv_heads=5,
    text_intermediate=2560,
    vocab_size=49280,
    rope_theta=100000.0,
    max_positions=8192,
    vision_hidden=768,
    vision_layers=12,
    vision_heads=12,
    vision_intermediate=3072,
    image_size=512,
    patch_size=16,
    scale_factor=4,
)


def write_full_size_smolvlm(out: Path, texts: list[str]) -> Path:
    """SmolVLM2-500M's architecture with random weights (for SmolVLA's `load_vlm_weights=false`).

    The tokenizer stays this module's word-level one over `texts`: its ids (image, fake-image and
    global-image tokens included) all lie below the published 49280-row embedding, and the config's
    `image_token_id` is its `<image>` id (49190 in the real tokenizer). So everything that shapes a step
    (widths, heads, layers, the 64 tokens per camera, the embedding tables) is the real model's; only the
    text is tokenised differently.
    """
    return write_tiny_smolvlm(out, texts, **SMOLVLM2_500M)
