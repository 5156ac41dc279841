"""GLC's CPU batch shape, chosen by timing both on the job's own batches.

On the CPU a batch of clips can run in micro-batches of `GLC.cpu_micro_batch` clips (one) or whole, in
one pass. The output is the same (eval mode: each clip is computed on its own); the speed is not, and
which is faster depends on the CPU and on its load: micro-batches were 1.23x faster at batch 4 on a
quiet Xeon with AVX-512, 1.08x on a quiet EPYC, and 0.86x (the whole batch faster) on the same EPYC
with other jobs on its two cores (issue 34). So `-o batch_shape=auto` (the default) measures:

    batches 0, 1        untimed warm-up, one per shape (oneDNN primitives, allocator, thread pool)
    batches 2 .. 5      timed, shapes in the order A B B A (a drift in load falls on both alike)
    then                the shape with the lower median seconds per clip runs on
    every RECHECK       batches after batch 2, the four timed batches again (0: never), so that a
                        change of load during a long job is followed

Every timed batch is real work whose logits are kept, so measuring costs only the time the slower shape
takes on those few batches. `micro` or `whole` forces a shape and times nothing. Batches of at most
`cpu_micro_batch` clips have one shape only and neither count nor get timed; neither do GPUs (they run
the batch whole) or a compiled network (each shape would compile on its first call).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import torch

from gaze_prep.settings import GLCBatchShape
from gaze_prep.sources.glc.model import GLC

SHAPES = (GLCBatchShape.micro, GLCBatchShape.whole)
WARM_UP = SHAPES  # one untimed batch of each shape first
ORDER = (GLCBatchShape.micro, GLCBatchShape.whole, GLCBatchShape.whole, GLCBatchShape.micro)
# batches from one check's start to the next's: about 17 min at 10 s a batch of 4 full-size clips
RECHECK = 100

Forward = Callable[[torch.Tensor], torch.Tensor]


def fastest(seconds_per_clip: Mapping[GLCBatchShape, Sequence[float]]) -> GLCBatchShape:
    """The shape with the lowest median seconds per clip (a tie keeps the first listed)."""
    return min(seconds_per_clip, key=lambda shape: statistics.median(seconds_per_clip[shape]))


@dataclass
class Check:
    """One measurement: from which timed batch (counted over the batches that have a choice), the
    seconds per clip of each shape, and the shape kept."""

    first_batch: int
    seconds_per_clip: dict[str, list[float]]
    chosen: str


@dataclass
class BatchShapePicker:
    """Calls the network in the chosen batch shape, timing the shapes on schedule (module docstring).

    `model` is the GLC whose `cpu_micro_batch` is set before each call (0 runs the batch whole);
    `forward` is what to call (default: the model; the source passes its compiled wrapper with
    `compiled=True`); `clock` measures the calls."""

    model: GLC
    mode: GLCBatchShape = GLCBatchShape.auto
    forward: Forward | None = None
    compiled: bool = False
    recheck: int = RECHECK
    clock: Callable[[], float] = time.perf_counter
    micro: int = 0  # the model's micro-batch, read from it at construction
    chosen: GLCBatchShape = GLCBatchShape.micro
    checks: list[Check] = field(default_factory=list)
    batches: int = 0  # batches that had a choice of shape so far
    why_untimed: str = ""
    _timed: dict[GLCBatchShape, list[float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.micro = self.micro or max(1, self.model.cpu_micro_batch)
        device = next(self.model.parameters()).device
        if device.type != "cpu":  # GLC.forward splits CPU batches only
            self.chosen, self.why_untimed = GLCBatchShape.whole, f"{device.type}: the batch runs whole"
        elif self.mode is not GLCBatchShape.auto:
            self.chosen, self.why_untimed = self.mode, "forced"
        elif self.compiled:
            self.why_untimed = "compiled: each shape would compile on its first call"
        self.forward = self.forward or self.model

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if len(x) <= self.micro or self.why_untimed:
            return self._run(x, self.chosen)
        k = self.batches
        self.batches += 1
        if k < len(WARM_UP):
            return self._run(x, WARM_UP[k])
        j = k - len(WARM_UP)  # position in the current check cycle
        if self.recheck:
            j %= max(self.recheck, len(ORDER))
        if j >= len(ORDER):
            return self._run(x, self.chosen)
        shape = ORDER[j]
        start = self.clock()
        logits = self._run(x, shape)
        self._timed.setdefault(shape, []).append((self.clock() - start) / len(x))
        if j == len(ORDER) - 1:
            self.chosen = fastest({s: self._timed[s] for s in SHAPES})
            timed = {s.value: [round(t, 6) for t in self._timed[s]] for s in SHAPES}
            self.checks.append(Check(self.batches - len(ORDER), timed, self.chosen.value))
            self._timed = {}
        return logits

    def _run(self, x: torch.Tensor, shape: GLCBatchShape) -> torch.Tensor:
        self.model.cpu_micro_batch = self.micro if shape is GLCBatchShape.micro else 0
        assert self.forward is not None  # set in __post_init__
        return self.forward(x)

    def record(self) -> dict[str, Any]:
        """What the manifest's `runtime` says of this process: the mode, the shape running now, the
        checks (seconds per clip of each timed batch), and why nothing was timed where so."""
        out: dict[str, Any] = {
            "mode": self.mode.value,
            "chosen": self.chosen.value,
            "micro_batch": self.micro,
            "threads": torch.get_num_threads(),
            "checks": [asdict(c) for c in self.checks],
        }
        if self.why_untimed:
            out["untimed"] = self.why_untimed
        elif not self.checks:
            out["untimed"] = (
                f"fewer than {len(WARM_UP) + len(ORDER)} batches of more than {self.micro} clip(s)"
            )
        return out
