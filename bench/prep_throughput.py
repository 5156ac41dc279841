"""Is `gaze-prep annotate` decode-bound? Frames/s of the whole job versus decoding alone, in one run.

    python bench/prep_throughput.py [--copies 4] [--workers 2] [--source saliency]

The benchmark dataset is the shared real dataset (lingzu-teleop-5ep, 640x480 MPEG-4) concatenated
`--copies` times with lerobot's own `aggregate_datasets`, so fixed costs (worker start-up, consolidation)
weigh as they would on a real job rather than dominating a 2,000-frame toy. Both measurements run the
same way: datatrove's local executor, `--workers` processes, contiguous episode shards, wall-clock from
launch to the last frame. Decode-only decodes every frame at full resolution in RGB (what
`LeRobotDataset` delivers) and does nothing else; saliency asks the decoder for 64-pixel frames, so the
same decode at that size is printed too, as the stricter bound. Also printed for context: `LeRobotDataset[i]`
random access, the way a naive pipeline would read frames.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

from gaze_common.hub import stay_offline  # noqa: E402

stay_offline()
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from datatrove.pipeline.base import PipelineStep  # noqa: E402

from gaze_common.lerobot_io import LeRobotReader  # noqa: E402
from gaze_prep.executors import make_executor, quiet_datatrove  # noqa: E402
from gaze_prep.plan import plan  # noqa: E402
from gaze_prep.runner import run_job  # noqa: E402
from gaze_prep.settings import AnnotateSettings  # noqa: E402
from gaze_prep.steps import shard_episodes  # noqa: E402

SHARED = ROOT.parent / "shared" / "datasets" / "lingzu-teleop-5ep"


class DecodeOnly(PipelineStep):
    """The decode half of annotate: same reader, same shards, frames dropped."""

    name = "decode only"

    def __init__(self, reader_dict: dict, episodes: list[int], size: tuple[int, int] | None):
        super().__init__()
        self.reader_dict, self.episodes, self.size = reader_dict, episodes, size

    def run(self, data=None, rank: int = 0, world_size: int = 1):
        reader = LeRobotReader.from_dict(self.reader_dict)
        for index in shard_episodes(self.episodes, rank, world_size):
            ep = reader.episode(index)
            for key in (c.key for c in reader.cameras):
                for _ in reader.iter_frames(ep, key, size=self.size):
                    pass


def build_dataset(copies: int, workdir: Path) -> Path:
    from lerobot.datasets.aggregate import aggregate_datasets

    roots = []
    for i in range(copies):
        root = workdir / f"part{i}"
        shutil.copytree(SHARED, root)
        roots.append(root)
    out = workdir / "bench"
    aggregate_datasets([f"local/part{i}" for i in range(copies)], "local/bench", roots=roots, aggr_root=out)
    return out


def decode_only(
    reader: LeRobotReader, workers: int, logdir: Path, size: tuple[int, int] | None = None
) -> float:
    episodes = [e.index for e in reader.episodes]
    tasks = max(1, min(len(episodes), workers * 4))
    executor = make_executor("local", [DecodeOnly(reader.to_dict(), episodes, size)], tasks, workers, logdir)
    quiet_datatrove()
    start = time.perf_counter()
    executor.run()
    return reader.total_frames / (time.perf_counter() - start)


def random_access(root: Path, n: int = 200) -> float:
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/bench", root=root, video_backend="pyav")
    idx = np.random.default_rng(0).choice(len(ds), n, replace=False)
    start = time.perf_counter()
    for i in idx:
        ds[int(i)]
    return n / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--copies", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--source", default="saliency")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        root = build_dataset(args.copies, workdir)
        reader = LeRobotReader.open(root)
        print(
            f"dataset: {args.copies} x lingzu-teleop-5ep = {len(reader.episodes)} episodes, "
            f"{reader.total_frames} frames of 640x480; {args.workers} workers; {os.cpu_count()} CPUs"
        )
        decode_only(reader, args.workers, workdir / "warmup")  # page cache and codec warm-up for both runs
        decode_fps = decode_only(reader, args.workers, workdir / "decode-log")
        small_fps = decode_only(reader, args.workers, workdir / "decode-small-log", size=(48, 64))
        job = plan(AnnotateSettings(dataset=root, source=args.source))
        start = time.perf_counter()
        summary = run_job(job, workers=args.workers, progress=False)
        annotate_fps = summary.frames / (time.perf_counter() - start)
        ra_fps = random_access(root)
    print(f"decode only (full-res RGB, sequential):     {decode_fps:8,.0f} frames/s")
    print(f"decode only at 64x48 (what saliency reads): {small_fps:8,.0f} frames/s")
    print(f"annotate --source {args.source:<10} (whole job): {annotate_fps:8,.0f} frames/s")
    print(f"LeRobotDataset[i] random access (1 process): {ra_fps:8,.0f} frames/s")
    print(f"ratio annotate / decode-only = {annotate_fps / decode_fps:.2f}  (target >= 0.8)")
    print(f"ratio annotate / decode-only at the source's size = {annotate_fps / small_fps:.2f}")


if __name__ == "__main__":
    main()
