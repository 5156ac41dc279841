"""GLC forward throughput: clips/s of the full network (70.2 M parameters, 8 x 256 x 256 clips).

    python bench/glc_throughput.py [--iters 3] [--batches 1,4]

CPU: fp32 under `torch.inference_mode`. CUDA (when a GPU is visible): bf16 autocast, plus fp32 for the
ratio, with peak memory per batch size. Random weights: speed does not depend on their values.
Each clip yields 8 frame maps, so frames/s = 8 x clips/s when every frame is predicted once.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from gaze_prep.sources.glc import GLC  # noqa: E402


def clips_per_second(model: GLC, batch: int, device: str, bf16: bool, iters: int) -> tuple[float, float]:
    x = torch.randn(batch, 3, 8, 256, 256, device=device)
    with torch.inference_mode(), torch.autocast(device.split(":")[0], dtype=torch.bfloat16, enabled=bf16):
        model(x)  # warm-up: kernels, allocator, cudnn autotuning
        if device.startswith("cuda"):
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        start = time.perf_counter()
        for _ in range(iters):
            model(x)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
    seconds = time.perf_counter() - start
    peak = torch.cuda.max_memory_allocated() / 2**30 if device.startswith("cuda") else float("nan")
    return batch * iters / seconds, peak


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--iters", type=int, default=3)
    parser.add_argument("--batches", default="1,4")
    parser.add_argument("--cuda-batches", default="1,8,32")
    args = parser.parse_args()
    model = GLC().eval()
    print(
        f"GLC: {sum(p.numel() for p in model.parameters()):,} parameters; torch {torch.__version__}; "
        f"{os.cpu_count()} CPUs, {torch.get_num_threads()} torch threads"
    )
    for batch in map(int, args.batches.split(",")):
        rate, _ = clips_per_second(model, batch, "cpu", False, args.iters)
        print(
            f"cpu  fp32  batch {batch:3d}: {rate:7.2f} clips/s  ({8 * rate:7.1f} frames/s, {1 / rate:.2f} s/clip)"
        )
    if torch.cuda.is_available():
        model = model.cuda()
        print(f"cuda: {torch.cuda.get_device_name()}")
        for batch in map(int, args.cuda_batches.split(",")):
            fp32, _ = clips_per_second(model, batch, "cuda", False, args.iters * 3)
            bf16, peak = clips_per_second(model, batch, "cuda", True, args.iters * 3)
            print(
                f"cuda bf16  batch {batch:3d}: {bf16:7.1f} clips/s ({8 * bf16:8.0f} frames/s), peak {peak:5.2f} GiB; "
                f"bf16 / fp32 = {bf16 / fp32:.2f}"
            )
    else:
        print("cuda: no GPU visible here; run this script on a GPU machine for the bf16 figures")


if __name__ == "__main__":
    main()
