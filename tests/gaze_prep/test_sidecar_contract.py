"""The one sidecar contract, `GazeSidecar.check_fits`: does this sidecar fit this policy and this dataset?

Every refusal is specified here, once; `gaze-train fit`, `gaze-train overlap` and the lerobot plugin
(`lerobot_policy_gaze.common.GazeTerm`) ask this method, and the door tests at the end check that each
door's refusal is the contract's, word for word.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import zarr

from gaze_common.errors import SidecarError, SidecarMismatchError
from gaze_common.lerobot_io import LeRobotReader
from gaze_common.sidecar import GazeSidecar
from tests.support.datasets import TINY_CAMERAS, TINY_LENGTHS
from tests.support.prep import annotate_fixations, edit_info, redeclare_camera_size
from tests.support.train import TINY_GRID, one_line, tiny_fit, train_cli

CAMERAS = list(TINY_CAMERAS)


@pytest.fixture(scope="module")
def annotated_master(tiny_dataset_master, tmp_path_factory):
    """The tiny dataset with its fixation sidecar, annotated once for the module."""
    root = tmp_path_factory.mktemp("contract")
    dataset = root / "tiny"
    shutil.copytree(tiny_dataset_master, dataset)
    annotate_fixations(dataset, root, "--patch-grid", str(TINY_GRID))
    return dataset


@pytest.fixture
def tiny_dataset(annotated_master, tmp_path):
    """A private copy of the annotated dataset: tests edit its sidecar on purpose."""
    dst = tmp_path / "tiny"
    shutil.copytree(annotated_master, dst)
    return dst


@pytest.fixture
def sidecar(tiny_dataset):
    return tiny_dataset / "gaze" / "fixations"


def fits(sidecar, dataset, cameras=CAMERAS, grid=TINY_GRID, geometry="stretch", **kwargs):
    return GazeSidecar(sidecar).check_fits(LeRobotReader.open(dataset), cameras, grid, geometry, **kwargs)


def edit_patches(sidecar, change) -> None:
    patches = zarr.open_group(str(sidecar / "gaze.zarr"), mode="r+")["patches"]
    row = patches[14]  # episode 1, frame 2 (episode 0 has 12 frames)
    change(row)
    patches[14] = row


def test_a_fitting_sidecar_passes_with_each_cameras_valid_fraction(tiny_dataset, sidecar):
    assert fits(sidecar, tiny_dataset) == {c: 1.0 for c in CAMERAS}
    assert fits(sidecar, tiny_dataset, cameras=CAMERAS[1:]) == {CAMERAS[1]: 1.0}


def test_another_dataset_is_refused_naming_the_sidecar_and_the_dataset(tiny_dataset, sidecar, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(tiny_dataset, other, ignore=shutil.ignore_patterns("gaze"))
    edit_info(other, fps=20)
    with pytest.raises(SidecarMismatchError, match="fps differ") as refused:
        fits(sidecar, other)
    assert str(sidecar) in str(refused.value) and str(other) in str(refused.value)


def test_a_camera_without_gaze_is_refused_with_the_annotate_command(tiny_dataset, tmp_path):
    one_camera = tiny_dataset / "gaze" / "one-camera"
    annotate_fixations(
        tiny_dataset, tmp_path, "--patch-grid", TINY_GRID, "--cameras", CAMERAS[0], "--output", one_camera
    )
    with pytest.raises(SidecarMismatchError, match=f"no gaze for camera.s. {CAMERAS[1]}") as refused:
        fits(one_camera, tiny_dataset)
    assert f"gaze-prep annotate {tiny_dataset} --cameras {','.join(CAMERAS)} --overwrite" in str(
        refused.value
    )


def test_a_camera_the_dataset_lacks_is_refused_without_annotate_advice(tiny_dataset, sidecar):
    """A policy from another dataset: annotating cannot add a camera, so the line does not suggest it."""
    with pytest.raises(SidecarMismatchError) as refused:
        fits(sidecar, tiny_dataset, cameras=[CAMERAS[0], "observation.images.side"])
    line = str(refused.value)
    assert f"{tiny_dataset}: the policy reads camera(s) observation.images.side, which this dataset" in line
    assert f"(it has {', '.join(CAMERAS)})" in line and "gaze-prep annotate" not in line, line


def test_another_grid_is_refused_with_the_annotate_command_that_fits(tiny_dataset, sidecar):
    with pytest.raises(SidecarMismatchError, match="--patch-grid 8 --geometry stretch") as refused:
        fits(sidecar, tiny_dataset, grid=8)
    assert f"are {TINY_GRID}x{TINY_GRID} stretch" in str(refused.value)


def test_another_geometry_is_refused_and_the_trainers_alternative_is_appended(tiny_dataset, sidecar):
    with pytest.raises(SidecarMismatchError, match="--geometry pad-center .*, or train with X$"):
        fits(sidecar, tiny_dataset, geometry="pad-center", instead="or train with X")


def test_a_nan_row_is_refused_naming_episode_frame_and_camera(tiny_dataset, sidecar):
    edit_patches(sidecar, lambda row: row.__setitem__((0, 3), np.nan))
    with pytest.raises(SidecarError, match="episode 1 frame 2 .*observation.images.front.*non-finite"):
        fits(sidecar, tiny_dataset)


def test_an_unnormalised_row_is_refused(tiny_dataset, sidecar):
    edit_patches(sidecar, lambda row: row.__imul__(3))
    with pytest.raises(SidecarError, match="episode 1 frame 2 .*not a distribution .sum 3"):
        fits(sidecar, tiny_dataset)


def test_a_camera_without_valid_gaze_in_the_frames_used_is_refused(tiny_dataset, sidecar):
    valid = zarr.open_group(str(sidecar / "gaze.zarr"), mode="r+")["valid"]
    flags = valid[:]
    flags[: TINY_LENGTHS[0], 1] = False  # the wrist camera has no gaze in episode 0
    valid[:] = flags
    assert fits(sidecar, tiny_dataset, cameras=CAMERAS[1:])[CAMERAS[1]] < 1.0
    with pytest.raises(SidecarError, match="observation.images.wrist have no valid gaze frame in the frames"):
        fits(sidecar, tiny_dataset, frames=[(0, TINY_LENGTHS[0])])


# --- the doors: each refuses with the contract's own message -------------------------------------------


def test_fit_refuses_with_the_contract(tiny_dataset, sidecar, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(tiny_dataset, other, ignore=shutil.ignore_patterns("gaze"))
    redeclare_camera_size(other)
    with pytest.raises(SidecarMismatchError) as contract:
        fits(sidecar, other)
    args = ["fit", other, "--gaze", sidecar, "--grid", TINY_GRID, "--output", tmp_path / "r"]
    line = one_line(train_cli(*args, expect=2))
    assert line == f"error: {contract.value}"


def test_overlap_refuses_with_the_contract(tiny_dataset, sidecar, tmp_path, reset_accelerate):
    from gaze_train.trainer import fit

    run = fit(tiny_fit(tiny_dataset, tmp_path / "run", str(sidecar), steps=2, eval_every=2), progress=False)
    coarse = tmp_path / "grid-2"
    annotate_fixations(tiny_dataset, tmp_path, "--patch-grid", "2", "--output", coarse)
    with pytest.raises(SidecarMismatchError) as contract:
        fits(coarse, tiny_dataset, policy="lean")
    args = ["overlap", run, "--dataset", tiny_dataset, "--gaze", coarse, "--episodes", "all"]
    assert one_line(train_cli(*args, expect=2)) == f"error: {contract.value}"


def test_the_plugin_refuses_with_the_contract(tiny_dataset, sidecar, tmp_path):
    """lerobot's make_policy of a gaze_smolvla policy (a tiny random SmolVLM, 8 x 8 pad-bottomright
    tokens) with the module's 4 x 4 stretch sidecar: the gaze term's refusal is the contract's."""
    pytest.importorskip("num2words", reason="lerobot[smolvla] (num2words) is not installed: run make install")
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    from lerobot_policy_gaze import GazeSmolVLAConfig
    from tests.support.tiny_vlm import write_tiny_smolvlm

    vlm = write_tiny_smolvlm(tmp_path / "vlm", [f"move the square ({i})" for i in (0, 1)])
    cfg = GazeSmolVLAConfig(
        vlm_model_name=str(vlm), gaze_sidecar=str(sidecar), train_expert_only=False, device="cpu"
    )
    policy = make_policy(cfg, ds_meta=LeRobotDatasetMetadata("local/x", root=tiny_dataset))
    with pytest.raises(SidecarMismatchError) as contract:
        fits(sidecar, tiny_dataset, grid=8, geometry="pad-bottomright", policy="smolvla")
    assert "--for-policy smolvla " in str(contract.value)
    with pytest.raises(SidecarMismatchError) as door:
        policy._gaze_term()
    assert str(door.value) == str(contract.value)
