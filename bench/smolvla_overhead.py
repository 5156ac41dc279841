"""Cost of the gaze term on lerobot's SmolVLA: training step with lambda > 0 / lambda = 0, and memory.

One process, one model, the two arms alternated step by step, which one goes first swapping every round
(so contention and allocator state hit both alike). The lambda > 0 arm captures S at `--layer`, computes
the lean trainer's KL and backpropagates loss + 0.1 * KL; the lambda = 0 arm is SmolVLA's own forward
and backward. Memory: peak CUDA allocation per arm on a GPU; on CPU the bytes autograd saves for backward
per step (activation memory, the part the KL can add to).

    python bench/smolvla_overhead.py                     # tiny random SmolVLM, CPU
    python bench/smolvla_overhead.py --vlm DIR --device cuda --bf16 --batch 8
      (any local SmolVLM directory, e.g. SmolVLM2-500M's config + processor; random weights)
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

CAMERAS = ["observation.images.front", "observation.images.wrist"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vlm", type=Path, help="local SmolVLM directory (default: write a tiny one)")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--steps", type=int, default=10, help="timed steps per arm (after 2 warm-up rounds)")
    ap.add_argument("--layer", default="last", choices=["last", "penultimate", "expert"])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--num-vlm-layers", type=int, default=16)
    ap.add_argument("--flush-denormal", action="store_true", help="torch.set_flush_denormal(True) first")
    args = ap.parse_args()
    if args.flush_denormal:
        torch.set_flush_denormal(True)

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the tiny VLM is test support
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    from gaze_train.backbones.smolvla import SmolVLAAttention
    from gaze_train.kl import gaze_kl
    from tests.support.tiny_vlm import write_tiny_smolvlm

    tasks = ["pick up the red cube", "put the green cube in the bowl"]
    vlm = args.vlm or write_tiny_smolvlm(Path(tempfile.mkdtemp()) / "vlm", tasks)
    cfg = SmolVLAConfig(
        vlm_model_name=str(vlm),
        load_vlm_weights=False,
        train_expert_only=False,
        device=args.device,
        num_vlm_layers=args.num_vlm_layers,
    )
    cfg.input_features = {k: PolicyFeature(FeatureType.VISUAL, (3, 480, 640)) for k in CAMERAS}
    cfg.input_features["observation.state"] = PolicyFeature(FeatureType.STATE, (8,))
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    torch.manual_seed(0)
    policy = SmolVLAPolicy(cfg).to(args.device)
    if args.bf16:
        policy = policy.to(torch.bfloat16)
    adapter = SmolVLAAttention(policy, CAMERAS, args.layer)
    pre, _ = make_smolvla_pre_post_processors(cfg, dataset_stats=None)
    b = args.batch
    raw = {k: torch.rand(b, 3, 480, 640) for k in CAMERAS}
    raw |= {"observation.state": torch.randn(b, 8), "action": torch.randn(b, cfg.chunk_size, 7)}
    raw["task"] = [tasks[i % 2] for i in range(b)]
    batch = pre(raw)
    n = adapter.grid**2
    gaze = torch.softmax(torch.randn(b, len(CAMERAS), n), -1).to(args.device)
    valid = torch.ones(b, len(CAMERAS), dtype=torch.bool, device=args.device)
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-5)
    cuda = args.device.startswith("cuda")

    def phase(marks: list[float]) -> None:
        if cuda:
            torch.cuda.synchronize()
        marks.append(time.perf_counter())

    def step(lam: float) -> tuple[list[float], int]:
        saved = [0]

        def pack(t):
            saved[0] += t.numel() * t.element_size()
            return t

        if cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        marks = [time.perf_counter()]
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            if lam > 0:
                with adapter.capturing(batch):
                    loss, _ = policy.forward(batch)
                loss = loss + lam * gaze_kl(gaze, adapter.attention(), valid)
            else:
                adapter.capture.close()
                loss, _ = policy.forward(batch)
        phase(marks)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        phase(marks)
        opt.step()
        phase(marks)
        memory = torch.cuda.max_memory_allocated() if cuda else saved[0]
        return [b - a for a, b in itertools.pairwise(marks)], memory  # forward, backward, optimizer

    for _ in range(2):
        step(0.0), step(0.1)
    times: dict[float, list[list[float]]] = {0.0: [], 0.1: []}
    memory: dict[float, int] = {0.0: 0, 0.1: 0}
    for k in range(args.steps):
        for lam in (0.0, 0.1) if k % 2 == 0 else (0.1, 0.0):  # neither arm always runs first
            dt, mem = step(lam)
            times[lam].append(dt)
            memory[lam] = max(memory[lam], mem)

    def median(lam: float, part: int | None = None) -> float:
        return statistics.median(sum(t) if part is None else t[part] for t in times[lam])

    base, gz = median(0.0), median(0.1)
    kind = "peak CUDA memory" if cuda else "autograd-saved bytes"
    params = sum(p.numel() for p in policy.parameters())
    print(f"SmolVLA {params / 1e6:.1f} M parameters, batch {b}, 2 cameras, layer {args.layer}, {args.device}")
    # each round runs both arms back to back, so a round's ratio sees the same machine state twice
    rounds = sorted(sum(g) / sum(a) for a, g in zip(times[0.0], times[0.1], strict=True))
    print(f"step lambda=0: {base * 1e3:.1f} ms   lambda=0.1: {gz * 1e3:.1f} ms   ratio {gz / base:.3f}")
    print(
        f"  per round (both arms back to back): median ratio {statistics.median(rounds):.3f}, "
        f"range {rounds[0]:.3f}-{rounds[-1]:.3f} over {len(rounds)} rounds"
    )
    for part, name in enumerate(["forward", "backward", "optimizer"]):
        a, g = median(0.0, part), median(0.1, part)
        print(f"  {name:9s} lambda=0: {a * 1e3:8.1f} ms   lambda=0.1: {g * 1e3:8.1f} ms   ratio {g / a:.3f}")
    print(f"{kind}: lambda=0 {memory[0.0] / 2**20:.1f} MiB   lambda=0.1 {memory[0.1] / 2**20:.1f} MiB   "
          f"ratio {memory[0.1] / max(memory[0.0], 1):.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
