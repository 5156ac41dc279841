"""A `--device` checked before any work: torch's own refusals of a bad name or a missing GPU are
tracebacks, and they come late (after a dataset was read, a model built or a step trained)."""

from __future__ import annotations

from gaze_common.errors import GazeVlaError


def check_device(device: str, flag: str = "--device", error: type[GazeVlaError] = GazeVlaError) -> None:
    """Refuse, in one line naming `flag`, a device torch does not know or this machine does not have."""
    import torch

    try:
        parsed = torch.device(device)
    except (RuntimeError, ValueError):
        raise error(f"{flag} {device!r}: not a device; use cpu, cuda or cuda:N") from None
    if parsed.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise error(f"{flag} {device}: torch sees no CUDA GPU on this machine; use --device cpu")
        if parsed.index is not None and parsed.index >= count:
            raise error(f"{flag} {device}: this machine has {count} CUDA GPU(s) (cuda:0 to cuda:{count - 1})")
    elif parsed.type not in ("cpu", "mps", "xpu"):
        raise error(f"{flag} {device!r}: not a device gaze-vla runs on; use cpu or cuda")
