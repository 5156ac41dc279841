"""`gaze_smolvla` as a LeRobot user runs it (issue 20): a sidecar kept anywhere and checked against the
dataset lerobot trains on, the same gaze-row checks as `gaze-train fit`, lerobot's image augmentation, a
pretrained start, `--policy.path` of a gaze checkpoint with `--rename_map` and its resume, and bf16
autocast; what lerobot does not hand the policy (`--rename_map`, the image transforms) is checked on the
first batch (issue 32, item 5).

All on the tiny four-episode, two-camera dataset with a tiny random SmolVLM (no GL, nothing downloaded);
runs go through lerobot's own `lerobot-train` in-process. The issue's command itself, run by the installed
`lerobot-train` with a sidecar made in another folder, is test_plugin_smolvla's (on the recorded sim data).
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from gaze_common.errors import SidecarError
from gaze_train.errors import ConfigError, GazeMismatchError
from tests.support.prep import cli, fixation_table

pytest.importorskip("num2words", reason="lerobot[smolvla] (num2words) is not installed: run make install")

TASKS = ["move the square (0)", "move the square (1)"]
SMOLVLA = ["--policy.push_to_hub=false", "--policy.device=cpu", "--policy.chunk_size=4"]
SMOLVLA += ["--policy.n_action_steps=4", "--policy.train_expert_only=false"]
PHOTOMETRIC = {"brightness": {"type": "ColorJitter", "kwargs": {"brightness": [0.8, 1.2]}}}


@pytest.fixture(scope="module")
def tiny_gaze(tiny_dataset_master, tmp_path_factory):
    """(dataset, sidecar, vlm): the sidecar made by `gaze-prep annotate DATASET --output SIDECAR` in a
    folder of its own, on SmolVLA's 8 x 8 bottom-right grid."""
    from tests.support.tiny_vlm import write_tiny_smolvlm

    root = tmp_path_factory.mktemp("real_use")
    ds = root / "tiny"
    shutil.copytree(tiny_dataset_master, ds)
    sidecar = root / "elsewhere" / "front-and-wrist"
    cli(
        "annotate", ds, "--source", "fixations", "--fixations", fixation_table(root / "fix.parquet"),
        "--window", "0", "--patch-grid", "8", "--geometry", "pad-bottomright", "--output", sidecar,
        "--no-progress",
    )  # fmt: skip
    return ds, sidecar, write_tiny_smolvlm(root / "vlm", TASKS)


def logged(caplog, capsys) -> str:
    """lerobot's log lines (its init_logging writes to stderr beside pytest's capture)."""
    captured = capsys.readouterr()
    return caplog.text + captured.err + captured.out


def lerobot_train(monkeypatch, *args: str | Path) -> None:
    from lerobot.scripts import lerobot_train as script

    monkeypatch.setattr(sys, "argv", ["lerobot-train", *map(str, args)])
    script.main()


def run_args(ds: Path, sidecar: Path, out: Path) -> list[str]:
    return [
        f"--policy.gaze_sidecar={sidecar}", "--policy.gaze_lambda=0.1", *SMOLVLA,
        "--dataset.repo_id=local/tiny", f"--dataset.root={ds}", "--dataset.video_backend=pyav",
        "--batch_size=2", "--num_workers=0", "--log_freq=1", f"--output_dir={out}",
    ]  # fmt: skip


