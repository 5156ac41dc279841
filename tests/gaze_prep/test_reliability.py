"""Issue 22, gaze-prep: metadata that lies, outputs inside the dataset or behind links, sidecars with no
valid frame, damaged files, and checksums that catch reordered rows."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import zarr

from gaze_common.errors import SidecarError
from gaze_common.lerobot_io import LeRobotReader
from gaze_common.sidecar import GazeSidecar
from gaze_prep.errors import SourceConfigError
from gaze_prep.sidecar_validate import validate
from gaze_prep.sources import build_source
from gaze_prep.sources.base import EpisodeContext
from gaze_prep.sources.kinematic import column
from tests.support.datasets import TINY_CAMERAS, TINY_LENGTHS
from tests.support.prep import cli, edit_info, fixation_table

FRONT, WRIST = list(TINY_CAMERAS)
N_TINY = sum(TINY_LENGTHS)


def one_line(result) -> str:
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    return lines[0]


def center(dataset: Path, *extra: str | Path, expect: int = 0):
    return cli("annotate", dataset, "--source", "center", "--no-progress", *extra, expect=expect)


# --- a sparse fixations sidecar, annotated once for the tests that break copies of it -------------------


@pytest.fixture(scope="module")
def sparse(tiny_dataset_master, tmp_path_factory):
    """Fixations on the first two frames of every episode (9 % of the frames): gaze that varies from
    row to row and camera to camera, and low coverage. Returns (sidecar, annotate result)."""
    base = tmp_path_factory.mktemp("sparse")
    table = pq.read_table(fixation_table(base / "all.parquet"))
    table = table.filter(pa.compute.less(table["frame_index"], 1))
    pq.write_table(table, base / "fix.parquet")
    out = base / "sidecar"
    args = ["--source", "fixations", "--fixations", base / "fix.parquet", "--window", "0"]
    result = cli("annotate", tiny_dataset_master, *args, "--output", out, "--no-progress")
    return out, result, args


@pytest.fixture
def sidecar(sparse, tmp_path) -> Path:
    copy = tmp_path / "sidecar"
    shutil.copytree(sparse[0], copy)
    return copy


def test_low_coverage_warns_and_the_sidecar_is_valid(sparse):
    out, result, _ = sparse
    assert f"camera {FRONT} has gaze on only 9.3% of the {N_TINY} annotated frames" in result.stderr
    assert validate(out) == []


def test_a_camera_without_valid_frames_is_refused(sidecar):
    group = zarr.open_group(str(sidecar / "gaze.zarr"), mode="r+")
    valid = group["valid"][:]
    valid[:, 1] = False
    group["valid"][:] = valid
    with pytest.raises(SidecarError, match=f"camera.s. {WRIST} have no valid gaze frame"):
        GazeSidecar(sidecar).check_has_valid()
    assert GazeSidecar(sidecar).check_has_valid([FRONT]) == {FRONT: pytest.approx(4 / N_TINY)}
    with pytest.raises(SidecarError, match="in the frames used"):  # episode 1 has gaze on frame 12 only
        GazeSidecar(sidecar).check_has_valid([FRONT], [(13, 19)])
    assert any(f"{WRIST} have no valid gaze frame" in p for p in validate(sidecar))


def test_a_deleted_valid_chunk_is_a_sidecar_without_gaze(sidecar):
    """zarr fills a missing chunk with the fill value (False): every row then reads as not valid."""
    for chunk in (sidecar / "gaze.zarr" / "valid" / "c").rglob("*"):
        if chunk.is_file():
            chunk.unlink()
    with pytest.raises(SidecarError, match="have no valid gaze frame"):
        GazeSidecar(sidecar).check_has_valid()
    result = cli("validate", sidecar, expect=1)
    assert "no valid gaze frame" in result.stderr


def test_a_damaged_chunk_is_one_line_everywhere(sidecar):
    (chunk,) = [c for c in (sidecar / "gaze.zarr" / "patches" / "c").rglob("*") if c.is_file()]
    chunk.write_bytes(chunk.read_bytes()[: chunk.stat().st_size // 2])
    (problem,) = validate(sidecar)
    assert "gaze.zarr/patches: rows 0.." in problem and "a chunk is damaged" in problem
    assert "episodes 0..3" in problem and "annotate --overwrite" in problem
    assert "a chunk is damaged" in one_line(cli("inspect", sidecar, expect=2))
    with pytest.raises(SidecarError, match="a chunk is damaged"):
        GazeSidecar(sidecar).rows(np.array([3, 4]))
    with pytest.raises(SidecarError, match="a chunk is damaged"):
        GazeSidecar(sidecar).check_rows()


def test_an_edited_grid_or_camera_list_is_refused_when_opened(sidecar):
    manifest = json.loads((sidecar / "manifest.json").read_text())
    (sidecar / "manifest.json").write_text(
        json.dumps({**manifest, "patches": {**manifest["patches"], "grid": 2}})
    )
    with pytest.raises(
        SidecarError, match=r"array patches is \(43, 2, 256\) float32, the manifest describes"
    ):
        GazeSidecar(sidecar)
    assert "the manifest or the arrays were edited" in validate(sidecar)[0]
    (sidecar / "manifest.json").write_text(json.dumps({**manifest, "cameras": manifest["cameras"][:1]}))
    with pytest.raises(SidecarError, match="1 cameras"):
        GazeSidecar(sidecar)


def test_checksums_catch_reversed_rows_and_swapped_cameras(sidecar):
    manifest = json.loads((sidecar / "manifest.json").read_text())
    assert set(manifest["checksums"]) == {"patches", "valid"}
    group = zarr.open_group(str(sidecar / "gaze.zarr"), mode="r+")
    patches, valid = group["patches"][:], group["valid"][:]
    group["patches"][0:12] = patches[0:12][::-1]  # episode 0 backwards: every row still a distribution
    assert any(p.startswith("patches: content differs from the checksum") for p in validate(sidecar))
    group["patches"][:] = patches[:, ::-1]  # the cameras swapped
    assert any(p.startswith("patches: content differs") for p in validate(sidecar))
    group["patches"][:] = patches
    group["valid"][0:12] = valid[0:12][::-1]
    assert any(p.startswith("valid: content differs") for p in validate(sidecar))
    group["valid"][:] = valid
    assert validate(sidecar) == []
    # Sidecars written before checksums still validate, and say they carry none.
    del manifest["checksums"]
    (sidecar / "manifest.json").write_text(json.dumps({**manifest, "spec_version": "1.1"}))
    assert validate(sidecar) == []
    assert "carries no checksums" in cli("validate", sidecar).stdout


def test_overwrite_never_deletes_through_a_symlinked_zarr(tiny_dataset_master, sparse, sidecar, tmp_path):
    elsewhere = tmp_path / "arrays.zarr"
    shutil.move(sidecar / "gaze.zarr", elsewhere)
    (sidecar / "gaze.zarr").symlink_to(elsewhere, target_is_directory=True)
    before = (sidecar / "manifest.json").read_text()
    args = [*sparse[2], "--output", sidecar, "--overwrite", "--no-progress"]
    line = one_line(cli("annotate", tiny_dataset_master, *args, expect=2))
    assert "is a symbolic link" in line and "nothing was changed" in line
    assert (sidecar / "manifest.json").read_text() == before  # the old sidecar is still whole
    assert validate(sidecar) == []


# --- metadata that lies, outputs in the wrong place: refused before any work ----------------------------


@pytest.mark.parametrize("delta", [-5, 5])
def test_a_wrong_total_frames_is_refused_before_any_work(tiny_dataset, delta):
    """Below the real count consolidation used to loop forever; above it, it left uninitialised rows."""
    edit_info(tiny_dataset, total_frames=N_TINY + delta)
    line = one_line(center(tiny_dataset, "--dry-run", expect=2))
    assert (
        f"info.json: total_frames is {N_TINY + delta}, but the 4 episodes of meta/episodes hold {N_TINY}"
        in line
    )
    assert not (tiny_dataset / "gaze").exists()


def test_an_fps_that_disagrees_with_the_timestamps_is_refused(tiny_dataset):
    edit_info(tiny_dataset, fps=20)  # the tiny dataset is recorded at 10
    line = one_line(center(tiny_dataset, "--dry-run", expect=2))
    assert (
        "fps is 20, but the timestamps of episode 0 in data/chunk-000/file-000.parquet are 10 frames" in line
    )


def test_an_output_inside_the_datasets_folders_is_refused(tiny_dataset, tmp_path):
    (tmp_path / "link").symlink_to(tiny_dataset / "data", target_is_directory=True)
    for out in (tiny_dataset / "data" / "chunk-000", tiny_dataset / "meta", tmp_path / "link" / "gaze"):
        line = one_line(center(tiny_dataset, "--output", out, "--dry-run", expect=2))
        assert "inside the dataset's" in line and "choose a folder outside data/, videos/, meta/" in line
    assert not (tmp_path / "link" / "gaze").exists()
    center(tiny_dataset, "--output", tiny_dataset / "gaze-elsewhere", "--dry-run")  # beside them: fine


def test_a_damaged_data_parquet_is_one_line_and_leaves_nothing(tiny_dataset):
    data = tiny_dataset / "data" / "chunk-000" / "file-000.parquet"
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])
    line = one_line(center(tiny_dataset, expect=2))
    assert "file-000.parquet cannot be read" in line and "the file is damaged" in line
    line = one_line(center(tiny_dataset, "--skip-errors", expect=2))
    assert "no episode could be annotated (4 failed" in line and "no sidecar was written" in line
    assert not (tiny_dataset / "gaze").exists()  # no .work/ left behind either


def test_a_source_that_finds_no_gaze_is_refused(tiny_dataset):
    """center with a vanishing sigma draws all-zero maps: every frame falls back to uniform."""
    line = one_line(center(tiny_dataset, "-o", "sigma=1e-30", expect=2))
    assert f"found no gaze for camera(s) {FRONT}, {WRIST} in any of the {N_TINY} annotated frames" in line
    assert not (tiny_dataset / "gaze").exists()


def test_fixations_auto_units_ignore_off_frame_rows(tiny_dataset, tmp_path):
    """A normalised table whose rows are mostly off-frame stays normalised (it was read as pixels, and
    every point landed on token 0)."""
    path = tmp_path / "fix.csv"
    path.write_text(
        "episode_index,frame_index,camera,x,y\n"
        f"0,3,{FRONT},0.75,0.25\n"
        f"0,4,{FRONT},1.3,0.5\n"
        f"0,5,{FRONT},-0.2,0.4\n"
        f"0,6,{FRONT},0.5,1.6\n"
    )
    reader = LeRobotReader.open(tiny_dataset)
    source = build_source("fixations", {"file": str(path)})
    source.prepare(reader, [FRONT])
    assert source.normalized_input
    assert "1 of 4 rows used" in source.notes()[0] and "3 outside the frame" in source.notes()[0]
    gaze = source.predict(EpisodeContext(reader, reader.episode(0)), reader.camera(FRONT))
    row, col = np.unravel_index(np.argmax(gaze.heatmaps[3]), gaze.heatmaps[3].shape)
    h, w = gaze.heatmaps[3].shape
    assert abs((col + 0.5) / w - 0.75) < 0.05 and abs((row + 0.5) / h - 0.25) < 0.05
    # A pixel table with lost-tracking (0, 0) rows is still pixels: its other rows are beyond 2.
    path.write_text(
        f"episode_index,frame_index,camera,x,y\n0,3,{FRONT},48,12\n0,4,{FRONT},30,20\n0,5,{FRONT},0,0\n"
    )
    source = build_source("fixations", {"file": str(path)})
    source.prepare(reader, [FRONT])
    assert not source.normalized_input


def test_feature_rows_with_nulls_or_the_wrong_length(tiny_dataset):
    state = pa.array([[1.0, 2.0, 3.0], None, [4.0, None, 6.0]], pa.list_(pa.float64()))
    table = pa.table({"episode_index": [2, 2, 2], "frame_index": [0, 1, 2], "observation.state": state})
    values = column(table, "observation.state[0]")
    assert values[:, 0].tolist()[0] == 1.0 and np.isnan(values[1, 0]) and values[2, 0] == 4.0
    short = pa.array([[1.0, 2.0, 3.0], [1.0, 2.0], [4.0, 5.0, 6.0]], pa.list_(pa.float64()))
    table = table.set_column(2, "observation.state", short)
    with pytest.raises(
        SourceConfigError, match="episode 2: feature 'observation.state' has 2 values at frame 1"
    ):
        column(table, "observation.state[0:3]", 3)


def test_an_output_at_the_datasets_own_root_is_refused(tiny_dataset, tmp_path):
    """Issue 35, item 14: the sidecar's files would land beside data/ and meta/."""
    before = sorted(p.name for p in tiny_dataset.iterdir())
    (tmp_path / "link").symlink_to(tiny_dataset, target_is_directory=True)
    for out in (tiny_dataset, tmp_path / "link", tiny_dataset / "meta" / ".."):
        for extra in ((), ("--overwrite",)):
            line = one_line(center(tiny_dataset, "--output", out, *extra, expect=2))
            assert f"--output {out}: the dataset's own root" in line and "nothing was written" in line
    assert sorted(p.name for p in tiny_dataset.iterdir()) == before


