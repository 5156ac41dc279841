"""What each policy's vision tokens look like, the facts both stages need: `gaze-prep annotate
--for-policy NAME` projects gaze onto this grid and geometry, and `gaze-train fit`, the adapters and the
lerobot plugin refuse a sidecar that does not match it (`gaze_train.backbone_registry` adds what only
the trainer needs: the adapter module, the KL's defaults, the fixes its refusals print).

Light on purpose (numpy-free apart from `patches`): no torch, no lerobot.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from gaze_common.patches import Geometry


class Backbone(StrEnum):
    lean = "lean"  # this project's VLA
    smolvla = "smolvla"  # lerobot's SmolVLA through its gaze adapter
    pi0 = "pi0"  # lerobot's Pi0
    pi05 = "pi05"  # lerobot's Pi0.5


@dataclass(frozen=True)
class TokenLayout:
    """One policy's tokens per camera image."""

    grid: int  # tokens per side of each camera at the backbone's default resolution
    geometry: Geometry  # how its preprocessing places a frame on the square it tokenises
    # The side in px of the square canvas it tokenises; None: the lean VLA's own `grid * patch_px`, so
    # its grid is a setting (`--grid`), where a lerobot backbone's is fixed by its preprocessing.
    canvas: int | None

    @property
    def tokens_per_camera(self) -> int:
        return self.grid * self.grid


TOKEN_LAYOUTS: dict[Backbone, TokenLayout] = {
    Backbone.lean: TokenLayout(16, Geometry.stretch, None),
    # 512 px / 16 px SigLIP patches / the connector's pixel shuffle of 4; lerobot's resize_with_pad pads
    # left and top, so the frame sits bottom-right.
    Backbone.smolvla: TokenLayout(8, Geometry.pad_bottomright, 512),
    # 224 px / 14 px SigLIP patches, lerobot's default `image_resolution`; resize_with_pad_torch letterboxes
    # centred.
    Backbone.pi0: TokenLayout(16, Geometry.pad_center, 224),
    Backbone.pi05: TokenLayout(16, Geometry.pad_center, 224),
}
assert set(TOKEN_LAYOUTS) == set(Backbone), "every Backbone needs its token layout"


def annotate_flags(grid: int, geometry: str, policy: str | None = None) -> str:
    """The `gaze-prep annotate` options that write `grid` x `grid` `geometry` patches, for refusals to
    name: `--for-policy NAME` when that is what `policy` (a `Backbone` name) tokenises, with the lean
    VLA's own grid (a setting) added where it differs from its default."""
    spelled = f"--patch-grid {grid} --geometry {geometry}"
    if policy not in set(Backbone):
        return spelled
    layout = TOKEN_LAYOUTS[Backbone(policy)]
    if str(layout.geometry) != str(geometry) or (layout.canvas is not None and layout.grid != grid):
        return spelled  # not the policy's stock tokens (e.g. a lerobot VLA at another resolution)
    return f"--for-policy {policy}" + (f" --patch-grid {grid}" if grid != layout.grid else "")
