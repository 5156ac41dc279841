"""Each policy's tokens, as both stages read them, and the annotate options a refusal names."""

from gaze_common.backbones import TOKEN_LAYOUTS, Backbone, annotate_flags
from gaze_common.patches import Geometry


def test_the_lerobot_vlas_tokens():
    assert (TOKEN_LAYOUTS[Backbone.smolvla].grid, TOKEN_LAYOUTS[Backbone.smolvla].geometry) == (
        8,
        Geometry.pad_bottomright,
    )
    assert TOKEN_LAYOUTS[Backbone.pi0] == TOKEN_LAYOUTS[Backbone.pi05]
    assert TOKEN_LAYOUTS[Backbone.pi0].tokens_per_camera == 256


def test_a_refusal_names_for_policy_when_the_policy_is_known():
    assert annotate_flags(8, "pad-bottomright", "smolvla") == "--for-policy smolvla"
    assert annotate_flags(16, "pad-center", "pi05") == "--for-policy pi05"
    # The lean VLA's grid is a setting; its geometry is not.
    assert annotate_flags(16, "stretch", "lean") == "--for-policy lean"
    assert annotate_flags(8, "stretch", "lean") == "--for-policy lean --patch-grid 8"
    # Not the policy's stock tokens, or no policy named: spelled out.
    assert annotate_flags(8, "pad-center", "pi0") == "--patch-grid 8 --geometry pad-center"
    assert annotate_flags(8, "stretch", "lean-ish") == "--patch-grid 8 --geometry stretch"
    assert annotate_flags(8, "stretch") == "--patch-grid 8 --geometry stretch"
