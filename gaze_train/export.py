"""`gaze-train export`: a gaze_* checkpoint as its base policy type, for stock lerobot.

A gaze_* policy adds no parameters, so its weights and processors are the base policy's; only the config's
`type` and the gaze fields differ. The export copies the `pretrained_model` directory, rewrites
`config.json` as the base type without the gaze fields, and leaves out `train_config.json` (it names the
plugin's type and the sidecar). `SmolVLAPolicy.from_pretrained(OUT)` / `lerobot-eval --policy.path=OUT`
then load it with no plugin and no sidecar.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from gaze_common.io import atomic_path
from gaze_train.backbone_registry import BACKBONES
from gaze_train.errors import ConfigError
from gaze_train.gaze_settings import GAZE_FIELDS

# The plugin's `--policy.type` of each lerobot backbone -> the backbone's own lerobot type.
BASE_TYPES = {e.plugin: str(name) for name, e in BACKBONES.items() if e.plugin}
# An export says it is one: `--overwrite` replaces a directory holding this file and nothing else
# (never a checkpoint, a run or the export's own source). It names the source and the gaze it trained on.
MARKER = "gaze_export.json"
SKIP = {"train_config.json", MARKER}


def pretrained_dir(path: Path) -> Path:
    """A lerobot-train output or checkpoint directory -> its `pretrained_model` directory."""
    for candidate in (path, path / "pretrained_model", path / "checkpoints" / "last" / "pretrained_model"):
        if (candidate / "config.json").is_file() and (candidate / "model.safetensors").is_file():
            return candidate
    raise ConfigError(f"{path}: no lerobot checkpoint here (config.json + model.safetensors)")


def _is_gaze_train_run(path: Path) -> bool:
    """gaze-train checkpoints hold policy.json, its runs checkpoints/ with a `last` pointer file;
    lerobot-train's output also has checkpoints/, but with checkpoints/last/pretrained_model inside."""
    if (path / "policy.json").is_file():
        return True
    return (path / "checkpoints").is_dir() and not (
        path / "checkpoints" / "last" / "pretrained_model"
    ).is_dir()


def export_base(checkpoint: Path, out: Path, overwrite: bool = False) -> Path:
    """Export a lerobot-train gaze_* checkpoint, or a `gaze-train fit --policy smolvla` run/checkpoint."""
    if _is_gaze_train_run(Path(checkpoint)):
        return export_gaze_train_run(Path(checkpoint), Path(out), overwrite)
    src = pretrained_dir(Path(checkpoint))
    config = json.loads((src / "config.json").read_text())
    kind = config.get("type")
    if kind not in BASE_TYPES:
        raise ConfigError(
            f"{src / 'config.json'}: type {kind!r} is not a gaze policy ({', '.join(BASE_TYPES)})"
        )
    out = Path(out)
    check_out(out, overwrite, src)
    _check_gaze(
        Path(checkpoint), config.get("gaze_sidecar"), config.get("gaze_identity"), src / "config.json"
    )
    check_weights(src)
    with atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        write_marker(tmp, src, config.get("gaze_identity"))
        for f in src.iterdir():
            if f.is_file() and f.name not in SKIP and f.name != "config.json":
                shutil.copy2(f, tmp / f.name)
        config["type"] = BASE_TYPES[kind]
        for name in GAZE_FIELDS:
            config.pop(name, None)
        if kind in ("gaze_pi0", "gaze_pi05"):
            # Pi0 / Pi0.5 also carry gaze_rows / gaze_tokenizer and a gaze tokenizer step in their processors.
            from gaze_train.backbones.pi0 import PI_GAZE_FIELDS, stock_pipeline_file

            for name in PI_GAZE_FIELDS:
                config.pop(name, None)
            for f in tmp.glob("*processor*.json"):
                stock_pipeline_file(f)
        (tmp / "config.json").write_text(json.dumps(config, indent=4) + "\n")
        shutil.rmtree(out, ignore_errors=True)  # a directory is replaced only once it is gone
    return out


