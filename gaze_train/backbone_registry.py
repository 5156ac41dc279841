"""The backbones `gaze-train fit --policy NAME` and the lerobot plugin train, and every fact about each
that is known before import: its tokens (grid, geometry, canvas: `gaze_common.backbones`, shared with
`gaze-prep annotate --for-policy`), the KL's defaults, what its refusals tell the user.

Light on purpose (no torch, no lerobot): the command line builds `--policy`'s choices and help from
`BACKBONES`, the adapters and the plugin read their grid, geometry and fixes from here, and a backbone's
module is imported only when it is used (`backbones.loader.backbone_module`). It imports no backbone, so
the adapters can read it without a cycle, and it sits outside `backbones/`, below `config` (which reads
its facts) while the adapters sit above it (they read `PolicyConfig`): no folder loop
(`tests/test_layering.py`). A test ties the Makefile's `POLICY=` table and the user guide's
(docs/guide.md) backbone table to these entries.
"""

from __future__ import annotations

from dataclasses import dataclass

from gaze_common.backbones import TOKEN_LAYOUTS, Backbone, TokenLayout
from gaze_common.patches import Geometry
from gaze_train.choices import GazeLayer, choose

# What `gaze-train fit` says when the KL reaches no trainable parameter of a lerobot backbone.
FIT_FIX = "drop --train-expert-only (gaze-train's default trains the VLM), or use --gaze-layer expert"
_PI_PLUGIN_FIX = (
    "{kind}'s VLM is frozen (--policy.train_expert_only=true, or PEFT's default targets, which cover only "
    "the action expert); pass --policy.train_expert_only=false, or with PEFT add the VLM's "
    "language_model.layers.*.self_attn.(q|k)_proj to the targets, or use gaze_layer=expert"
)
_PI_PLUGIN_FIX_EXPERT = (
    "the expert's q_proj and the image keys are frozen; pass --policy.train_expert_only=false, or "
    "with PEFT target the expert's q_proj"
)


@dataclass(frozen=True)
class BackboneEntry:
    """One backbone. `module` (a `base.BackboneModule`) is imported only when used (`loader.py`)."""

    module: str
    layout: TokenLayout  # its tokens per camera (gaze_common.backbones, which gaze-prep reads too)
    kl_defaults: str  # what `gaze-train fit` changes from the backbone's own defaults so the KL reaches
    # What the refusal "the KL reaches no trainable parameter" tells the user to change: in `gaze-train
    # fit` (None: every parameter trains, nothing to check) and in lerobot-train (`--policy.type`).
    fit_fix: str | None = None
    plugin: str | None = None  # the plugin's `--policy.type`
    plugin_fix: str = ""
    plugin_fix_expert: str = ""  # the same with gaze_layer=expert (empty: plugin_fix)
    # How training canvases are resized: lerobot's resize_with_pad(_torch) is plain bilinear, so a lerobot
    # backbone trains on the pixels its stock preprocessing gives at deployment; the lean VLA antialiases.
    antialias: bool = False
    # The attention S the KL pulls unless `gaze_layer` says otherwise (lerobot backbones; docs/results.md,
    # "Does the KL move a lerobot VLA's attention?", has the measurements behind each choice).
    gaze_layer: GazeLayer = GazeLayer.last

    @property
    def grid(self) -> int:
        return self.layout.grid

    @property
    def geometry(self) -> Geometry:
        return self.layout.geometry

    @property
    def canvas(self) -> int | None:
        return self.layout.canvas

    @property
    def tokens_per_camera(self) -> int:
        return self.layout.tokens_per_camera

    def kl_fix(self, layer: GazeLayer | str) -> str:
        """The plugin's fix for a KL that reaches nothing at `gaze_layer=layer`."""
        expert = choose(GazeLayer, layer, "gaze_layer") is GazeLayer.expert
        return (self.plugin_fix_expert if expert else "") or self.plugin_fix


def _pi(kind: Backbone, title: str) -> BackboneEntry:
    """Pi0 and Pi0.5: the same adapter family, KL defaults and fixes, each under its own name."""
    return BackboneEntry(
        f"gaze_train.backbones.{kind}",
        TOKEN_LAYOUTS[kind],
        f"train_expert_only=false (lerobot's default for {title}; PEFT's default targets miss the VLM)",
        fit_fix=FIT_FIX,
        plugin=f"gaze_{kind}",
        plugin_fix=_PI_PLUGIN_FIX.format(kind=kind),
        plugin_fix_expert=_PI_PLUGIN_FIX_EXPERT,
    )


BACKBONES: dict[Backbone, BackboneEntry] = {
    Backbone.lean: BackboneEntry(
        "gaze_train.backbones.lean",
        TOKEN_LAYOUTS[Backbone.lean],
        "every parameter trains",
        antialias=True,
    ),
    Backbone.smolvla: BackboneEntry(
        "gaze_train.backbones.smolvla",
        TOKEN_LAYOUTS[Backbone.smolvla],
        "train_expert_only=false (lerobot's default freezes the whole VLM)",
        fit_fix=FIT_FIX,
        plugin="gaze_smolvla",
        plugin_fix="pass --policy.train_expert_only=false (lerobot's default freezes the VLM), or "
        "--policy.gaze_layer=expert",
        # lerobot freezes the last VLM layer whole even with train_expert_only=false (its output reaches
        # nothing), so S there comes from fixed projections; the layer below trains and is on the action path.
        gaze_layer=GazeLayer.penultimate,
    ),
    Backbone.pi0: _pi(Backbone.pi0, "Pi0"),
    Backbone.pi05: _pi(Backbone.pi05, "Pi0.5"),
}
assert set(BACKBONES) == set(Backbone), "every Backbone needs its BACKBONES entry"


def entry(name: Backbone | str) -> BackboneEntry:
    return BACKBONES[choose(Backbone, name, "--policy")]


def kl_fix(name: Backbone | str, layer: GazeLayer | str) -> str:
    """What the plugin's refusal names when the KL reaches no trainable parameter of backbone `name`."""
    return entry(name).kl_fix(layer)


def gaze_layer_help() -> str:
    """What `--gaze-layer` defaults to, per lerobot backbone."""
    each = ", ".join(f"{name} {e.gaze_layer}" for name, e in BACKBONES.items() if e.plugin)
    return f"smolvla / pi0 / pi05: the attention the KL pulls (default: the backbone's: {each})."


def backbones_help() -> str:
    """`gaze-train fit --policy`'s help: every backbone with its facts."""
    each = "; ".join(
        f"{name}: {e.grid}x{e.grid} tokens per camera, geometry {e.geometry}, {e.kl_defaults}"
        for name, e in BACKBONES.items()
    )
    return (
        "This project's VLA (lean) or a lerobot VLA, unmodified, through its gaze adapter "
        f"(smolvla, pi0, pi05). {each}."
    )
