"""GLC throughput: the network against today's reference (and optionally the official code), the
precision options on real frames, and `annotate --source glc` against the model alone.

    python bench/glc_throughput.py [--repeats 3] [--batches 1,4] [--official DIR]
    python bench/glc_throughput.py --sections precision,annotate --dataset DIR

Every comparison is on the same filled weights (tests/support/glc.py: the project has no released
weights) and the same input, with the arms alternating within each repeat (the arm that goes first
rotates), so that load from other processes falls on all arms alike; each figure is the median over the
repeats with the range. Sections:

- network: the GLC network as it was at commit b8d8fd8 (tests/support/glc_reference.py) and today's,
  CPU fp32 under `torch.inference_mode`: max |difference| of the logits and the speed ratio per batch.
  `today` runs a CPU batch in micro-batches of one clip (`GLC.cpu_micro_batch`), `whole` is the same
  network with the batch in one pass (timed at batches above the micro-batch): the two shapes that
  `annotate -o batch_shape=auto` times on a job's first batches, and the line says which it would keep.
  Each arm's rate is also given against the machine's own: the network's FLOPs per clip (counted once
  with `torch.utils.flop_counter` on today's network, the same for every arm) over its seconds, as a
  fraction of the fp32 matmul rate measured in the same run on the same threads (`matmul`: 2048 x 2048
  GEMMs, an arm alternating with the others, so it sees the same load).
  `--official DIR` adds the official code (a checkout of github.com/BolinLai/GLC whose dependencies
  import: fvcore, iopath, simplejson, ipdb, fairscale), built with its own `build_model` from its
  `configs/Ego4d/MVIT_B_16x4_CONV.yaml` and loaded strictly with the same weights. `--compile` adds
  today's network under `torch.compile` (inductor; compiled in the untimed warm-up call).
- precision: fp32 / bf16 / int8 speed, and against fp32 the per-frame heatmap KL and top-1 peak
  agreement, on clips of real frames from `--dataset`.
- annotate: `gaze-prep annotate --source glc` on episodes of `--dataset` (a temporary copy), end to end,
  against the network alone on as many clips of the same size, timed before and after it.
- cuda (when a GPU is visible): bf16 and fp32 clips/s at `--cuda-batches`, peak memory.

Each clip yields 8 frame maps, so frames/s = 8 x clips/s when every frame is predicted once.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from gaze_prep.settings import GLCPrecision  # noqa: E402
from gaze_prep.sources.glc.checkpoint import save_glc  # noqa: E402
from gaze_prep.sources.glc.model import GLC, heatmaps_from_logits  # noqa: E402
from gaze_prep.sources.glc.precision import autocast, for_precision  # noqa: E402
from tests.support.glc import filled_glc, reference_glc  # noqa: E402

Net = Callable[[torch.Tensor], torch.Tensor]


def load() -> str:
    return "load average " + " / ".join(f"{v:.1f}" for v in os.getloadavg())


def interleaved(
    arms: dict[str, Callable[[], torch.Tensor]], repeats: int
) -> tuple[dict[str, torch.Tensor], dict[str, list[float]]]:
    """Each arm's output (from an untimed warm-up call: kernels, allocator, oneDNN primitives) and its
    seconds per call, the arms alternating and the first arm rotating every repeat."""
    outputs = {name: run() for name, run in arms.items()}
    names, times = list(arms), {name: [] for name in arms}
    for r in range(repeats):
        for name in names[r % len(names) :] + names[: r % len(names)]:
            start = time.perf_counter()
            arms[name]()
            times[name].append(time.perf_counter() - start)
    return outputs, times


def spread(seconds: list[float]) -> str:
    return f"{statistics.median(seconds):6.2f} s (range {min(seconds):.2f}-{max(seconds):.2f})"


def official_glc(repo: Path, model: GLC) -> Net:
    """The official network, built by its own code from its own config, with `model`'s weights."""
    import importlib.util
    import types

    sys.path.insert(0, str(repo))
    if importlib.util.find_spec("detectron2") is None:
        # Only the AVA detection head imports detectron2's ROIAlign; GLC_Gaze never builds it, and
        # detectron2 has no PyPI wheel, so a stand-in module lets the model file import.
        layers = types.ModuleType("detectron2.layers")
        layers.ROIAlign = None  # type: ignore[attr-defined]
        sys.modules["detectron2"] = types.ModuleType("detectron2")
        sys.modules["detectron2.layers"] = layers
    from slowfast.config.defaults import get_cfg  # type: ignore[import-not-found]
    from slowfast.models import build_model  # type: ignore[import-not-found]

    cfg = get_cfg()
    cfg.merge_from_file(str(repo / "configs" / "Ego4d" / "MVIT_B_16x4_CONV.yaml"))
    cfg.NUM_GPUS = 0
    official = build_model(cfg)
    official.load_state_dict(model.state_dict(), strict=True)
    official.eval()
    return lambda x: official([x])