class _Runs:  # a pickle that would run a command when loaded without weights_only
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_refused_checkpoints_never_pass_on_torchs_weights_only_false_advice(tmp_path):
    """Issue 35, item 11: the GLC loader (and gaze-train's, through the same helper) says why a file was
    refused, never 'set weights_only to False' nor 'allowlist this global'."""
    import pickle

    import torch

    from gaze_prep.sources.glc.checkpoint import read_state_dict
    from gaze_train.checkpoint import load_training_state
    from gaze_train.errors import RunError

    malicious, garbage = tmp_path / "evil.pyth", tmp_path / "garbage.pyth"
    torch.save({"model_state": _Runs()}, malicious)
    garbage.write_bytes(pickle.dumps([1, 2]) + b"\x00not a checkpoint")
    for path in (malicious, garbage):
        with pytest.raises(SourceConfigError) as refused:
            read_state_dict(path)
        message = str(refused.value)
        assert "\n" not in message and "weights_only" not in message and "safe_globals" not in message
    with pytest.raises(SourceConfigError, match="system"):  # names what the file would have run
        read_state_dict(malicious)
    ckpt = tmp_path / "step-000001"
    ckpt.mkdir()
    shutil.copy(malicious, ckpt / "training_state.pt")
    with pytest.raises(RunError) as refused:
        load_training_state(ckpt)
    assert "weights_only" not in str(refused.value) and "system" in str(refused.value)


