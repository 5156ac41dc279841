"""A tiny lerobot Pi0 / Pi0.5, built offline, for tests and the bench.

lerobot 0.6.1 builds the PaliGemma + expert configs in code at full size (`gemma_2b` / `gemma_300m`, a
27-layer SigLIP, `projection_dim=2048`): 4 B parameters. `tiny_pi()` shrinks exactly three things, and only
while the policy is constructed:

- `modeling_pi0(5).get_gemma_config`: both Gemmas get width 64 and 3 layers (num_heads stays 8 and
  num_kv_heads 1, which lerobot's layer loop hard-codes as `reshape(..., 1 * 8 * head_dim)`);
- the SigLIP vision config (1 layer, width 32): patch 14 on 224 pixels, so still 16 x 16 = 256 tokens;
- the projector's `projection_dim`, hard-coded to 2048, set to the language width.

Everything downstream (prefix layout, masks, `compute_layer_complete`, transformers' Gemma attention) is the
code a full checkpoint runs. The vocabulary stays 257152 (hard-coded), hence ~50 M parameters, most of them
in the two embedding tables. The processors hard-code the `google/paligemma-3b-pt-224` tokenizer, so
`tiny_processors` builds lerobot's pipeline with its own `TokenizerProcessorStep(tokenizer=...)` holding a
word-level `tokenizers` vocabulary. Random weights: for tests, not results.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import torch
from tokenizers import Tokenizer, models, pre_tokenizers, processors
from transformers import PreTrainedTokenizerFast

TINY_WIDTH = 64
TINY_DEPTH = 3
TINY_HEAD_DIM = 16
TINY_CHUNK = 4
WORDS = [
    "Task",
    "State",
    "Action",
    "move",
    "the",
    "square",
    "pick",
    "up",
    "red",
    "green",
    "blue",
    "cube",
    "lift",
    "place",
    "put",
    "on",
    "in",
    "left",
    "right",
    "front",
    "wrist",
    "bowl",
    "plate",
    "and",
    "of",
    "to",
    "a",
]


def tiny_tokenizer() -> PreTrainedTokenizerFast:
    """Word-level tokenizer: words above, digits 0-255 (Pi0.5's state bins), punctuation; BOS first."""
    specials = ["<pad>", "<eos>", "<bos>", "<unk>"]
    punct = [":", ",", ";", "(", ")", ".", "\n"]
    vocab = {tok: i for i, tok in enumerate(specials + punct + WORDS + [str(d) for d in range(256)])}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.normalizer = None
    # Split on spaces but keep the newline Pi0/Pi0.5 prompts carry as its own token.
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Split("\n", behavior="isolated"),
            pre_tokenizers.Split(" ", behavior="removed"),
            pre_tokenizers.Punctuation(behavior="isolated"),
        ]
    )
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", 2)])
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="<pad>", eos_token="<eos>", bos_token="<bos>", unk_token="<unk>"
    )


@contextlib.contextmanager
def tiny_pi_patches() -> Iterator[None]:
    """Shrink lerobot's hard-coded Pi0 / Pi0.5 sizes while a policy is being constructed."""
    from lerobot.policies.pi0 import modeling_pi0
    from lerobot.policies.pi05 import modeling_pi05

    def tiny_gemma(variant: str):
        return modeling_pi0.GemmaConfig(
            width=TINY_WIDTH,
            depth=TINY_DEPTH,
            mlp_dim=2 * TINY_WIDTH,
            num_heads=8,
            num_kv_heads=1,
            head_dim=TINY_HEAD_DIM,
        )

    base = modeling_pi0.PaliGemmaForConditionalGenerationWithPiGemma

    class TinyPaliGemma(base):
        def __init__(self, config):
            vision = config.vision_config
            vision.hidden_size, vision.intermediate_size = 32, 64
            vision.num_hidden_layers, vision.num_attention_heads = 1, 2
            vision.projection_dim = config.text_config.hidden_size
            super().__init__(config)

    saved = [
        (m, m.get_gemma_config, m.PaliGemmaForConditionalGenerationWithPiGemma)
        for m in (
            modeling_pi0,
            modeling_pi05,
        )
    ]
    try:
        for module, _, _ in saved:
            module.get_gemma_config = tiny_gemma
            module.PaliGemmaForConditionalGenerationWithPiGemma = TinyPaliGemma
        yield
    finally:
        for module, gemma, paligemma in saved:
            module.get_gemma_config = gemma
            module.PaliGemmaForConditionalGenerationWithPiGemma = paligemma