def gaze_policy(vlm: Path, ds: Path, sidecar: Path):
    """`make_policy` as lerobot-train calls it (the training dataset's metadata) and the gaze term built."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    from lerobot_policy_gaze import GazeSmolVLAConfig

    cfg = GazeSmolVLAConfig(
        vlm_model_name=str(vlm), gaze_sidecar=str(sidecar), train_expert_only=False, device="cpu"
    )
    policy = make_policy(cfg, ds_meta=LeRobotDatasetMetadata("local/x", root=ds))
    return policy._gaze_term()


def copy_sidecar(sidecar: Path, into: Path, edit, reannotated: bool = True) -> Path:
    """A copy of the sidecar with `edit(group)` applied to its zarr arrays (in the dataset's gaze/ folder,
    where the old plugin looked for its dataset). `reannotated`: its manifest's checksums are those of
    the edited arrays, as if annotate had written these rows; else the edit is one the checksums catch."""
    import zarr

    from gaze_common.sidecar import GazeSidecar

    shutil.rmtree(into, ignore_errors=True)
    shutil.copytree(sidecar, into)
    edit(zarr.open_group(str(into / "gaze.zarr"), mode="r+"))
    if reannotated:
        path = into / "manifest.json"
        manifest = json.loads(path.read_text())
        recorded = manifest.pop("checksums", {})
        path.write_text(json.dumps(manifest))  # no checksums: the reader computes them
        manifest["checksums"] = {**recorded, **GazeSidecar(into).verify_checksums()}
        path.write_text(json.dumps(manifest))
    return into


def test_a_sidecar_of_another_dataset_is_refused_naming_both(tiny_gaze, tmp_path):
    """The sidecar sits in its own dataset's gaze/ folder and fits there; lerobot trains on another dataset
    (the same recording less one episode): refused, naming the sidecar and the training dataset."""
    from lerobot.datasets.dataset_tools import delete_episodes
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds, sidecar, vlm = tiny_gaze
    own = tmp_path / "own"
    shutil.copytree(ds, own)
    shutil.copytree(sidecar, own / "gaze" / "fixations")
    other = tmp_path / "other"
    delete_episodes(LeRobotDataset("local/tiny", root=ds, video_backend="pyav"), [1], other, "local/other")
    with pytest.raises(GazeMismatchError) as refused:
        gaze_policy(vlm, other, own / "gaze" / "fixations")
    message = str(refused.value)
    assert str(own / "gaze" / "fixations") in message and str(other) in message


def test_a_sidecar_with_a_nan_row_is_refused_as_gaze_train_fit_refuses_it(tiny_gaze):
    ds, sidecar, vlm = tiny_gaze

    def nan_row(group) -> None:
        patches = group["patches"]
        row = patches[30]
        row[0, 5] = np.nan
        patches[30] = row

    bad = copy_sidecar(sidecar, ds / "gaze" / "nan", nan_row)
    with pytest.raises(SidecarError, match=r"index 30\)"):
        gaze_policy(vlm, ds, bad)


def test_a_sidecar_without_valid_gaze_is_refused_without_wrong_advice(tiny_gaze):
    """Every row invalid (uniform fallback): the refusal says so, and does not send the user to
    train_expert_only=false, which this run already passes."""
    ds, sidecar, vlm = tiny_gaze

    def invalid(group) -> None:
        group["valid"][:] = np.zeros(group["valid"].shape, dtype=bool)

    empty = copy_sidecar(sidecar, ds / "gaze" / "empty", invalid)
    with pytest.raises(SidecarError) as refused:
        gaze_policy(vlm, ds, empty)
    assert "no valid gaze" in str(refused.value) and "train_expert_only" not in str(refused.value)


def test_the_reachability_check_waits_for_a_batch_with_valid_gaze(tiny_gaze):
    """A first batch whose frames all lack gaze has a constant KL: the check that the KL reaches a
    trainable parameter waits for a batch with gaze instead of refusing a run that is set up right."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_pre_post_processors
    from torch.utils.data import default_collate

    ds, sidecar, vlm = tiny_gaze

    def no_gaze_in_frames_0_and_1(group) -> None:
        valid = group["valid"][:]
        valid[:2] = False
        group["valid"][:] = valid

    partial = copy_sidecar(sidecar, ds / "gaze" / "partial", no_gaze_in_frames_0_and_1)
    term = gaze_policy(vlm, ds, partial)
    policy = term.adapter.policy
    meta = LeRobotDatasetMetadata("local/x", root=ds)
    deltas = resolve_delta_timestamps(policy.config, meta)  # action chunks, as lerobot-train loads them
    dataset = LeRobotDataset("local/x", root=ds, video_backend="pyav", delta_timestamps=deltas)
    pre, _ = make_pre_post_processors(policy.config, dataset_stats=meta.stats)
    policy.train()
    for frames, checked in (([0, 1], False), ([2, 3], True)):
        out = policy.forward(pre(default_collate([dataset[i] for i in frames])))[1]
        assert term.checked is checked and np.isfinite(out["gaze_kl"])


AFFINE = {"affine": {"type": "RandomAffine", "kwargs": {"degrees": [-5.0, 5.0], "translate": [0.05, 0.05]}}}