def whole_batch(model: GLC) -> Net:
    """Today's network without its CPU micro-batching: the batch in one pass."""

    def run(x: torch.Tensor) -> torch.Tensor:
        micro, model.cpu_micro_batch = model.cpu_micro_batch, 0
        try:
            return model(x)
        finally:
            model.cpu_micro_batch = micro

    return run


def gflop_per_clip(model: GLC) -> float:
    """The network's floating-point operations on one clip (a multiply-add counts 2), in GFLOP."""
    from torch.utils.flop_counter import FlopCounterMode

    c = model.config
    x = torch.randn(1, 3, c.frames, c.size, c.size)
    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        model(x)
    return counter.get_total_flops() / 1e9


MATMUL_N, MATMUL_CALLS = 2048, 8  # 8 GEMMs of 2048^3: 137 GFLOP, about 1 s at the peak seen here


def matmul_arm() -> tuple[Callable[[], torch.Tensor], float]:
    """An fp32 GEMM arm on torch's threads and the GFLOP one call of it does."""
    g = torch.Generator().manual_seed(0)
    a, b = (torch.randn(MATMUL_N, MATMUL_N, generator=g) for _ in range(2))
    out = torch.empty(MATMUL_N, MATMUL_N)

    def run() -> torch.Tensor:
        for _ in range(MATMUL_CALLS):
            torch.mm(a, b, out=out)
        return out

    return run, 2 * MATMUL_N**3 * MATMUL_CALLS / 1e9


def network(args: argparse.Namespace, model: GLC) -> None:
    from gaze_prep.settings import GLCBatchShape
    from gaze_prep.sources.glc.batch_shape import fastest

    arms: dict[str, Net] = {"b8d8fd8": reference_glc(model), "today": model, "whole": whole_batch(model)}
    if args.official:
        arms["official"] = official_glc(Path(args.official), model)
    if args.compile:  # compiled during its untimed warm-up call, per batch shape
        arms["compiled"] = torch.compile(model)
    gflop = gflop_per_clip(model)
    matmul, matmul_gflop = matmul_arm()
    c = model.config
    print(f"today's network runs CPU batches in micro-batches of {model.cpu_micro_batch} clip(s); "
          "'whole' is the same network with the batch in one pass; "
          f"{gflop:.1f} GFLOP per {c.frames} x {c.size} x {c.size} clip (torch.utils.flop_counter)")  # fmt: skip
    for batch in args.batch_list:
        x = torch.randn(batch, 3, 8, 256, 256, generator=torch.Generator().manual_seed(batch))
        start = time.perf_counter()
        timed = {name: net for name, net in arms.items() if name != "whole" or batch > model.cpu_micro_batch}
        with torch.inference_mode():
            calls: dict[str, Callable[[], torch.Tensor]] = {
                name: lambda net=net, x=x: net(x) for name, net in timed.items()
            }
            logits, times = interleaved({**calls, "matmul": matmul}, args.repeats)
        warm = time.perf_counter() - start - sum(sum(t) for t in times.values())
        peak = matmul_gflop / statistics.median(times.pop("matmul"))
        print(
            f"batch {batch} ({args.repeats} repeats, {load()}; warm-up calls {warm:.0f} s, compiling included):"
        )
        print(f"  fp32 matmul {peak:6.1f} GFLOP/s on {torch.get_num_threads()} threads (median)")
        for name, seconds in times.items():
            diff = (logits[name] - logits["today"]).abs().max().item()
            ratio = statistics.median(seconds) / statistics.median(times["today"])
            rate = gflop * batch / statistics.median(seconds)
            print(
                f"  {name:9s} {spread(seconds)} per forward, {8 * batch / statistics.median(seconds):5.2f} "
                f"frames/s, {rate:5.1f} GFLOP/s = {rate / peak:.2f} of the matmul peak; "
                f"today is {ratio:.2f}x faster; max |logits - today's| {diff:.1e}"
            )
        if "whole" in times:
            keep = fastest({GLCBatchShape.micro: times["today"], GLCBatchShape.whole: times["whole"]})
            print(f"  annotate -o batch_shape=auto would keep {keep} here (the lower median)")


