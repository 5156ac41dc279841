"""Which settings a run trains with: `gaze-train fit`'s precedence, and `--resume`'s saved run with the
changes the flags ask for. Every resume rule lives here; `cli.fit` only parses, `trainer.open_run` calls.

Precedence (`fit_config`): a new run starts from `FitConfig()`'s defaults, then a `--config FILE`, then
the flags given; `--resume` starts from the run's own config.json instead, then the fields a `--config`
file sets, then the flags given. A flag left out never overrides what came before it.

A run directory is self-contained and relocatable: a resumed run writes only into the directory it was
pointed at (the `output` saved in config.json is where the run was first made, nothing more). It keeps
every setting of its config.json unless a flag changes it, and says what changed. Settings baked into
the checkpoint (the policy, the episode split, the LR schedule and optimiser hyper-parameters, whose
values the optimiser state restores) cannot change on resume: that would silently not take effect or
load weights into another architecture.

Extending a run (`--steps` larger than it was) is exact by design: the LR decay keeps its original length
(`schedule_steps`), so steps already taken keep their LR and the extension trains at the decay's final
LR. The result equals an uninterrupted run with the new `--steps` and the old `schedule_steps`.
"""

from __future__ import annotations

import copy
import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

from gaze_common.io import read_jsonl, write_text_atomic
from gaze_train.checkpoint import CONFIG, last_checkpoint, load_run_config
from gaze_train.config import FitConfig, GazeSpec
from gaze_train.errors import ConfigError, RunError

# Fields filled in when a run starts (from the dataset); empty in a fresh FitConfig.
RESOLVED = ("train_episodes_list", "val_episodes_list")
RESOLVED_POLICY = ("cameras", "state_dim", "action_dim", "vocab")
# What the checkpoint fixes: changing it on resume is refused.
FROZEN = (
    "lr",
    "weight_decay",
    "warmup_steps",
    "schedule_steps",
    "lr_floor",
    "ema_decay",
    "init_from",
    "val_episodes",
    "split_seed",
    *RESOLVED,
)


def fit_config(
    dataset: Path,
    gaze: str | None,
    config_file: Path | None,
    rename_map: dict[str, Any] | None,
    output: str | Path | None,
    resume: bool,
    apply_flags: Callable[[FitConfig], None],
) -> FitConfig:
    """The FitConfig `gaze-train fit` runs: the dataset argument, `--gaze`, `--config FILE`,
    `--rename-map` (parsed), `--output` and `--resume` as given (None: not given), and `apply_flags`, which
    writes the other flags given onto a config (the CLI's own names for the fields).

    Under `--resume` the run's own settings stay unless something given changes them: the dataset
    argument only when it names another directory, `--gaze` only when given and other gaze.
    `trainer.open_run` then checks the changes against what the checkpoint fixes (`resumed_config`)."""
    if resume:
        cfg = saved_run(output)
        if config_file is not None:  # the fields the file sets count as changes, like flags
            cfg = with_config_file(cfg, config_file)
    else:
        cfg = FitConfig.load(config_file) if config_file else FitConfig()
    if not (resume and _same_path(cfg.dataset, dataset)):
        cfg.dataset = str(dataset)
    if not resume or (gaze is not None and not cfg.gaze.same_as(GazeSpec.parse(gaze))):
        cfg.gaze = GazeSpec.parse(gaze or "none")
    if rename_map is not None:
        cfg.rename_map = rename_map
    # Flags given on the command line override the config file; flags left out keep its values.
    apply_flags(cfg)
    return cfg


def saved_run(output: str | Path | None) -> FitConfig:
    """The config.json of the run `--resume` continues (the run in `--output`)."""
    if output is None or output == "":
        raise ConfigError("--resume needs --output RUN_DIR: the run directory to continue")
    return load_run_config(Path(output))