@pytest.mark.parametrize(
    "tfs",
    [None, AFFINE, PHOTOMETRIC],
    ids=["lerobot-default-set", "affine-only", "photometric-not-stated"],
)
def test_augmented_frames_are_refused_at_step_1_unless_stated_photometric(
    tiny_gaze, tmp_path, monkeypatch, tfs
):
    """lerobot gives the policy nothing of `--dataset.image_transforms` (issue 32, item 5): the first
    batch's frames are compared with the dataset's at its `index`. Augmented ones are refused before the
    first update, naming the photometric part of lerobot's default set and the flag that states it; the
    pretrained-start test trains with `--policy.gaze_image_transforms=photometric`."""
    ds, sidecar, vlm = tiny_gaze
    args = ["--policy.type=gaze_smolvla", f"--policy.vlm_model_name={vlm}", "--policy.load_vlm_weights=false"]
    args += ["--dataset.image_transforms.enable=true"]
    args += [f"--dataset.image_transforms.tfs={json.dumps(tfs)}"] if tfs else []
    with pytest.raises(ConfigError) as refused:
        lerobot_train(monkeypatch, *args, *run_args(ds, sidecar, tmp_path / "run"), "--steps=1")
    message = str(refused.value)
    assert (
        "frames are not the dataset's" in message and "--policy.gaze_image_transforms=photometric" in message
    )
    suggested = json.loads(message.split("--dataset.image_transforms.tfs='")[1].split("'")[0])
    assert suggested and all(t["type"] in ("ColorJitter", "SharpnessJitter") for t in suggested.values())
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_the_plugin_walks_no_call_stack():
    """What the guards need comes from the policy's own fields and the batches, not lerobot's locals."""
    import lerobot_policy_gaze

    root = Path(lerobot_policy_gaze.__file__).parent
    for path in root.rglob("*.py"):
        text = path.read_text()
        assert not any(s in text for s in ("_getframe", "inspect.stack", "f_locals", "f_back")), path


def save_tiny_checkpoint(policy, out: Path) -> Path:
    """A policy and its processors as `save_pretrained` writes them (what a hub checkpoint holds)."""
    from lerobot.policies.factory import make_pre_post_processors

    policy.save_pretrained(out)
    for pipeline in make_pre_post_processors(policy.config, dataset_stats=None):
        pipeline.save_pretrained(out)
    return out