def real_clips(dataset: Path, clips: int, size: int) -> torch.Tensor:
    """`clips` normalised clips of real frames, one per episode in turn, at the official 30 fps stride."""
    from gaze_common.lerobot_io import LeRobotReader
    from gaze_prep.sources.glc.dense import MEAN, STD, preprocess, sample_step

    reader = LeRobotReader.open(dataset)
    camera = reader.cameras[0].key
    step = sample_step(reader.fps, 64 / 30, 8)
    out = []
    for c in range(clips):
        episode = reader.episode(c % len(reader.episodes))
        start = (c // len(reader.episodes)) * 8 * step + 40  # past the first second
        decoded: list[np.ndarray] = []
        for batch in reader.iter_frames(episode, camera, 16):  # decode only as far as the clip reaches
            decoded.append(batch)
            if sum(len(b) for b in decoded) >= start + 8 * step:
                break
        frames = np.concatenate(decoded)[start : start + 8 * step : step]
        out.append(preprocess(frames, size).float().permute(1, 0, 2, 3))
    return (torch.stack(out) - MEAN * 255) / (STD * 255)


def precision(args: argparse.Namespace, model: GLC) -> None:
    x = real_clips(Path(args.dataset), args.precision_clips, model.config.size)
    nets = {p: for_precision(model, p) for p in GLCPrecision}
    cpu = torch.device("cpu")

    def run(p: GLCPrecision) -> torch.Tensor:
        with torch.inference_mode(), autocast(cpu, p):
            return heatmaps_from_logits(nets[p](x))

    outputs, times = interleaved({p.value: lambda p=p: run(p) for p in GLCPrecision}, args.repeats)
    maps = {p: outputs[p.value] for p in GLCPrecision}
    ref = maps[GLCPrecision.fp32].flatten(2)
    print(
        f"precision: {len(x)} real clips ({len(x) * 8} frame maps) of {args.dataset}, batch {len(x)} ({load()}):"
    )
    for p in GLCPrecision:
        m = maps[p].flatten(2)
        kl = (ref * (ref.clamp_min(1e-12).log() - m.clamp_min(1e-12).log())).sum(-1)
        agree = (m.argmax(-1) == ref.argmax(-1)).float().mean().item()
        ratio = statistics.median(times["fp32"]) / statistics.median(times[p.value])
        print(
            f"  {p.value:5s} {spread(times[p.value])} per forward ({ratio:.2f}x fp32's speed); "
            f"KL(fp32 || {p.value}) mean {kl.mean():.2e} max {kl.max():.2e} nats; "
            f"top-1 peak = fp32's on {agree:.1%} of frames"
        )


def annotate(args: argparse.Namespace, model: GLC) -> None:
    from gaze_common.lerobot_io import LeRobotReader
    from gaze_prep.sources.glc.dense import clip_plan, sample_step

    reader = LeRobotReader.open(Path(args.dataset))
    eps = [int(e) for e in args.episodes.split(",")]
    step = sample_step(reader.fps, 64 / 30, 8)
    frames = sum(reader.episode(e).length for e in eps) * len(reader.cameras)
    clips = sum(len(clip_plan(reader.episode(e).length, step)) for e in eps) * len(reader.cameras)
    batch = args.annotate_batch
    x = torch.randn(batch, 3, 8, 256, 256)

    def model_only() -> float:  # clips/s of the network alone over a few batches (warm already)
        with torch.inference_mode():
            start = time.perf_counter()
            for _ in range(args.model_batches):
                heatmaps_from_logits(model(x))
        return args.model_batches * batch / (time.perf_counter() - start)

    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "data"
        shutil.copytree(args.dataset, data)
        weights = Path(tmp) / "glc.safetensors"
        save_glc(model, weights)
        with torch.inference_mode():
            model(x)  # warm-up
        before = model_only()
        command = [sys.executable, "-m", "gaze_prep.cli", "annotate", str(data), "--source", "glc",
                   "--checkpoint", str(weights), "--episodes", args.episodes, "--no-progress",
                   "-o", f"batch_size={batch}"]  # fmt: skip
        start = time.perf_counter()
        done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, check=False)
        wall = time.perf_counter() - start
        after = model_only()
    if done.returncode:
        raise SystemExit(f"annotate failed:\n{done.stdout}\n{done.stderr}")
    said = next(line for line in done.stdout.splitlines() if line.startswith("annotated"))
    rate = statistics.median([before, after])
    print(
        f"annotate: episodes {args.episodes} of {args.dataset}: {frames} frames, {clips} clips at batch {batch} ({load()}):"
    )
    print(
        f"  annotate end to end: {wall:.1f} s wall, {frames / wall:.2f} frames/s, {clips / wall:.3f} clips/s; it says: {said}"
    )
    print(
        f"  model alone: {before:.3f} clips/s before, {after:.3f} after ({8 * rate:.2f} frames/s); "
        f"annotate / model = {clips / wall / rate:.2f} on clips; {frames} frames need {clips} clips "
        f"({frames / (8 * clips):.0%} of their maps inside the episodes: the rest is the tiling's padding)"
    )


