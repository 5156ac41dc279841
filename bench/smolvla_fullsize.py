"""Cost of the gaze term on SmolVLA at full size: SmolVLM2-500M's architecture, SmolVLA's defaults.

`bench/smolvla_overhead.py` run on a VLM directory written by `write_full_size_smolvlm` (SmolVLM2-500M's
published sizes, random weights, `load_vlm_weights=false`), with SmolVLA's default `num_vlm_layers=16` and
two 480 x 640 (4:3) cameras: step time and memory with lambda = 0.1 over lambda = 0, one process, one
model, the arms alternated step by step. Memory on CPU is the bytes autograd saves for backward per step
(the activation memory, the part the KL can add to; weights and optimizer state are the same in both
arms), peak CUDA allocation on a GPU.

    python bench/smolvla_fullsize.py                        # CPU, batch 1, 3 timed steps per arm
    python bench/smolvla_fullsize.py --device cuda --bf16 --batch 8 --steps 20
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parents[1]))  # tests.support: the tiny VLM

import smolvla_overhead  # noqa: E402  (the bench next to this file)

from tests.support.tiny_vlm import write_full_size_smolvlm  # noqa: E402

TASKS = ["pick up the red cube", "put the green cube in the bowl"]  # smolvla_overhead's tasks


def main() -> None:
    vlm = write_full_size_smolvlm(Path(tempfile.mkdtemp()) / "smolvlm2-500m", TASKS)
    defaults = ["--batch", "1", "--steps", "3"]
    sys.argv = [sys.argv[0], "--vlm", str(vlm), "--num-vlm-layers", "16", *defaults, *sys.argv[1:]]
    smolvla_overhead.main()


if __name__ == "__main__":
    main()