def test_a_name_is_a_plain_name_and_precision_is_glc_only(tiny_dataset):
    """Issue 35, item 11: `--name ../../x` wrote the sidecar outside DATASET/gaze/."""
    for name in ("../../x", "a/b", "..", ""):
        line = one_line(center(tiny_dataset, "--name", name, expect=2))
        assert f"--name {name!r}: a sidecar name is a plain folder name" in line
    assert not (tiny_dataset.parent / "x").exists() and not (tiny_dataset / "gaze").exists()
    line = one_line(center(tiny_dataset, "--precision", "int8", expect=2))
    assert line == "error: --precision int8: applies to --source glc only"


def test_each_source_shortcut_is_refused_with_another_source(tiny_dataset):
    """Session 9's probe: `--fixations F` with `--source center` said "source 'center' has no option
    'file'", naming an option the user never typed."""
    for flag, value, owner in (
        ("--fixations", "f.parquet", "fixations"),
        ("--checkpoint", "w.pyth", "glc"),
        ("--device", "cuda", "glc"),
    ):
        line = one_line(center(tiny_dataset, flag, value, "--dry-run", expect=2))
        assert line == f"error: {flag} {value}: applies to --source {owner} only"


def test_a_camera_named_twice_and_a_file_for_a_dataset_are_refused(tiny_dataset):
    line = one_line(center(tiny_dataset, "--cameras", f"{FRONT},{FRONT}", expect=2))
    assert line == f"error: --cameras names {FRONT} more than once"  # was a sidecar validate passed
    assert not (tiny_dataset / "gaze").exists()
    info = tiny_dataset / "meta" / "info.json"
    line = one_line(cli("annotate", info, "--source", "center", expect=2))
    assert line == f"error: {info}: is a file, not a dataset directory (the folder that holds meta/info.json)"


