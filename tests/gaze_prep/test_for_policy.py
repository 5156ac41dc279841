"""`gaze-prep annotate --for-policy NAME` projects gaze onto the tokens NAME trains with
(`gaze_common.backbones.TOKEN_LAYOUTS`, the facts the trainers check), and the sidecar it writes fits
that policy: the lerobot plugin accepts the SmolVLA one, `check_fits` every one."""

from __future__ import annotations

import pytest

from gaze_common.backbones import TOKEN_LAYOUTS, Backbone
from gaze_common.lerobot_io import LeRobotReader
from gaze_common.sidecar import GazeSidecar
from tests.support.datasets import TINY_CAMERAS
from tests.support.prep import cli

EXPECTED = {  # what README and docs/guide.md promise
    "smolvla": (8, "pad-bottomright"),
    "pi0": (16, "pad-center"),
    "pi05": (16, "pad-center"),
    "lean": (16, "stretch"),
}


def annotate(dataset, out, *extra, expect: int | None = 0):
    return cli("annotate", dataset, "--source", "center", "--window", "0", "--output", out,
               "--no-progress", *extra, expect=expect)  # fmt: skip


def one_line(result) -> str:
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    return lines[0]


def test_the_promised_layouts_are_the_registrys():
    assert {str(b): (t.grid, str(t.geometry)) for b, t in TOKEN_LAYOUTS.items()} == EXPECTED


@pytest.mark.parametrize("policy", list(Backbone))
def test_for_policy_writes_the_grid_and_geometry_that_policy_checks(tiny_dataset, tmp_path, policy):
    out = tmp_path / str(policy)
    annotate(tiny_dataset, out, "--for-policy", policy)
    sidecar = GazeSidecar(out)
    assert (sidecar.grid, sidecar.geometry) == EXPECTED[policy]
    layout = TOKEN_LAYOUTS[policy]
    reader = LeRobotReader.open(tiny_dataset)
    sidecar.check_fits(reader, list(TINY_CAMERAS), layout.grid, str(layout.geometry), policy=policy)


def test_the_smolvla_sidecar_is_accepted_by_the_plugin(tiny_dataset, tmp_path):
    """lerobot's make_policy of a gaze_smolvla policy (a tiny random SmolVLM: SmolVLA's 8 x 8
    pad-bottomright tokens) reads the `--for-policy smolvla` sidecar without a refusal."""
    pytest.importorskip("num2words", reason="lerobot[smolvla] (num2words) is not installed: run make install")
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    from lerobot_policy_gaze import GazeSmolVLAConfig
    from tests.support.tiny_vlm import write_tiny_smolvlm

    out = tmp_path / "smolvla"
    annotate(tiny_dataset, out, "--for-policy", "smolvla")
    vlm = write_tiny_smolvlm(tmp_path / "vlm", [f"move the square ({i})" for i in (0, 1)])
    cfg = GazeSmolVLAConfig(
        vlm_model_name=str(vlm), gaze_sidecar=str(out), train_expert_only=False, device="cpu"
    )
    policy = make_policy(cfg, ds_meta=LeRobotDatasetMetadata("local/x", root=tiny_dataset))
    assert policy._gaze_term() is not None


@pytest.mark.parametrize(
    ("extra", "refusal"),
    [
        (["--for-policy", "smolvla", "--patch-grid", "16"], "--patch-grid 16: --for-policy smolvla trains on 8x8"),
        (["--for-policy", "pi0", "--geometry", "stretch"], "--geometry stretch: --for-policy pi0 trains on 16x16"),
        (["--for-policy", "lean", "--geometry", "pad-center"], "--geometry pad-center: --for-policy lean"),
    ],
)  # fmt: skip
def test_a_disagreeing_grid_or_geometry_is_refused_in_one_line(tiny_dataset, tmp_path, extra, refusal):
    result = annotate(tiny_dataset, tmp_path / "out", *extra, expect=2)
    assert refusal in one_line(result)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("extra", "patches"),
    [
        (["--for-policy", "smolvla", "--patch-grid", "8", "--geometry", "pad-bottomright"], "8x8, pad-bottomright"),
        (["--for-policy", "lean", "--patch-grid", "4"], "4x4, stretch"),  # lean's grid is a setting
        (["--for-policy", "pi05"], "16x16, pad-center"),
    ],
)  # fmt: skip
def test_an_agreeing_or_lean_grid_is_taken(tiny_dataset, tmp_path, extra, patches):
    result = annotate(tiny_dataset, tmp_path / "out", *extra, "--dry-run")
    assert f"patches   {patches}," in result.stdout
