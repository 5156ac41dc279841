"""Run directories and checkpoints.

    RUN_DIR/config.json                     the resolved FitConfig (what `--resume` and `eval` read)
    RUN_DIR/metrics.jsonl                   one JSON line per logged step and split (for `report`)
    RUN_DIR/logs/                           TensorBoard event files
    RUN_DIR/checkpoints/step-000500/        model.safetensors, policy.json, training_state.pt
    RUN_DIR/checkpoints/last                the name of the newest complete checkpoint

Weights are safetensors; the optimizer/scheduler/RNG state is a torch file of tensors and numbers only,
loaded with `weights_only=True`. A checkpoint is written to a temporary folder and renamed, so `last`
never names a half-written one. `checksums.json` holds the sha256 of every file of the checkpoint;
loading verifies it (bit rot, a truncated copy) and refuses weights that are not finite, so a damaged
checkpoint is one line, never a NaN policy evaluated as if it were trained.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from gaze_common.errors import load_refusal
from gaze_common.io import atomic_path, sha256_file, write_text_atomic
from gaze_common.output import describe_os_error, exclusive_dir, output_errors
from gaze_train.config import FitConfig, PolicyConfig
from gaze_train.errors import ConfigError, RunError
from gaze_train.model.policy import GazePolicy

if TYPE_CHECKING:
    from gaze_train.backbones.base import TrainablePolicy

CONFIG = "config.json"
CHECKPOINTS = "checkpoints"
LAST = "last"
WEIGHTS = "model.safetensors"
POLICY = "policy.json"
STATE = "training_state.pt"
CHECKSUMS = "checksums.json"
METRICS = "metrics.jsonl"
# What a run directory holds (the files above, TensorBoard's logs/, wandb's, `eval`'s results and
# `overlap`'s summaries): `fit --overwrite` replaces a directory only when it holds nothing else.
RUN_ENTRIES = {CONFIG, METRICS, CHECKPOINTS, "logs", "wandb", "eval"}
RESUME_HINT = "rerun with --resume to continue from the last checkpoint"


def checkpoint_name(step: int) -> str:
    return f"step-{step:06d}"


def save_checkpoint(run: Path, step: int, policy: GazePolicy, state: dict, keep: int) -> Path:
    root = run / CHECKPOINTS
    final = root / checkpoint_name(step)
    for stale in root.glob(".step-*.tmp-*"):  # staged by a process killed mid-write (one writer per run)
        shutil.rmtree(stale, ignore_errors=True)
    with atomic_path(final) as tmp:
        tmp.mkdir(parents=True)
        weights = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
        try:
            save_file(weights, tmp / WEIGHTS)
        except SafetensorError as exc:  # its own type for an I/O error such as a full disk
            raise RunError(f"{final}: cannot write {WEIGHTS} ({exc}); free space and {RESUME_HINT}")
        (tmp / POLICY).write_text(json.dumps(policy.cfg.to_dict(), indent=2) + "\n")
        try:
            torch.save(state, tmp / STATE)
        except RuntimeError as exc:  # torch's zip writer says "failed writing file" for a full disk
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise RunError(f"{final}: cannot write {STATE} ({first}); free space and {RESUME_HINT}")
        sums = {name: sha256_file(tmp / name) for name in (WEIGHTS, POLICY, STATE)}
        (tmp / CHECKSUMS).write_text(json.dumps(sums, indent=2) + "\n")
        shutil.rmtree(final, ignore_errors=True)  # a directory is replaced only once it is gone
    write_text_atomic(root / LAST, final.name + "\n")
    for old in sorted(root.glob("step-*"))[:-keep] if keep > 0 else []:
        shutil.rmtree(old, ignore_errors=True)
    return final


def last_checkpoint(run: Path) -> Path | None:
    pointer = run / CHECKPOINTS / LAST
    if not pointer.is_file():
        return None
    path = run / CHECKPOINTS / pointer.read_text().strip()
    if not path.resolve().is_relative_to((run / CHECKPOINTS).resolve()) or not (path / WEIGHTS).is_file():
        raise RunError(f"{pointer}: names {path.name}, which is not a complete checkpoint of this run")
    return path


def resolve_checkpoint(path: str | Path) -> Path:
    """A run directory (its last checkpoint) or a checkpoint directory -> the checkpoint directory."""
    path = Path(path)
    if (path / WEIGHTS).is_file():
        return path
    if (path / CONFIG).is_file():
        last = last_checkpoint(path)
        if last is None:
            kept = sorted(p.name for p in (path / CHECKPOINTS).glob("step-*") if (p / WEIGHTS).is_file())
            if kept:  # the pointer to the last one is gone: say which file, and where the checkpoints are
                raise RunError(
                    f"{path}: {CHECKPOINTS}/last is missing, though {', '.join(kept)} are there; "
                    f"pass a checkpoint directory, e.g. {path / CHECKPOINTS / kept[-1]}"
                )
            raise RunError(f"{path}: this run has no checkpoint yet")
        return last
    raise RunError(f"{path}: neither a run directory (no {CONFIG}) nor a checkpoint (no {WEIGHTS})")


def load_policy(path: str | Path, device: str | torch.device = "cpu") -> GazePolicy:
    ckpt = resolve_checkpoint(path)
    verify_checksum(ckpt, POLICY)  # an edited policy.json would build another policy than was trained
    try:
        cfg = PolicyConfig.from_dict(json.loads((ckpt / POLICY).read_text()), str(ckpt / POLICY))
    except (FileNotFoundError, json.JSONDecodeError, ConfigError) as exc:
        raise RunError(f"{ckpt / POLICY}: cannot read the policy config ({exc})")
    from gaze_train.backbones.loader import backbone_module

    policy = backbone_module(cfg.backbone).build_policy(cfg)
    load_weights(policy, ckpt, f"the policy in {POLICY}")
    return policy.to(device).eval()


def load_weights(policy: TrainablePolicy | torch.nn.Module, ckpt: Path, what: str) -> None:
    """`ckpt`'s weights into `policy`, all of them; refused in one line when they do not fit."""
    try:
        policy.load_state_dict(read_weights(ckpt), strict=True)
    except RuntimeError as exc:  # keys or shapes of another architecture (or another gaze-vla version)
        first = str(exc).strip().splitlines()[1:2] or [str(exc)]
        raise RunError(f"{ckpt / WEIGHTS}: weights do not fit {what} ({first[0].strip()})")