def check_out(out: Path, overwrite: bool, src: Path) -> None:
    """--out may be new, or (with --overwrite) an earlier export, known by its marker: never the export's
    own source (nor a folder holding it or inside it), a checkpoint, a link, a file or a folder of other
    files, which the replacement would delete."""
    where, source = out.resolve(), src.resolve()
    if where == source or where in source.parents or source in where.parents:
        raise ConfigError(
            f"--out {out}: is the checkpoint being exported ({src}) or holds it or lies inside it; "
            "choose an --out outside it"
        )
    if not out.exists() and not out.is_symlink():
        return
    if not overwrite:
        raise ConfigError(f"{out} exists; pass --overwrite to replace it")
    if out.is_symlink() or not out.is_dir():
        raise ConfigError(f"--out {out}: is a file or a link; --overwrite replaces only an export")
    if not any(out.iterdir()):
        return
    if not (out / MARKER).is_file() or (out / "train_config.json").exists() or (out / "policy.json").exists():
        raise ConfigError(
            f"--out {out}: not an earlier export (no {MARKER}; a checkpoint or other files); --overwrite "
            "replaces only an export: choose another --out"
        )


def write_marker(directory: Path, src: Path, gaze_identity: str | None) -> None:
    """What makes an export recognisable (check_out), with where it came from and the gaze it trained on."""
    marker = {
        "exported_by": "gaze-train export",
        "source": str(src.resolve()),
        "gaze_identity": gaze_identity,
    }
    (directory / MARKER).write_text(json.dumps(marker, indent=2) + "\n")


def check_weights(src: Path) -> None:
    """Refuse to export damaged weights: each safetensors file must be complete (its header covers the
    whole file; a truncated copy does not), match the sha256 that a checksums.json records, and hold
    only finite floating-point values (NaN bytes or a bit flip to infinity would export a broken policy).
    Tensors are read one at a time, so the check needs one tensor's memory."""
    import torch
    from safetensors import SafetensorError, safe_open

    from gaze_train.checkpoint import CHECKSUMS, verify_checksum

    for f in sorted(src.glob("*.safetensors")):
        if (src / CHECKSUMS).is_file():
            verify_checksum(src, f.name)
        try:
            with safe_open(str(f), "pt") as weights:
                for name in weights.keys():  # noqa: SIM118 (safe_open is not a mapping)
                    value = weights.get_tensor(name)
                    if value.is_floating_point() and not bool(torch.isfinite(value).all()):
                        raise ConfigError(
                            f"{f}: weight {name} holds NaN or infinite values; the checkpoint is "
                            "damaged, nothing was exported: export another checkpoint"
                        )
        except (SafetensorError, OSError) as exc:
            raise ConfigError(
                f"{f}: not a complete safetensors file ({exc}); the checkpoint is damaged, nothing was "
                "exported: export another checkpoint"
            )


def export_gaze_train_run(run: Path, out: Path, overwrite: bool = False) -> Path:
    """A gaze-train run of a lerobot backbone -> the lerobot policy with its processors (dataset stats)."""
    from gaze_train.checkpoint import CONFIG, load_policy, run_config_of

    policy: Any = load_policy(run)  # a backbone wrapper: its `policy` and `processors` are lerobot's
    inner = getattr(policy, "policy", None)
    if inner is None or not hasattr(inner, "save_pretrained"):
        raise ConfigError(f"{run}: a lean-policy run; only lerobot backbones (--policy smolvla) export")
    check_out(out, overwrite, run)
    cfg = run_config_of(run)
    if cfg is not None:  # the run's directory: `run` or the run holding the checkpoint `run`
        where = run if (run / CONFIG).is_file() else run.parent.parent
        _check_gaze(where, cfg.gaze.sidecar_path, cfg.gaze_identity, where / CONFIG)
    # The processors the run trained with, stats from its buffers: SmolVLA's mean/std, and for Pi0 / Pi0.5
    # also the q01/q99 Pi0.5's quantile normaliser reads, with the run's PaliGemma tokenizer.
    pre, post = policy.processors()
    with atomic_path(out) as tmp:
        inner.save_pretrained(tmp)
        write_marker(tmp, run, _run_gaze_identity(run))
        pre.save_pretrained(tmp)
        post.save_pretrained(tmp)
        if inner.config.type in ("pi0", "pi05"):
            from gaze_train.backbones.pi0 import stock_pipeline_file

            for f in tmp.glob("*processor*.json"):
                stock_pipeline_file(f)
        shutil.rmtree(out, ignore_errors=True)  # a directory is replaced only once it is gone
    return out


def _check_gaze(run: Path, sidecar: str | Path | None, identity: str | None, recorded_in: Path) -> None:
    from gaze_train.checkpoint import check_trained_gaze

    what = "its export would name the gaze there now as the gaze it trained on"
    check_trained_gaze(run, Path(sidecar) if sidecar else None, identity, recorded_in, what)


def _run_gaze_identity(run: Path) -> str | None:
    from gaze_train.checkpoint import run_config_of

    cfg = run_config_of(run)
    return cfg.gaze_identity if cfg is not None and cfg.gaze_identity else None
