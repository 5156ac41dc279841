"""A run's gaze after training: `report` and `export` refuse a sidecar re-annotated since the run trained
on it, and `fit` stops (leaving its last good checkpoint) when its sidecar is replaced while it trains.

One small run on the tiny dataset's fixations sidecar is shared by the module, and one center sidecar of
the same grid stands in for the re-annotation (swapped in as `annotate --overwrite` swaps its result in);
tests that change them work on copies."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file

from gaze_common.sidecar import GazeSidecar
from gaze_train.checkpoint import last_checkpoint, resolve_checkpoint, verify_checksum
from tests.support.prep import cli as prep_cli
from tests.support.train import TINY_GRID, FixationsRun, one_line, train_cli


class Trained(FixationsRun):
    def copies(self, dst: Path) -> tuple[Path, Path, Path]:
        """A copy of the dataset (with both sidecars) and of the run, the run pointing at the copy."""
        dataset = shutil.copytree(self.dataset, dst / "tiny")
        run = shutil.copytree(self.run, dst / "run")
        saved = json.loads((run / "config.json").read_text())
        sidecar = dataset / "gaze" / "fixations"
        (run / "config.json").write_text(json.dumps(saved | {"gaze": str(sidecar), "dataset": str(dataset)}))
        return dataset, sidecar, run


@pytest.fixture(scope="module")
def trained(tiny_dataset_master, tmp_path_factory) -> Trained:
    t = Trained(tmp_path_factory.mktemp("trained-gaze"))
    t.prepare(tiny_dataset_master)
    prep_cli("annotate", t.dataset, "--source", "center", "--patch-grid", TINY_GRID, "--no-progress")
    t.fit()
    return t


def _reannotate(sidecar: Path, other: Path) -> None:
    """`sidecar` now holds `other`'s gaze, replaced whole. Swapped by two renames, so a fit checking it
    meanwhile almost surely sees the old or the new one (removing the old one in place left a window of
    a half-deleted sidecar, whose refusal names the damage instead: a flaky CI run)."""
    staged, old = sidecar.with_name(sidecar.name + ".new"), sidecar.with_name(sidecar.name + ".old")
    shutil.copytree(other, staged)
    sidecar.rename(old)
    staged.rename(sidecar)
    shutil.rmtree(old)


def test_report_refuses_a_run_whose_sidecar_was_reannotated_since(trained, tmp_path):
    dataset, sidecar, run = trained.copies(tmp_path)
    train_cli("report", run, "--out", tmp_path / "before")  # the gaze it trained on: reported
    _reannotate(sidecar, dataset / "gaze" / "center")
    out = tmp_path / "report"
    line = one_line(train_cli("report", run, "--out", out, expect=2))
    recorded = json.loads((run / "config.json").read_text())["gaze_identity"]
    assert f"{run}: the sidecar it trained on, {sidecar}, no longer holds that gaze" in line, line
    assert f"gaze identity {recorded[7:19]} in {run / 'config.json'}" in line, line
    assert "re-annotated or edited since" in line and "put back the sidecar the run trained on" in line
    assert not out.exists()  # nothing half-written
    # the sidecar gone: report does not need it (the run's results are its own files)
    shutil.rmtree(sidecar)
    train_cli("report", run, "--out", out)
    assert (out / "report.md").is_file()


def _plugin_checkpoint(root: Path, sidecar: Path) -> Path:
    """A lerobot-train gaze_smolvla checkpoint's pretrained_model whose config records its sidecar and
    the gaze identity it trained on, as the plugin writes them."""
    src = root / "out" / "checkpoints" / "000002" / "pretrained_model"
    src.mkdir(parents=True)
    config = {
        "type": "gaze_smolvla",
        "gaze_lambda": 0.1,
        "gaze_sidecar": str(sidecar),
        "gaze_identity": GazeSidecar(sidecar).identity(),
    }
    (src / "config.json").write_text(json.dumps(config))
    (src / "train_config.json").write_text(json.dumps({"policy": {"type": "gaze_smolvla"}}))
    save_file({"w": torch.arange(4096, dtype=torch.float32)}, src / "model.safetensors")
    return src


def test_export_refuses_a_checkpoint_whose_sidecar_was_reannotated_since(trained, tmp_path):
    dataset = shutil.copytree(trained.dataset, tmp_path / "tiny")
    sidecar = dataset / "gaze" / "fixations"
    src = _plugin_checkpoint(tmp_path, sidecar)
    train_cli("export", src, "--out", tmp_path / "before")  # the gaze it trained on: exported
    _reannotate(sidecar, dataset / "gaze" / "center")
    out = tmp_path / "export"
    line = one_line(train_cli("export", src, "--out", out, expect=2))
    assert f"{src}: the sidecar it trained on, {sidecar}, no longer holds that gaze" in line, line
    assert f"in {src / 'config.json'}" in line and "put back the sidecar the run trained on" in line
    assert not out.exists()
    shutil.rmtree(sidecar)  # gone: the export does not read it
    train_cli("export", src, "--out", out)
    assert (out / "model.safetensors").is_file()


@pytest.mark.slow
def test_fit_stops_when_its_sidecar_is_replaced_while_it_trains(trained, tmp_path):
    dataset = shutil.copytree(trained.dataset, tmp_path / "tiny")
    sidecar = dataset / "gaze" / "fixations"
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "gaze_train.cli", "fit", str(dataset), "--gaze", str(sidecar)]
    cmd += ["--config", str(trained.config), "--steps", "100000", "--output", str(out), "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    fit = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        deadline = time.monotonic() + 240
        while not (out / "checkpoints" / "last").is_file() or last_checkpoint(out) is None:
            assert fit.poll() is None, fit.communicate()
            assert time.monotonic() < deadline, "no checkpoint within 240 s"
            time.sleep(0.2)
        _reannotate(sidecar, dataset / "gaze" / "center")  # re-annotated under the running fit
        _, stderr = fit.communicate(timeout=240)
    finally:
        if fit.poll() is None:
            fit.kill()
            fit.wait()
    assert fit.returncode == 2, stderr
    last_line = stderr.strip().splitlines()[-1]
    assert "Traceback" not in stderr and last_line.startswith("error: "), stderr
    assert f"the sidecar {sidecar} changed while the run trained" in last_line, last_line
    # The reason depends on when the check ran: usually the new gaze ("re-annotated or edited"), rarely
    # no sidecar or a mix of the two (between the renames); each is refused in this one line.
    assert "training stopped before saving step" in last_line, last_line
    # the last good checkpoint stays, complete; nothing of a later one is left
    last = resolve_checkpoint(out)
    assert f"(last good checkpoint: {last.name})" in last_line, last_line
    for name in ("model.safetensors", "training_state.pt"):
        verify_checksum(last, name)
    later = [p.name for p in (out / "checkpoints").iterdir() if p.name not in ("last", last.name)]
    assert all(p < last.name for p in later if p.startswith("step-")), later
    assert not [p for p in later if not p.startswith("step-")], later  # no staged checkpoint
    # put back, the run resumes from there
    shutil.rmtree(sidecar)
    shutil.copytree(trained.sidecar, sidecar)
    steps = int(last.name.removeprefix("step-")) + 2
    train_cli("fit", dataset, "--output", out, "--resume", "--steps", steps, "--no-progress")
    assert resolve_checkpoint(out).name == f"step-{steps:06d}"