def resume_config(wanted: FitConfig) -> tuple[FitConfig, list[str]]:
    """The saved run in `wanted.output` with the changes `wanted` asks for (`resumed_config`), and those
    changes; refuses a saved sidecar path this directory cannot find."""
    out = Path(wanted.output)
    merged, changes = resumed_config(saved_run(wanted.output), wanted, out)
    gaze = merged.gaze.sidecar_path
    if gaze is not None and not gaze.is_absolute() and not gaze.exists():
        raise RunError(
            f"--resume: the run's sidecar {gaze} ({out / CONFIG}) is relative to the directory the "
            "run was started in and is not found from here; resume from that directory, or pass "
            "--gaze with its path"
        )
    return merged, changes


def resumed_config(saved: FitConfig, wanted: FitConfig, run_dir: Path) -> tuple[FitConfig, list[str]]:
    """The config a resumed run trains with, and the changes to `saved` as 'field old -> new' lines.

    `wanted` is the saved config with the command line's flags applied (the CLI builds it that way);
    its resolved fields may be empty (a config built in Python), which means "keep the saved ones"."""
    saved = copy.deepcopy(saved)
    if saved.schedule_steps <= 0:  # a run from before schedule_steps: its decay was over its steps
        saved.schedule_steps = saved.steps
    merged = copy.deepcopy(wanted)
    merged.output = str(run_dir)  # relocatable: where the run is now, not where it was made
    for name in RESOLVED:
        if not getattr(merged, name):
            setattr(merged, name, list(getattr(saved, name)))
    for name in RESOLVED_POLICY:
        if not getattr(merged.policy, name):
            setattr(merged.policy, name, copy.deepcopy(getattr(saved.policy, name)))
    if merged.schedule_steps <= 0:
        merged.schedule_steps = saved.schedule_steps
    before, after = _flat(saved.to_dict()), _flat(merged.to_dict())
    changes = []
    for key in before:
        if key == "output" or before[key] == after.get(key):
            continue
        if key in FROZEN or key.startswith("policy."):
            if last_checkpoint(run_dir) is None:  # killed (or stopped) before its first checkpoint
                raise RunError(
                    f"--resume: {key} is {_short(before[key])} in {run_dir / CONFIG} and "
                    f"{_short(after.get(key))} asked, but {run_dir} has no checkpoint yet, so nothing "
                    "fixes it: start the run again with --overwrite instead of --resume (--config "
                    f"{run_dir / CONFIG} --gaze {saved.gaze} keep its other settings)"
                )
            raise RunError(
                f"--resume: {key} cannot change on resume ({_short(before[key])} in {run_dir / 'config.json'}, "
                f"{_short(after.get(key))} asked); it is fixed by the checkpoint; start a new run in "
                "another --output"
            )
        changes.append(f"{key} {_short(before[key])} -> {_short(after.get(key))}")
    return merged, changes


def with_config_file(saved: FitConfig, path: Path) -> FitConfig:
    """`saved` with the fields a `--config` file sets (and only those) replaced."""
    fields = FitConfig.load(path).to_dict()  # validates the file: unknown fields, JSON errors
    given = json.loads(Path(path).read_text())
    merged = saved.to_dict()
    for key, value in given.items():
        if key == "policy":
            merged["policy"] = {**merged["policy"], **{k: fields["policy"][k] for k in value}}
        else:
            merged[key] = fields[key if key != "lambda_" else "lambda"]
    return FitConfig.from_dict(merged, str(path))


def trim_metrics(path: Path, step: int) -> None:
    """Drop the rows logged after `step` (the checkpoint a run resumes from): the resumed run logs
    those steps again, and report/TensorBoard readers must not see them twice. A last line torn by a
    kill or a full disk goes too."""
    if not path.is_file():
        return
    text = path.read_text(errors="replace")
    kept = [row for row in read_jsonl(path) if row.get("step", 0) <= step]  # a torn last line is dropped
    fresh = "".join(json.dumps(row) + "\n" for row in kept)
    if fresh != text:  # also when only the torn line goes, so that new rows start on a line of their own
        write_text_atomic(path, fresh)


def _same_path(saved: str, given: str | Path) -> bool:
    return Path(saved).resolve() == Path(given).resolve()


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out |= _flat(v, f"{prefix}{k}.")
        else:
            out[f"{prefix}{k}"] = v
    return out


def _short(value: Any) -> str:
    text = json.dumps(value)
    return text if len(text) <= 60 else text[:57] + "..."
