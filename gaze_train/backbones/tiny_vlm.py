"""A tiny, randomly initialised SmolVLM written as a local model directory (config + processor).

SmolVLA builds its VLM from `vlm_model_name`, a hub id or a local directory. Nothing may download here, and
no package ships a SmolVLM, so tests, benchmarks and a first try of the plugin use this: the SmolVLM2
architecture at the sizes that keep SmolVLA's token geometry (512 px images, 16 px patches, pixel shuffle
4 -> 8 x 8 tokens per camera) and shrink everything else, with a word-level tokenizer over a given
vocabulary. Random weights: it exercises the code path a real checkpoint takes, nothing more.
"""

from __future__ import annotations

import re
from pathlib import Path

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
) -> Path:
    """Write the directory; `texts` (e.g. the dataset's tasks) give the vocabulary. Returns `out`."""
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
            "intermediate_size": 2 * vision_hidden,
            "num_hidden_layers": vision_layers,
            "num_attention_heads": 2,
            "image_size": image_size,
            "patch_size": patch_size,
        },
        text_config={
            "model_type": "llama",
            "hidden_size": text_hidden,
            "intermediate_size": 2 * text_hidden,
            "num_hidden_layers": text_layers,
            "num_attention_heads": heads,
            "num_key_value_heads": kv_heads,
            "head_dim": head_dim,
            "vocab_size": len(vocab),
            "max_position_embeddings": 1024,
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