def cuda(args: argparse.Namespace, model: GLC) -> None:
    if not torch.cuda.is_available():
        print("cuda: no GPU visible here; run this script on a GPU machine for the bf16 figures")
        return
    model = model.cuda()
    device = torch.device("cuda")
    print(f"cuda: {torch.cuda.get_device_name()}")
    for batch in map(int, args.cuda_batches.split(",")):
        x = torch.randn(batch, 3, 8, 256, 256, device=device)
        rates = {}
        for p in (GLCPrecision.fp32, GLCPrecision.bf16):
            with torch.inference_mode(), autocast(device, p):
                model(x)
                torch.cuda.synchronize()
                torch.cuda.reset_peak_memory_stats()
                start = time.perf_counter()
                for _ in range(args.repeats * 3):
                    model(x)
                torch.cuda.synchronize()
            rates[p] = batch * args.repeats * 3 / (time.perf_counter() - start)
        peak = torch.cuda.max_memory_allocated() / 2**30
        print(
            f"cuda bf16 batch {batch:3d}: {rates[GLCPrecision.bf16]:7.1f} clips/s "
            f"({8 * rates[GLCPrecision.bf16]:8.0f} frames/s), peak {peak:5.2f} GiB; "
            f"bf16 / fp32 = {rates[GLCPrecision.bf16] / rates[GLCPrecision.fp32]:.2f}"
        )


SECTIONS = {"network": network, "precision": precision, "annotate": annotate, "cuda": cuda}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sections", default="network,cuda", help=f"comma-separated: {', '.join(SECTIONS)}")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batches", default="1,4")
    parser.add_argument("--official", help="a checkout of the official GLC repository to compare with")
    parser.add_argument(
        "--compile", action="store_true", help="network: add today's network under torch.compile"
    )
    parser.add_argument("--dataset", default=str(ROOT.parent / "shared/datasets/lingzu-teleop-5ep"))
    parser.add_argument("--precision-clips", type=int, default=4)
    parser.add_argument(
        "--episodes",
        default="0,1,2,3,4",
        help="annotate: the episodes to annotate (default: all 5 of the shared dataset, 14 min on 2 cores; "
        "on one or two the fixed process start weighs on the ratio)",
    )
    parser.add_argument("--annotate-batch", type=int, default=4)
    parser.add_argument(
        "--model-batches",
        type=int,
        default=3,
        help="annotate: batches timed for the model alone, before and after (one batch moved by 20 %%)",
    )
    parser.add_argument("--cuda-batches", default="1,8,32")
    args = parser.parse_args()
    args.batch_list = [int(b) for b in args.batches.split(",")]
    model = filled_glc()
    print(
        f"GLC: {sum(p.numel() for p in model.parameters()):,} parameters, filled weights (seed 0); "
        f"torch {torch.__version__}; {os.cpu_count()} CPUs, {torch.get_num_threads()} torch threads; {load()}"
    )
    for name in args.sections.split(","):
        SECTIONS[name](args, model)


if __name__ == "__main__":
    main()
