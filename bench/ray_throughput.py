"""`annotate --executor ray` versus datatrove's local pool on the same workers, measured in one run.

    python bench/ray_throughput.py [--copies 4] [--workers 2] [--source saliency] [--rounds 2]

One local Ray instance with `--workers` CPUs is started first and serves every Ray run (a cluster is
started once and runs many jobs; its start-up time is printed on its own). Then the same job (the shared
real dataset, lingzu-teleop-5ep, concatenated `--copies` times with lerobot's `aggregate_datasets`, as
in prep_throughput.py) runs `--rounds` times on each executor, alternating local/ray then ray/local so
that drift in the machine's load falls on both. Each run writes a fresh sidecar and is timed from launch
to the consolidated, validated sidecar; the arrays of every run are checked equal to the first.
Throughput is frames / wall-clock; the ratio printed is ray / local over the summed times.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from gaze_common.hub import stay_offline  # noqa: E402

stay_offline()
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import numpy as np  # noqa: E402
import zarr  # noqa: E402
from prep_throughput import build_dataset  # noqa: E402

from gaze_prep.executors import start_local_ray  # noqa: E402
from gaze_prep.plan import plan  # noqa: E402
from gaze_prep.runner import run_job  # noqa: E402
from gaze_prep.settings import AnnotateSettings  # noqa: E402


def patches(sidecar: Path) -> np.ndarray:
    return zarr.open_group(str(sidecar / "gaze.zarr"), mode="r")["patches"][:]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--copies", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--source", default="saliency")
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args()
    import ray

    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        root = build_dataset(args.copies, workdir)
        start = time.perf_counter()
        start_local_ray(ray, args.workers, attempts=4)  # as `annotate --executor ray` starts one
        cluster_s = time.perf_counter() - start
        seconds: dict[str, float] = {"local": 0.0, "ray": 0.0}
        reference = None
        order = []
        for r in range(args.rounds):
            order += ["local", "ray"] if r % 2 == 0 else ["ray", "local"]
        frames = 0
        for n, executor in enumerate(order):
            out = workdir / f"run{n}-{executor}"
            job = plan(AnnotateSettings(dataset=root, source=args.source, output=out))
            start = time.perf_counter()
            summary = run_job(job, executor=executor, workers=args.workers, progress=False)
            elapsed = time.perf_counter() - start
            seconds[executor] += elapsed
            frames = summary.frames
            got = patches(out)
            if reference is None:
                reference = got
            elif not np.array_equal(got, reference):
                raise SystemExit(f"run {n} ({executor}) wrote other arrays than run 0")
            print(f"run {n}: {executor:<5} {elapsed:7.1f} s  {frames / elapsed:7,.0f} frames/s", flush=True)
        ray.shutdown()
    per_executor = args.rounds * frames
    local_fps, ray_fps = per_executor / seconds["local"], per_executor / seconds["ray"]
    print(
        f"dataset: {args.copies} x lingzu-teleop-5ep, {frames} frames; source {args.source}; "
        f"{args.workers} workers; {os.cpu_count()} CPUs; os.getloadavg() at the end {os.getloadavg()[0]:.1f}"
    )
    print(f"local Ray instance start-up ({args.workers} CPUs): {cluster_s:.1f} s (once, not in the ratio)")
    print(f"local pool:        {local_fps:7,.0f} frames/s")
    print(f"ray executor:      {ray_fps:7,.0f} frames/s")
    print(f"ratio ray / local = {ray_fps / local_fps:.2f}  (target >= 0.9); all runs' arrays identical")


if __name__ == "__main__":
    main()