def read_weights(ckpt: Path) -> dict[str, torch.Tensor]:
    """The checkpoint's weights, checked: checksum (when recorded), readable, finite."""
    verify_checksum(ckpt, WEIGHTS)
    try:
        tensors = load_file(ckpt / WEIGHTS)
    except Exception as exc:  # safetensors raises its own error type (and OSError) for broken files
        raise RunError(f"{ckpt / WEIGHTS}: not a readable safetensors file ({exc}); use another checkpoint")
    for name, value in tensors.items():
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise RunError(
                f"{ckpt / WEIGHTS}: weight {name} holds NaN or infinite values; this checkpoint cannot "
                "be used (resume from or evaluate an earlier one)"
            )
    return tensors


def load_training_state(ckpt: Path) -> dict:
    verify_checksum(ckpt, STATE)
    try:
        return torch.load(ckpt / STATE, map_location="cpu", weights_only=True)
    except Exception as exc:  # a truncated or foreign file: torch raises several types
        # torch's own text spans lines and advises weights_only=False: never passed on
        raise RunError(
            f"{ckpt / STATE}: cannot read the training state ({type(exc).__name__}); {load_refusal(exc)}"
        )


def verify_checksum(ckpt: Path, name: str) -> None:
    """Compare a file with the sha256 recorded when the checkpoint was written. Checkpoints written
    before checksums existed have no checksums.json and are only checked for readable, finite weights."""
    sums_file = ckpt / CHECKSUMS
    if not sums_file.is_file():
        return
    try:
        expected = json.loads(sums_file.read_text())[name]
    except (json.JSONDecodeError, KeyError, TypeError):
        raise RunError(f"{sums_file}: unreadable or has no entry for {name}; the checkpoint is damaged")
    if not (ckpt / name).is_file():
        raise RunError(f"{ckpt / name}: missing from the checkpoint")
    if sha256_file(ckpt / name) != expected:
        raise RunError(
            f"{ckpt / name}: checksum mismatch (the file changed or was damaged after it was written); "
            "use another checkpoint"
        )


def is_run_dir(path: Path) -> bool:
    """A directory that is recognisably one of our runs: a config.json of a FitConfig and nothing a
    run does not write (a dataset, or a folder that holds other files, is not a run)."""
    return _run_config(path) and not foreign_entries(path)


