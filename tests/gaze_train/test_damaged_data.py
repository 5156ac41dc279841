"""`gaze-train fit` on a dataset whose data parquet is damaged: one line naming that file, before the run
writes anything (it was found mid-run and blamed on the episode's videos, leaving a run without checkpoint
that `--resume` could not help)."""

from __future__ import annotations

import json

from tests.support.train import TINY_GRID, one_line, train_cli


def test_fit_refuses_a_damaged_data_file_before_writing_the_run(tiny_dataset, tmp_path):
    data = sorted((tiny_dataset / "data").rglob("*.parquet"))[0]
    data.write_bytes(data.read_bytes()[:200])  # truncated: no Parquet footer
    config = tmp_path / "tiny.json"
    policy = {"grid": TINY_GRID, "patch_px": 4, "dim": 32, "depth": 1, "heads": 2, "chunk": 4}
    config.write_text(json.dumps({"batch_size": 4, "val_episodes": 1, "policy": policy}))
    out = tmp_path / "run"
    args = ["fit", tiny_dataset, "--gaze", "none", "--config", config, "--steps", 2, "--output", out]
    line = one_line(train_cli(*args, "--no-progress", expect=2))
    assert f"data file {data} cannot be read" in line and "videos" not in line, line
    assert not out.exists()
