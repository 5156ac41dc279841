"""The `gaze_smolvla` lerobot plugin: lerobot-train finds it with no flag, trains with the gaze term on a
recorded 2-camera sim dataset with kinematic gaze, and the export loads in stock lerobot."""

from __future__ import annotations

import json
import shutil

import pytest
import torch

from tests.support.prep import cli
from tests.support.smolvla import run_issue_command

pytest.importorskip("num2words", reason="lerobot[smolvla] (num2words) is not installed: run make install")


@pytest.fixture(scope="module")
def sim_gaze(pick_recording, tmp_path_factory):
    """(dataset, sidecar, vlm): 2 scripted pick episodes, kinematic gaze on SmolVLA's 8x8 bottom-right grid,
    the sidecar made by `gaze-prep annotate DATASET --output SIDECAR` in a folder of its own."""
    from tests.support.tiny_vlm import write_tiny_smolvlm

    root = tmp_path_factory.mktemp("plugin")
    ds = shutil.copytree(pick_recording, root / "pick")
    sidecar = root / "elsewhere" / "kinematic"
    cli(
        "annotate", ds, "--source", "kinematic", "-o", "objects=observation.object_pos",
        "--patch-grid", "8", "--geometry", "pad-bottomright", "--workers", "1", "--output", sidecar,
    )  # fmt: skip
    import pyarrow.parquet as pq

    tasks = list(pq.read_table(ds / "meta" / "tasks.parquet").to_pandas().index.astype(str))
    return ds, sidecar, write_tiny_smolvlm(root / "vlm", tasks)


@pytest.mark.slow
def test_lerobot_train_runs_gaze_smolvla_and_the_export_loads_as_smolvla(sim_gaze, tmp_path):
    """Issue 20's "Done when" command, verbatim but for paths (plus a log line per step, no workers), run
    by the installed `lerobot-train` with a sidecar made in another folder; then the export loads as a
    stock SmolVLA. (The one run of the installed command on this path: the tiny dataset's runs go
    through lerobot-train in-process, in test_plugin_real_use.)"""
    ds, sidecar, vlm = sim_gaze
    out = tmp_path / "out"
    run = run_issue_command(ds, sidecar, vlm, out)
    assert run.returncode == 0, run.stderr[-3000:]
    log = run.stdout + run.stderr
    assert "gaze_kl" in log and "gaze_overlap" in log  # lerobot's MetricsTracker logged the gaze term
    assert (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
    saved = json.loads((out / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert saved["type"] == "gaze_smolvla" and saved["gaze_lambda"] == 0.1

    from typer.testing import CliRunner

    from gaze_train.cli import app

    exported = tmp_path / "exported"
    result = CliRunner().invoke(app, ["export", str(out), "--out", str(exported)])
    assert result.exit_code == 0, result.output
    assert not (exported / "train_config.json").exists()

    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    policy = SmolVLAPolicy.from_pretrained(exported)
    assert type(policy) is SmolVLAPolicy and policy.config.type == "smolvla"
    assert not hasattr(policy.config, "gaze_sidecar")
    pre, post = make_pre_post_processors(policy.config, pretrained_path=exported)
    item = LeRobotDataset("local/x", root=ds, video_backend="pyav")[0]
    obs = {k: v for k, v in item.items() if k.startswith("observation.")} | {"task": item["task"]}
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 7) and torch.isfinite(action).all()


def test_frozen_defaults_are_refused_naming_the_flag(sim_gaze):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    from gaze_train.kl import NoKLGradient
    from lerobot_policy_gaze import GazeSmolVLAConfig

    ds, sidecar, vlm = sim_gaze
    meta = LeRobotDatasetMetadata("local/x", root=ds)
    cfg = GazeSmolVLAConfig(vlm_model_name=str(vlm), gaze_sidecar=str(sidecar), device="cpu")
    with pytest.raises(NoKLGradient, match=r"--policy\.train_expert_only=false"):
        make_policy(cfg, ds_meta=meta)


def test_sidecar_of_another_geometry_is_refused_with_what_to_rerun(sim_gaze, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    from gaze_train.errors import GazeMismatchError
    from lerobot_policy_gaze import GazeSmolVLAConfig

    ds, sidecar, vlm = sim_gaze
    other = tmp_path / "centre"
    shutil.copytree(sidecar, other)
    manifest = json.loads((other / "manifest.json").read_text())
    manifest["patches"]["geometry"] = "pad-center"  # as if annotated for Pi0
    (other / "manifest.json").write_text(json.dumps(manifest))
    cfg = GazeSmolVLAConfig(
        vlm_model_name=str(vlm),
        gaze_sidecar=str(other),  # outside the dataset: checked against the one make_policy is given
        train_expert_only=False,
        device="cpu",
    )
    policy = make_policy(cfg, ds_meta=LeRobotDatasetMetadata("local/x", root=ds))
    with pytest.raises(GazeMismatchError, match="--for-policy smolvla "):
        policy._gaze_term()