def test_file_outputs_and_devices_are_refused_before_any_work(tiny_dataset, tmp_path):
    """`view --out FOLDER`, `finetune-glc --out FOLDER|''|existing weights` and `--device nosuch|cuda`
    (no GPU here) were tracebacks, some after training; an existing `--out` was overwritten."""
    import torch

    center(tiny_dataset, "--heatmap-size", "16")
    sidecar = tiny_dataset / "gaze" / "center"
    line = one_line(cli("view", sidecar, "--out", tmp_path, expect=2))
    assert line == f"error: --out {str(tmp_path)!r}: names a folder, not the file to write"
    finetune = ["finetune-glc", tiny_dataset, "--labels", sidecar, "--config", "small", "--steps", "1"]
    assert "names a folder" in one_line(cli(*finetune, "--out", "", expect=2))
    weights = tmp_path / "mine.safetensors"
    weights.write_bytes(b"someone's weights")
    line = one_line(cli(*finetune, "--out", weights, expect=2))
    assert line == f"error: --out {weights}: exists; pass --resume to continue that run, or another --out"
    assert weights.read_bytes() == b"someone's weights"
    out = ["--out", tmp_path / "new.safetensors"]
    line = one_line(cli(*finetune, *out, "--device", "nosuch", expect=2))
    assert line == "error: --device 'nosuch': not a device; use cpu, cuda or cuda:N"
    if not torch.cuda.is_available():
        line = one_line(cli(*finetune, *out, "--device", "cuda", expect=2))
        assert line == "error: --device cuda: torch sees no CUDA GPU on this machine; use --device cpu"
    assert not list(tmp_path.glob("new.safetensors*")) and not list(tmp_path.glob(".*"))