def _run_config(path: Path) -> bool:
    """Whether `path` holds a config.json of a FitConfig (whatever else it holds)."""
    try:
        saved = json.loads((path / CONFIG).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(saved, dict) and {"dataset", "gaze", "policy"} <= saved.keys()


def foreign_entries(path: Path) -> list[str]:
    """The entries of `path` that a run does not write (staging files of a killed write are a run's)."""
    return sorted(
        e.name
        for e in path.iterdir()
        if e.name not in RUN_ENTRIES
        and not (e.name.startswith("overlap-") and e.name.endswith(".json"))
        and not (e.name.startswith(".") and ".tmp-" in e.name)
    )


def check_output(out: Path, dataset: Path, overwrite: bool) -> None:
    """Refuse an --output that a new run would damage: the dataset, a file, a folder that is not a run
    (with or without --overwrite: only a run is ever replaced), a link that --overwrite would follow."""
    try:
        out.lstat()  # a name too long, a file in the path: one line, as writing there would give
    except FileNotFoundError:
        pass
    except OSError as exc:
        raise RunError(describe_os_error(out, exc, "rerun"))
    data = Path(dataset).resolve()
    target = out.resolve()
    inside = any(target.is_relative_to(data / part) for part in ("data", "videos", "meta"))
    if target == data or target in data.parents or inside:
        raise RunError(
            f"--output {out} would write over the training dataset {dataset} (it is the dataset, holds "
            "it, or lies in its data/, videos/ or meta/); "
            "choose a directory outside it"
        )
    if out.is_symlink() and overwrite:
        raise RunError(
            f"--output {out} is a symbolic link (to {os.readlink(out)}); --overwrite replaces only a run "
            f"directory itself: pass --output {target}"
        )
    if out.exists() and not out.is_dir():
        raise RunError(f"--output {out} is a file, not a run directory; choose another --output")
    if not out.is_dir() or not any(out.iterdir()) or is_run_dir(out):
        return
    if (out / CONFIG).is_file() and not foreign_entries(out):
        raise RunError(f"{out / CONFIG} is not a gaze-train run config; choose another --output")
    shown = foreign_entries(out)
    listed = f"{', '.join(shown[:4])}{', ...' if len(shown) > 4 else ''}"
    if _run_config(out):  # a run, with the user's own files in it (e.g. eval --video-dir RUN/videos)
        raise RunError(
            f"--output {out} is a run that also holds files a run does not write ({listed}); "
            "--overwrite replaces a run only when nothing else would go with it: move those away, or "
            "choose another --output"
        )
    raise RunError(
        f"--output {out} holds files that are not a gaze-train run ({', '.join(shown[:4])}"
        f"{', ...' if len(shown) > 4 else ''}); a run goes into a new or empty directory, or replaces "
        "a run with --overwrite: choose another --output"
    )


def clear_run(run: Path) -> None:
    """Empty a run directory for --overwrite (the directory itself stays: it holds the writer's lock)."""
    for entry in run.iterdir():
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry)
        else:
            entry.unlink()


@contextlib.contextmanager
def run_writer(run: Path, lock: bool = True) -> Iterator[None]:
    """Write into a run directory: one writer at a time (`lock`, the process that writes), and a full
    disk, a read-only or misplaced output as one line."""
    busy = RunError(
        f"{run}: another gaze-train fit is writing this run; wait for it to finish or choose another --output"
    )
    with (
        output_errors(run, RunError, RESUME_HINT),
        exclusive_dir(run, busy) if lock else contextlib.nullcontext(),
    ):
        yield


def checkpoint_identity(ckpt: Path) -> dict[str, object]:
    """Which weights a result came from: the checkpoint's name, step and the sha256 of its weights (the
    recorded one when the checkpoint has checksums.json; a run trained further has a new last one)."""
    try:
        digest = json.loads((ckpt / CHECKSUMS).read_text())[WEIGHTS]
    except (OSError, json.JSONDecodeError, KeyError, TypeError):
        digest = sha256_file(ckpt / WEIGHTS)
    step = ckpt.name.removeprefix("step-")
    return {
        "name": ckpt.name,
        "step": int(step) if step.isdigit() else None,
        "sha256": digest.removeprefix("sha256:"),
    }


def load_run_config(run: Path) -> FitConfig:
    if not (run / CONFIG).is_file():
        raise RunError(f"{run}: not a gaze-train run directory (no {CONFIG})")
    return FitConfig.load(run / CONFIG)


def check_trained_gaze(
    run: Path, path: Path | None, identity: str | None, recorded_in: Path, what: str
) -> None:
    """The sidecar a run trained on (`path`) must still hold the gaze it trained on (`identity`, as
    `recorded_in` holds it): a sidecar re-annotated or edited in place since is refused in one line naming
    the run, the sidecar and what to do; `what` says what the command would get wrong. Nothing to check
    for a run without a sidecar or an identity (from before identities were recorded), or when the
    sidecar is gone (nothing here reads it then). Checksums are cached per process (size and mtime)."""
    from gaze_common.sidecar import MANIFEST, gaze_changed

    if path is None or not identity or not (path / MANIFEST).is_file():
        return
    why = gaze_changed(path, identity, f"in {recorded_in}")
    if not why:
        return
    raise RunError(
        f"{run}: the sidecar it trained on, {path}, no longer holds that gaze ({why}); {what}: put back "
        "the sidecar the run trained on (annotate new gaze under another --name), or train a new run on it"
    )


def run_config_of(path: Path) -> FitConfig | None:
    """The run config of a run directory or of a checkpoint inside one (None for a bare checkpoint)."""
    for candidate in (path, path.parent.parent):
        if (candidate / CONFIG).is_file():
            return load_run_config(candidate)
    return None
