"""The closed sets of choices of `gaze-train`'s configs and flags, as `StrEnum`s.

They are plain strings too (a `StrEnum` member equals and serialises as its value), so JSON configs and
checkpoints keep their strings, and typer lists each set in `--help`. This module imports nothing heavy:
the command line builds its options from it before any model code is loaded. The backbones' set lives
with their registry (`gaze_train.backbone_registry.Backbone`); the token geometry with the patch maths
(`gaze_common.patches.Geometry`).
"""

from __future__ import annotations

from enum import StrEnum

from gaze_common import settings_cli
from gaze_train.errors import ConfigError


class VisionTrunk(StrEnum):
    patch = "patch"  # a learned patch embedding
    resnet18 = "resnet18"  # torchvision's ResNet-18, weights from a local file
    efficientnet_lite0 = "efficientnet_lite0"  # ImageNet-pretrained, weights from an installed package


class LanguageEncoder(StrEnum):
    learned = "learned"  # a word vocabulary of the dataset's tasks
    minilm = "minilm"  # frozen all-MiniLM-L6-v2


class AttentionLayers(StrEnum):
    last = "last"  # S from the final layer's keys
    mean = "mean"  # S averaged over every layer's keys (the paper's all-layer variant)


class AttentionForm(StrEnum):
    readout = "readout"  # a language query over the blocks' keys; the head reads each view through S
    self_ = "self"  # the blocks' own self-attention rows from the language tokens to each view


class KLHeads(StrEnum):
    mean = "mean"  # KL(G || mean_h S_h)
    each = "each"  # mean_h KL(G || S_h): every head that reads a view is pulled toward gaze


class ActionHead(StrEnum):
    l1 = "l1"  # regression of the action chunk
    flow = "flow"  # flow matching (Pi-0 style)


class MixedPrecision(StrEnum):
    auto = "auto"  # bf16 on CUDA, fp32 on CPU
    no = "no"
    bf16 = "bf16"
    fp16 = "fp16"


class GazeLayer(StrEnum):
    """Which attention of a lerobot backbone the KL regularises (gaze_train.backbones.base)."""

    last = "last"  # the VLM's last layer: trains the keys the expert reads, and the layers below
    penultimate = "penultimate"  # the layer before: its output is on the action path
    expert = "expert"  # the action expert's queries over the image keys (the last expert layer)


class GazeRows(StrEnum):
    """Which language rows of a lerobot backbone are the queries S is averaged over."""

    task_text = "task-text"  # the instruction's own tokens (Pi0.5: without its state digits)
    all_lang = "all-lang"  # every real (non-padding) language token


class EvalPolicy(StrEnum):
    checkpoint = "checkpoint"  # a trained run or checkpoint
    scripted = "scripted"  # the experts of gaze_train.sim.experts (checks the harness)
    replay = "replay"  # a recorded dataset's actions from its seeds (checks the harness)


class RenderQuality(StrEnum):
    """How simulator cameras are rendered; recorded in a dataset's meta/sim.json, which `eval` follows."""

    full = "full"  # the scene's own settings (LIBERO: 4x multisampling, a reflective floor)
    fast = "fast"  # no multisampling, no reflections: ~2.5x faster LIBERO steps on llvmpipe, other images


class Perturbation(StrEnum):
    lighting = "lighting"  # the scene's lights dimmed and tinted
    noise = "noise"  # Gaussian sensor noise


def choose[E: StrEnum](kind: type[E], value: str, name: str) -> E:
    """`value` (a JSON string, or already a member) as a member of `kind`; anything else (another
    string, or a number from a hand-written JSON file) is a one-line error naming `name` and the choices."""
    return settings_cli.choose(kind, value, name, ConfigError)
