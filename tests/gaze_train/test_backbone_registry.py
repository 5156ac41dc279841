"""Each backbone's facts live in `gaze_train.backbone_registry`; the Makefile and the user guide (docs/guide.md) repeat
some of them for their readers, and these tests keep the copies equal to the registry."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from gaze_train.backbone_registry import BACKBONES, Backbone

ROOT = Path(__file__).resolve().parents[2]
LEROBOT = [name for name, e in BACKBONES.items() if e.canvas is not None]


def make_value(policy: Backbone, *variables: str) -> list[str]:
    """What the Makefile's `make libero POLICY=...` table sets these variables to."""
    show = "show-backbone: ; @echo " + " ".join(f"$({v})" for v in variables)
    out = subprocess.run(
        [
            "make",
            "-s",
            "--no-print-directory",
            "-C",
            str(ROOT),
            "--eval",
            show,
            "show-backbone",
            f"POLICY={policy}",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    return out.stdout.split()


@pytest.mark.parametrize("policy", list(Backbone))
def test_the_makefile_policy_table_is_the_registrys(policy):
    grid, geometry = make_value(policy, "LIBERO_GRID", "LIBERO_GEOMETRY")
    entry = BACKBONES[policy]
    assert geometry == entry.geometry
    if entry.canvas is not None:  # a lerobot VLA's grid is fixed; the lean VLA's is the Makefile's choice
        assert int(grid) == entry.grid


def readme_rows() -> dict[str, list[str]]:
    """The user guide's backbone table: `--policy.type` -> its cells."""
    rows = {}
    for line in (ROOT / "docs" / "guide.md").read_text().splitlines():
        if line.startswith("| `gaze_"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            for plugin in re.findall(r"`(gaze_\w+)`", cells[0]):
                rows[plugin] = cells
    return rows


def test_the_guides_backbone_table_is_the_registrys():
    rows = readme_rows()
    assert sorted(rows) == sorted(str(BACKBONES[b].plugin) for b in LEROBOT)
    for name in LEROBOT:
        entry = BACKBONES[name]
        label, tokens, grid, geometry = rows[str(entry.plugin)]
        assert f"{entry.canvas} px" in label
        assert (int(tokens), int(grid), geometry.strip("`")) == (
            entry.tokens_per_camera,
            entry.grid,
            entry.geometry,
        )


def test_the_fit_help_lists_each_backbones_facts():
    from gaze_train.backbone_registry import backbones_help

    text = backbones_help()
    for name, entry in BACKBONES.items():
        assert f"{name}: {entry.grid}x{entry.grid} tokens per camera, geometry {entry.geometry}" in text


# --- the attention S each backbone's KL pulls by default ---------------------------------------------


def test_smolvla_defaults_to_the_penultimate_vlm_layer_and_pi_to_the_last():
    """lerobot freezes SmolVLA's last VLM layer whole (docs/results.md has the runs that decided it)."""
    from gaze_train.choices import GazeLayer

    assert BACKBONES[Backbone.smolvla].gaze_layer is GazeLayer.penultimate
    assert BACKBONES[Backbone.pi0].gaze_layer is GazeLayer.last
    assert BACKBONES[Backbone.pi05].gaze_layer is GazeLayer.last


@pytest.mark.parametrize("backbone", LEROBOT)
def test_fit_takes_the_backbones_default_layer_unless_one_is_given(backbone):
    from gaze_train.choices import GazeLayer
    from gaze_train.config import FitConfig, PolicyConfig

    cfg = FitConfig(policy=PolicyConfig.from_dict({"backbone": str(backbone), "gaze_layer": None}))
    assert cfg.gaze_settings.layer is BACKBONES[backbone].gaze_layer
    cfg.policy.gaze_layer = GazeLayer.expert
    cfg.check()
    assert cfg.gaze_settings.layer is GazeLayer.expert


def test_a_fit_run_writes_the_layer_it_used_into_its_config(tmp_path):
    from gaze_train.config import FitConfig, PolicyConfig
    from gaze_train.trainer import settle_policy
    from tests.support.tiny_vlm import write_tiny_smolvlm

    vlm = write_tiny_smolvlm(tmp_path / "vlm", ["pick up the cube"])
    cfg = FitConfig(policy=PolicyConfig(backbone=Backbone.smolvla, vlm=str(vlm)))
    settle_policy(cfg)
    assert cfg.to_dict()["policy"]["gaze_layer"] == "penultimate"  # a resumed run keeps what it trained


@pytest.mark.parametrize("backbone", LEROBOT)
def test_the_plugins_config_takes_the_same_default(backbone):
    pytest.importorskip("num2words", reason="lerobot[smolvla] (num2words) is not installed: run make install")
    from lerobot.configs.policies import PreTrainedConfig

    import lerobot_policy_gaze  # noqa: F401  (registers the gaze_* types)

    config = PreTrainedConfig.get_choice_class(str(BACKBONES[backbone].plugin))(device="cpu")
    assert config.gaze_layer is BACKBONES[backbone].gaze_layer