def test_a_slurm_that_refuses_the_job_is_one_line_and_leaves_nothing(tiny_dataset, tmp_path, monkeypatch):
    """Session 9's probe: sbatch failing (no controller) was a CalledProcessError traceback, with .work/
    and .slurm/ left behind as if a job had been queued."""
    if shutil.which("sbatch") is None:
        pytest.skip("sbatch is not installed (make install installs Slurm)")
    monkeypatch.delenv("SLURM_CONF", raising=False)  # no cluster's config: sbatch refuses at once
    out = tmp_path / "sidecar"
    slurm = ["--executor", "slurm", "--executor-option", "partition=x", "--output", out]
    line = one_line(center(tiny_dataset, *slurm, expect=2))
    assert line == (
        f"error: {out}: sbatch refused the job (exit 1); check that Slurm answers here (sinfo) and the "
        "--executor-option values"
    )
    assert not out.exists()


def test_render_and_view_refuse_an_episode_the_sidecar_has_no_gaze_for(tiny_dataset, tmp_path):
    """Session 9's probe: both drew an episode left out of the sidecar (--episodes), with no gaze on it."""
    out = tmp_path / "partial"
    center(tiny_dataset, "--episodes", "0,2", "--output", out)
    expected = (
        f"error: {out}: episode 1 was not annotated here (it holds gaze for episodes 0,2); choose among "
        "those, or annotate again with that episode"
    )
    assert one_line(cli("render", out, "--episode", "1", "--dataset", tiny_dataset, expect=2)) == expected
    view = ["view", out, "--dataset", tiny_dataset, "--out", tmp_path / "v.rrd"]
    assert one_line(cli(*view, "--episodes", "0:2", expect=2)).startswith(f"error: {out}: episode 1 was")
    assert not (tmp_path / "v.rrd").exists() and not (out / "render").exists()
    assert "wrote" in cli(*view).stdout  # all: the episodes it holds gaze for


def test_a_dry_run_checks_the_executor_options_as_the_run_does(tiny_dataset):
    """Session 9's probe: `--dry-run` said "nothing written" for options the real run refuses."""
    cases = (
        (["--executor", "slurm"], "--executor slurm needs --executor-option partition=NAME"),
        (["--executor", "ray", "--executor-option", "foo=1"], "--executor-option foo: ray takes"),
        (["--executor-option", "partition=x"], "--executor-option: the local executor takes none"),
    )
    for args, message in cases:
        assert one_line(center(tiny_dataset, *args, "--dry-run", expect=2)).startswith(f"error: {message}")
