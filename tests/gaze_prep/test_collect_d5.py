"""The paper's D.5 loop end to end on CPU: people's gaze recorded on some episodes, GLC fine-tuned on it,
the fine-tuned GLC's predictions as the prior on the others, a policy trained on that prior.

collect (a scripted participant in headless Chromium who looks at the moving square) -> annotate --source
fixations (GLC's labels, stored heatmaps) -> finetune-glc (the small architecture, from the tests' filled
weights, a few steps) -> annotate --source glc --checkpoint on held-out episodes -> gaze-train fit.
"""

from __future__ import annotations

import signal
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from tests.gaze_prep.chromium import chromium, require_chromium
from tests.gaze_prep.collect_page import Path2D, Server, play_clip, sign_in
from tests.support.datasets import TINY_CAMERAS, TINY_LENGTHS, square_center
from tests.support.prep import cli

pytestmark = pytest.mark.e2e

WATCHED, HELD_OUT = "0,1", "2,3"


def the_square(episode: int, camera: int, key: str) -> Path2D:
    """Where the tiny dataset's bright square is, per frame: what the participant looks at."""
    h, w = TINY_CAMERAS[key]
    first = sum(TINY_LENGTHS[:episode])

    def at(frame: int) -> tuple[float, float]:
        x, y = square_center(first + frame, (h, w), shift=7 * camera)
        return x / w, y / h

    return at


def test_collected_gaze_fine_tunes_glc_whose_prior_trains_a_policy(tiny_dataset: Path, tmp_path: Path):
    require_chromium()
    import torch

    from gaze_common.sidecar import GazeSidecar
    from gaze_prep.sources.glc.checkpoint import save_glc
    from gaze_prep.sources.glc.model import GLCConfig
    from gaze_train.trainer import fit
    from tests.support.glc import filled_glc
    from tests.support.train import tiny_fit

    cameras = list(TINY_CAMERAS)
    out = tmp_path / "collected"
    server = Server(tiny_dataset, out, episodes=WATCHED, cameras=",".join(cameras))
    try:
        with chromium() as driver:
            sign_in(driver, server.url, "p01")
            for episode in (0, 1):
                for c, key in enumerate(cameras):
                    play_clip(driver, the_square(episode, c, key), TINY_LENGTHS[episode])
            assert driver.execute_script("return window.gazeCollect.status") == "finished"
    except BaseException:
        server.proc.kill()
        raise
    assert server.stop(signal.SIGINT) == 0, "".join(server.output)
    table = out / "fixations.parquet"
    recorded = pq.read_table(table)
    assert set(recorded["episode_index"].to_pylist()) == {0, 1}
    assert set(recorded["camera"].to_pylist()) == set(cameras)

    # GLC's labels from the recording (stored at 32 x 32: what finetune-glc learns from)
    cli("annotate", tiny_dataset, "--source", "fixations", "--fixations", table, "-o", "units=normalized",
        "--heatmap-size", 32, "--window", 0, "--patch-grid", 4, "--no-progress")  # fmt: skip
    labels = tiny_dataset / "gaze" / "fixations"
    start = tmp_path / "glc-filled.safetensors"
    save_glc(filled_glc(GLCConfig.small()), start)
    tuned = tmp_path / "glc-tuned.safetensors"
    trained = cli("finetune-glc", tiny_dataset, "--labels", labels, "--checkpoint", start, "--out", tuned,
                  "--steps", 3, "--batch-size", 2, "--save-every", 3, "--no-progress").stdout  # fmt: skip
    assert "trained 3 steps" in trained and tuned.is_file(), trained
    from gaze_prep.sources.glc.checkpoint import load_glc

    before, after = load_glc(start).state_dict(), load_glc(tuned).state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)  # the fine-tuning moved the weights

    # the fine-tuned GLC's prior on the episodes nobody watched, then a policy trained on it
    cli("annotate", tiny_dataset, "--source", "glc", "--checkpoint", tuned, "--name", "glc-tuned",
        "--episodes", HELD_OUT, "--patch-grid", 4, "--window", 0, "--no-progress")  # fmt: skip
    prior = tiny_dataset / "gaze" / "glc-tuned"
    sidecar = GazeSidecar(prior)
    for episode in (2, 3):
        first = sum(TINY_LENGTHS[:episode])
        patches, valid = sidecar.rows(slice(first, first + TINY_LENGTHS[episode]))
        assert valid.all() and np.allclose(patches.sum(-1), 1, atol=1e-4)
    run = fit(tiny_fit(tiny_dataset, tmp_path / "run", str(prior), steps=4, log_every=2, eval_every=4,
                       save_every=4), progress=False)  # fmt: skip
    assert (Path(run) / "config.json").is_file()