def tiny_features(cameras: dict[str, tuple[int, int]], state_dim: int = 2, action_dim: int = 2):
    from lerobot.configs import FeatureType, PolicyFeature

    inputs = {key: PolicyFeature(FeatureType.VISUAL, (3, h, w)) for key, (h, w) in cameras.items()}
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (state_dim,))
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (action_dim,))}
    return inputs, outputs


def tiny_pi_config(kind: str, cameras: dict[str, tuple[int, int]], **changes: Any):
    """A PI0Config / PI05Config with the tiny dataset's features and a short chunk (CPU, float32)."""
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    inputs, outputs = tiny_features(cameras)
    cls = {"pi0": PI0Config, "pi05": PI05Config}[kind]
    base = dict(
        input_features=inputs,
        output_features=outputs,
        chunk_size=TINY_CHUNK,
        n_action_steps=TINY_CHUNK,
        device="cpu",
        tokenizer_max_length=24 if kind == "pi0" else 40,
    )
    return cls(**{**base, **changes})


def tiny_pi(kind: str, cameras: dict[str, tuple[int, int]], seed: int = 0, **changes: Any):
    """A randomly initialised tiny PI0Policy / PI05Policy (lerobot's own classes)."""
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    config = tiny_pi_config(kind, cameras, **changes)
    torch.manual_seed(seed)
    with tiny_pi_patches():
        policy = {"pi0": PI0Policy, "pi05": PI05Policy}[kind](config)
    return policy


def tiny_stats(state_dim: int = 2, action_dim: int = 2) -> dict[str, dict[str, torch.Tensor]]:
    """Normalisation stats that leave values as they are (mean 0, std 1; quantiles -1/1 for Pi0.5)."""
    stats = {}
    for key, dim in (("observation.state", state_dim), ("action", action_dim)):
        stats[key] = {
            "mean": torch.zeros(dim),
            "std": torch.ones(dim),
            "min": -torch.ones(dim),
            "max": torch.ones(dim),
            "q01": -torch.ones(dim),
            "q99": torch.ones(dim),
        }
    return stats


def tiny_processors(config, tokenizer=None, stats=None):
    """lerobot's own Pi0 / Pi0.5 pre/post pipelines with the local tokenizer in place of PaliGemma's."""
    from gaze_train.backbones.pi0 import make_pi_processors

    return make_pi_processors(config, stats or tiny_stats(), tokenizer or tiny_tokenizer())


def raw_batch(
    cameras: dict[str, tuple[int, int]],
    tasks: list[str],
    seed: int = 0,
    images: dict[str, torch.Tensor] | None = None,
) -> dict[str, Any]:
    """A dataset-like batch (images in [0, 1] CHW, state, an action chunk, task strings, `index`)."""
    g = torch.Generator().manual_seed(seed)
    b = len(tasks)
    batch: dict[str, Any] = {
        key: torch.rand(b, 3, h, w, generator=g) if images is None else images[key]
        for key, (h, w) in cameras.items()
    }
    batch["observation.state"] = torch.rand(b, 2, generator=g) * 2 - 1
    batch["action"] = torch.rand(b, TINY_CHUNK, 2, generator=g) * 2 - 1
    batch["action_is_pad"] = torch.zeros(b, TINY_CHUNK, dtype=torch.bool)
    batch["task"] = list(tasks)
    batch["index"] = torch.arange(b)
    return batch