def test_a_pretrained_smolvla_starts_a_gaze_smolvla_run(tiny_gaze, tmp_path, monkeypatch):
    """`--policy.type=gaze_smolvla --policy.pretrained_path=CKPT` (a stock SmolVLA checkpoint, here with
    photometric augmentation on) loads the checkpoint's weights and trains with the KL."""
    from safetensors.torch import load_file

    from tests.support.smolvla import smolvla_policy

    ds, sidecar, vlm = tiny_gaze
    ckpt = save_tiny_checkpoint(smolvla_policy(vlm, frame_hw=(48, 64)), tmp_path / "smolvla")
    out = tmp_path / "run"
    lerobot_train(
        monkeypatch,
        "--policy.type=gaze_smolvla",
        f"--policy.vlm_model_name={vlm}",
        "--policy.load_vlm_weights=false",
        f"--policy.pretrained_path={ckpt}",
        *run_args(ds, sidecar, out),
        "--dataset.image_transforms.enable=true",
        f"--dataset.image_transforms.tfs={json.dumps(PHOTOMETRIC)}",
        "--policy.gaze_image_transforms=photometric",
        "--steps=1",
    )
    start, trained = (
        load_file(ckpt / "model.safetensors"),
        load_file(out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors"),
    )
    frozen = [k for k in start if "vision_model" in k]  # freeze_vision_encoder=true (lerobot's default)
    assert frozen and all(torch.equal(start[k], trained[k]) for k in frozen)


def renamed_gaze_checkpoint(vlm: Path, out: Path) -> Path:
    """A gaze_smolvla checkpoint whose cameras are `observation.images.cam_front` / `cam_wrist`."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_policy_gaze import GazeSmolVLAConfig
    from lerobot_policy_gaze.gaze_smolvla.modeling_gaze_smolvla import GazeSmolVLAPolicy

    cfg = GazeSmolVLAConfig(
        vlm_model_name=str(vlm), load_vlm_weights=False, chunk_size=4, n_action_steps=4, device="cpu"
    )
    cams = [f"observation.images.cam_{c}" for c in ("front", "wrist")]
    cfg.input_features = {new: PolicyFeature(FeatureType.VISUAL, (3, 48, 64)) for new in cams}
    cfg.input_features["observation.state"] = PolicyFeature(FeatureType.STATE, (2,))
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (2,))}
    torch.manual_seed(0)
    return save_tiny_checkpoint(GazeSmolVLAPolicy(cfg), out)


RENAMES = {f"observation.images.{c}": f"observation.images.cam_{c}" for c in ("front", "wrist")}


def test_policy_path_of_a_gaze_checkpoint_with_renamed_cameras_and_its_resume(
    tiny_gaze, tmp_path, monkeypatch
):
    """`--policy.path=GAZE_CKPT` whose cameras are named differently, mapped with `--rename_map`, which
    lerobot does not give the policy: stated again as `--policy.gaze_rename_map`, both cameras stay in the
    KL. The run fields go to train_config.json (a `--resume` keeps them, and trains), not config.json."""
    ds, sidecar, vlm = tiny_gaze
    ckpt = renamed_gaze_checkpoint(vlm, tmp_path / "gaze_smolvla")
    out = tmp_path / "run"
    renames = json.dumps(RENAMES)
    args = [f"--policy.path={ckpt}", *run_args(ds, sidecar, out), f"--rename_map={renames}"]
    with pytest.raises(
        ConfigError, match=r"cam_front.*pass the run's --rename_map .*--policy.gaze_rename_map"
    ):
        lerobot_train(monkeypatch, *args, "--steps=1")
    lerobot_train(monkeypatch, *args, f"--policy.gaze_rename_map={renames}", "--steps=1", "--save_freq=1")
    pretrained = out / "checkpoints" / "last" / "pretrained_model"
    saved = json.loads((pretrained / "config.json").read_text())
    assert saved["type"] == "gaze_smolvla" and saved["gaze_sidecar"] == str(sidecar)
    assert "gaze_rename_map" not in saved and "gaze_image_transforms" not in saved
    train_config = json.loads((pretrained / "train_config.json").read_text())
    assert train_config["policy"]["gaze_rename_map"] == RENAMES
    lerobot_train(
        monkeypatch, f"--config_path={pretrained / 'train_config.json'}", "--resume=true", "--steps=2"
    )
    assert (out / "checkpoints" / "000002").is_dir()


def test_cameras_swapped_by_the_rename_map_are_refused_naming_the_map(tiny_gaze, tmp_path, monkeypatch):
    """A `--policy.gaze_rename_map` that is not the run's `--rename_map` (here the run swaps the cameras):
    the first batch's frames show it, and the refusal names the map they show."""
    ds, sidecar, vlm = tiny_gaze
    ckpt = renamed_gaze_checkpoint(vlm, tmp_path / "gaze_smolvla")
    swapped = {"observation.images.front": "observation.images.cam_wrist"}
    swapped["observation.images.wrist"] = "observation.images.cam_front"
    with pytest.raises(GazeMismatchError) as refused:
        lerobot_train(
            monkeypatch,
            f"--policy.path={ckpt}",
            *run_args(ds, sidecar, tmp_path / "run"),
            f"--rename_map={json.dumps(swapped)}",
            f"--policy.gaze_rename_map={json.dumps(RENAMES)}",
            "--steps=1",
        )
    message = str(refused.value)
    assert "cam_front shows the dataset's observation.images.wrist" in message
    fix = json.loads(message.split("--policy.gaze_rename_map='")[1].split("'")[0])
    assert fix == swapped


@pytest.mark.usefixtures("reset_accelerate")
def test_lerobot_train_gaze_smolvla_with_use_amp_steps_in_bf16(
    tiny_gaze, tmp_path, monkeypatch, caplog, capsys
):
    """`--policy.use_amp=true` (SmolVLA has no `dtype` field: lerobot-train then autocasts in the device's
    default, bf16 on CPU): one step with the KL, finite."""
    ds, sidecar, vlm = tiny_gaze
    caplog.set_level("INFO")
    lerobot_train(
        monkeypatch,
        "--policy.type=gaze_smolvla",
        f"--policy.vlm_model_name={vlm}",
        "--policy.load_vlm_weights=false",
        "--policy.use_amp=true",
        *run_args(ds, sidecar, tmp_path / "run"),
        "--steps=1",
    )
    log = logged(caplog, capsys)
    assert "gaze_kl:" in log
    kl = float(log.split("gaze_kl:")[-1].split()[0])
    assert np.isfinite(kl) and kl > 0


def test_gaze_train_fit_pretrained_starts_from_the_checkpoint(tiny_gaze, tmp_path):
    """`gaze-train fit --policy smolvla --pretrained CKPT`: the run starts from the checkpoint's weights
    (perturbed, so that no random init could match them; one step at lr 1e-6 barely moves them)."""
    from safetensors.torch import load_file
    from typer.testing import CliRunner

    from gaze_train.checkpoint import load_policy
    from gaze_train.cli import app
    from tests.support.smolvla import smolvla_policy

    ds, sidecar, vlm = tiny_gaze
    policy = smolvla_policy(vlm)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    ckpt = save_tiny_checkpoint(policy, tmp_path / "smolvla")
    config = tmp_path / "fit.json"
    fields = {"log_every": 1, "eval_every": 1, "save_every": 1, "eval_batches": 1, "val_episodes": 1}
    config.write_text(json.dumps({**fields, "policy": {"chunk": 4, "n_action_steps": 2}}))
    run = tmp_path / "run"
    args = ["fit", str(ds), "--gaze", str(sidecar), "--policy", "smolvla", "--vlm", str(vlm)]
    args += ["--pretrained", str(ckpt), "--config", str(config), "--output", str(run), "--steps", "1"]
    args += ["--batch-size", "2", "--lr", "1e-6", "--no-progress"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    start = load_file(ckpt / "model.safetensors")
    trained = load_policy(run).policy.state_dict()
    assert start.keys() <= trained.keys()
    assert max(float((trained[k] - start[k]).abs().max()) for k in start) < 1e-3


def test_an_edited_sidecar_is_refused_and_a_resume_refuses_other_gaze(tiny_gaze, tmp_path, monkeypatch):
    """Issue 35, items 1, 2 and 10: the plugin verifies the sidecar's checksums, records its gaze identity
    in the policy config (saved with every checkpoint), refuses a resume against other gaze, and keeps
    the sidecar's path absolute."""
    from gaze_common.errors import SidecarMismatchError
    from gaze_common.sidecar import GazeSidecar
    from lerobot_policy_gaze import GazeSmolVLAConfig

    ds, sidecar, vlm = tiny_gaze

    def rolled(group) -> None:  # every row moved on by one frame: still distributions
        group["patches"][:] = np.roll(group["patches"][:], 1, axis=0)

    edited = copy_sidecar(sidecar, tmp_path / "rolled", rolled, reannotated=False)
    with pytest.raises(SidecarError, match="patches differ from the checksums in manifest.json"):
        gaze_policy(vlm, ds, edited)
    term = gaze_policy(vlm, ds, sidecar)
    assert term.sidecar.path == sidecar
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    assert term.adapter.policy.config.gaze_identity == GazeSidecar(sidecar).identity()
    cfg = GazeSmolVLAConfig(
        vlm_model_name=str(vlm), gaze_sidecar=str(sidecar), train_expert_only=False, device="cpu"
    )
    cfg.gaze_identity = "sha256:" + "0" * 64  # the checkpoint being resumed trained on other gaze
    policy = make_policy(cfg, ds_meta=LeRobotDatasetMetadata("local/x", root=ds))
    # A policy from a checkpoint (`--resume` or `--policy.path`: it cannot tell which) refuses other gaze,
    # naming the way to start a new run from the checkpoint on this gaze.
    with pytest.raises(SidecarMismatchError, match="not the gaze the run trained on .gaze identity 0000000"):
        policy._gaze_term()
    cfg.gaze_identity = "sha256:" + "0" * 64
    with pytest.raises(SidecarMismatchError, match=r"--policy\.gaze_identity=null"):
        make_policy(cfg, ds_meta=LeRobotDatasetMetadata("local/x", root=ds))._gaze_term()
    monkeypatch.chdir(sidecar.parent)
    relative = GazeSmolVLAConfig(vlm_model_name=str(vlm), gaze_sidecar=sidecar.name, device="cpu")
    assert relative.gaze_sidecar == str(sidecar)
