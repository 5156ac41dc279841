"""Each backbone's facts live in `gaze_train.backbones.registry`; the Makefile and the README repeat
some of them for their readers, and these tests keep the copies equal to the registry."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from gaze_train.backbones.registry import BACKBONES, Backbone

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
    """The README's backbone table: `--policy.type` -> its cells."""
    rows = {}
    for line in (ROOT / "README.md").read_text().splitlines():
        if line.startswith("| `gaze_"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            for plugin in re.findall(r"`(gaze_\w+)`", cells[0]):
                rows[plugin] = cells
    return rows


def test_the_readme_backbone_table_is_the_registrys():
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
    from gaze_train.backbones.registry import backbones_help

    text = backbones_help()
    for name, entry in BACKBONES.items():
        assert f"{name}: {entry.grid}x{entry.grid} tokens per camera, geometry {entry.geometry}" in text
