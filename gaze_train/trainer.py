"""`gaze-train fit`: L = L_action + lambda * KL(G || S), one loop that reads top to bottom.

accelerate owns the devices: one CPU process by default, every GPU under `accelerate launch` or
`torchrun` (DDP), bf16 autocast on CUDA. Each process draws its own share of one seeded batch stream
(`StreamBatches`), so runs are reproducible and `--resume` continues exactly where a run stopped.
"""

from __future__ import annotations

import copy
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np
import torch

from gaze_common.errors import GazeVlaError
from gaze_common.sidecar import GazeSidecar, gaze_changed
from gaze_train.averaging import TRAINED_WEIGHTS, WeightAverage
from gaze_train.backbone_registry import BACKBONES
from gaze_train.backbones.loader import backbone_module
from gaze_train.checkpoint import (
    CHECKPOINTS,
    CONFIG,
    METRICS,
    check_output,
    clear_run,
    last_checkpoint,
    load_training_state,
    load_weights,
    read_weights,
    resolve_checkpoint,
    run_writer,
    save_checkpoint,
)
from gaze_train.choices import LanguageEncoder, MixedPrecision
from gaze_train.config import FitConfig, GazeSpec
from gaze_train.data import (
    DatasetInfo,
    FeatureKeys,
    ItemSpec,
    StreamBatches,
    TrainSet,
    check_gaze_option,
    fixed_batches,
    make_loader,
    read_dataset,
    split_episodes,
)
from gaze_train.errors import ConfigError, RunError
from gaze_train.foveate import foveate
from gaze_train.kl import check_kl_reaches, gaze_term
from gaze_train.model.language import build_vocab
from gaze_train.model.policy import GazePolicy
from gaze_train.resume import resume_config, trim_metrics

if TYPE_CHECKING:
    from rich.progress import Progress


@dataclass
class Run:
    cfg: FitConfig
    dir: Path
    info: DatasetInfo
    changes: list[str] = field(default_factory=list)  # resume: the settings the flags changed
    created: bool = False  # this process wrote the new run's config.json (`write_run`)


def settle_policy(cfg: FitConfig) -> None:
    """The policy fields that other settings decide, so a resumed run compares like with like."""
    cfg.policy.per_head = cfg.gaze_settings.per_head  # recorded in the policy's config (policy.json)
    cfg.policy.gaze_layer = cfg.policy.attention_layer  # the backbone's default, written in the run's config
    backbone_module(cfg.policy.backbone).prepare_config(cfg.policy)  # a lerobot VLA fixes its token grid


def resolve(cfg: FitConfig) -> Run:
    """Fill in what depends on the dataset (cameras, sizes, vocabulary, split) and check everything."""
    if not cfg.dataset:
        raise ConfigError("no dataset given")
    check_gaze_option(cfg.gaze)
    cfg.check()
    # Absolute, so that `--resume` and `eval` from another working directory find them again.
    cfg.dataset = str(Path(cfg.dataset).absolute())
    cfg.gaze = cfg.gaze.absolute()
    if cfg.schedule_steps <= 0:  # fixed now, so that extending the run later keeps the same schedule
        cfg.schedule_steps = cfg.steps
    if cfg.init_from:  # a run or checkpoint that exists, named absolutely for resume and eval
        cfg.init_from = str(resolve_checkpoint(cfg.init_from).absolute())
    info = read_dataset(cfg.dataset, cfg.rename_map)
    settle_policy(cfg)
    p = cfg.policy
    sidecar = None if cfg.gaze.sidecar_path is None else GazeSidecar(cfg.gaze.sidecar_path)
    known = [c.key for c in info.reader.cameras]
    if not p.cameras:
        p.cameras = [c for c in sidecar.cameras if c in known] if sidecar else known
    if cfg.train_episodes_list or cfg.val_episodes_list:  # given (a --config file, a resumed run)
        check_episode_lists(cfg, info.episodes)
    else:
        cfg.train_episodes_list, cfg.val_episodes_list = split_episodes(
            info.episodes,
            cfg.val_episodes,
            cfg.split_seed,
            {ep.index: ep.tasks for ep in info.reader.episodes},
        )
    if sidecar is not None:  # the one sidecar contract (also overlap's and the plugin's)
        episodes = [info.reader.episode(e) for e in cfg.train_episodes_list]
        instead = ""
        if BACKBONES[p.backbone].canvas is None:  # the lean VLA's grid is a setting
            instead = f"or train with --grid {sidecar.grid} --geometry {sidecar.geometry}"
        frames = [(ep.from_index, ep.to_index) for ep in episodes]
        sidecar.check_fits(info.reader, p.cameras, p.grid, p.geometry, frames, instead, policy=p.backbone)
        # The gaze itself, checksums verified: a resumed run must train on the gaze it started with.
        cfg.gaze_identity = sidecar.check_identity(cfg.gaze_identity, Path(cfg.output) / CONFIG)
    else:
        cfg.gaze_identity = ""
    unknown = [c for c in p.cameras if c not in known]
    if unknown or not p.cameras:
        raise ConfigError(f"{cfg.dataset}: no camera(s) {unknown or p.cameras} (cameras: {', '.join(known)})")
    p.state_dim, p.action_dim = info.state_dim, info.action_dim
    if p.language is LanguageEncoder.learned and not p.vocab:
        p.vocab = build_vocab(list(info.tasks.values()))
    for e in cfg.train_episodes_list + cfg.val_episodes_list:  # missing files: one line, before any write
        info.reader.check_episode(info.reader.episode(e), p.cameras)
    out = Path(cfg.output or Path("runs") / f"{Path(cfg.dataset).name}-{cfg.gaze.name}")
    cfg.output = str(out)
    return Run(cfg, out, info)


def check_episode_lists(cfg: FitConfig, episodes: list[int]) -> None:
    """Episode lists a config gives: episodes of the dataset, none in both; a held-out list alone trains
    on the other episodes (it was silently replaced by a fresh split)."""
    for name in ("train_episodes_list", "val_episodes_list"):
        unknown = sorted(set(getattr(cfg, name)) - set(episodes))
        if unknown:
            raise ConfigError(
                f"{name} (config field): no episode {unknown[0]} in {cfg.dataset} (its episodes: "
                f"{min(episodes)}..{max(episodes)})"
            )
    both = sorted(set(cfg.train_episodes_list) & set(cfg.val_episodes_list))
    if both:
        raise ConfigError(f"episode {both[0]} is in both train_episodes_list and val_episodes_list")
    if not cfg.train_episodes_list:
        cfg.train_episodes_list = [e for e in episodes if e not in cfg.val_episodes_list]
        if not cfg.train_episodes_list:
            raise ConfigError("val_episodes_list (config field) holds every episode: none left to train on")


def open_run(cfg: FitConfig, resume: bool, overwrite: bool = False) -> Run:
    """Resolve a new run, or (resume) the saved run's config with the changes `cfg` asks for. Writes
    nothing, so every process of a distributed launch can call it before one of them writes."""
    if resume:
        wanted = copy.deepcopy(cfg)
        settle_policy(wanted)
        merged, changes = resume_config(wanted)
        run = resolve(merged)
        run.changes = changes
        return run
    cfg.gaze_identity = ""  # a new run records the gaze it finds (a --config copied from a run has one)
    run = resolve(cfg)
    check_output(run.dir, Path(cfg.dataset), overwrite)
    if (run.dir / CONFIG).exists() and not overwrite:
        raise RunError(
            f"{run.dir}: a run exists here; pass --resume to continue it or --overwrite to replace it"
        )
    return run


def write_run(run: Run, resume: bool, overwrite: bool) -> None:
    if overwrite and not resume and run.dir.exists():  # open_run checked that it is a run
        clear_run(run.dir)
    run.dir.mkdir(parents=True, exist_ok=True)
    if not resume:  # a resumed run rewrites config.json only once it has saved a checkpoint
        run.cfg.save(run.dir / CONFIG)
        run.created = True


def item_spec(cfg: FitConfig, episodes: list[int], gaze: GazeSpec | str | None = None) -> ItemSpec:
    gaze = cfg.gaze if gaze is None else gaze
    keys = FeatureKeys.of(cfg.rename_map)
    return ItemSpec.of(cfg.policy, cfg.dataset, episodes, gaze, cfg.video_backend, keys)


def lr_factor(step: int, warmup: int, total: int, floor: float = 0.1) -> float:
    """Linear warm-up, then cosine decay to `floor` of the peak (`--lr-floor`). The warm-up is at most a tenth of the
    schedule: a short run (a smoke test, a few hundred steps) is not spent warming up (the default 100
    steps were two thirds of a measured 150-step run; docs/guide.md, "Does the KL move a lerobot VLA's
    attention?")."""
    warmup = min(warmup, total // 10)
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * progress))


def build_optimizer(policy: GazePolicy, cfg: FitConfig) -> torch.optim.Optimizer:
    # No weight decay on norms, biases, embeddings of positions/types/views (all tensors below 2-D).
    params = [p for p in policy.parameters() if p.requires_grad]
    decay = [p for p in params if p.dim() >= 2]
    rest = [p for p in params if p.dim() < 2]
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": rest, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=(0.9, 0.95))


def to_device(batch: dict, device: torch.device) -> dict:
    return {
        k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()
    }


def step_losses(
    policy: Any, batch: dict[str, Any], cfg: FitConfig, lam: float, autocast: Callable[[], Any]
) -> dict[str, torch.Tensor]:
    """Forward one batch: action loss, KL and top-k overlap (the last two when the batch has gaze)."""
    images = batch["images"]
    if cfg.foveate:
        images = foveate(images, batch["gaze"], batch["gaze_valid"], cfg.policy.grid, cfg.foveate_sigma)
    with autocast():
        action_loss, heads = policy(  # S per head [B, V, H, N]
            images, batch["state"], batch["task"], batch["action"], batch["action_is_pad"]
        )
    out = {"action_loss": action_loss, "loss": action_loss}
    if "gaze" in batch:
        kl, out["overlap"] = gaze_term(batch["gaze"], heads, batch["gaze_valid"], cfg.gaze_settings, lam > 0)
        out["kl"] = kl
        if lam > 0:
            out["loss"] = action_loss + lam * kl
    return out


@torch.no_grad()
def held_out_metrics(
    policy: Any, dataset: TrainSet, cfg: FitConfig, device: torch.device, autocast: Callable[[], Any]
) -> dict[str, float]:
    policy.eval()
    totals: dict[str, list[float]] = {}
    # The flow head draws noise: keep that out of the training RNG stream, which --resume restores.
    cuda = [torch.cuda.current_device()] if torch.cuda.is_available() else []
    with torch.random.fork_rng(devices=cuda):
        for idx in fixed_batches(len(dataset), cfg.batch_size, cfg.eval_batches, cfg.seed):
            batch = to_device(torch.utils.data.default_collate([dataset[i] for i in idx]), device)
            for k, v in step_losses(policy, batch, cfg, 0.0, autocast).items():
                totals.setdefault(k, []).append(float(v))
    policy.train()
    return {k: float(np.mean(v)) for k, v in totals.items()}


def fit(
    cfg: FitConfig,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    stop_after: int | None = None,
) -> Path:
    """Train (or continue) a run; returns the run directory. The process that writes holds the run's
    lock throughout: a second fit (or --overwrite) of the same directory is refused, not interleaved."""
    run = open_run(cfg, resume, overwrite)
    writes = int(os.environ.get("RANK", "0")) == 0  # accelerate's main process under torchrun
    with run_writer(run.dir, lock=writes):
        try:
            return _train(run, resume, overwrite, progress, stop_after)
        except GazeVlaError as exc:
            forget_unsaved_run(run, exc)
            raise


def forget_unsaved_run(run: Run, exc: GazeVlaError) -> None:
    """A new run stopped by a user error (a bad setting, a checkpoint --init-from cannot load, a
    non-finite loss) before its first checkpoint: remove what it wrote (config.json, logs/,
    metrics.jsonl), so that the corrected command is not refused as "a run exists here", and say so.
    Kept: a resumed run, a run with a checkpoint, and one stopped by the file system (a full disk: its
    line says to continue with --resume once there is room)."""
    if not run.created or (run.dir / CHECKPOINTS).exists() or isinstance(exc.__cause__, OSError):
        return
    clear_run(run.dir)
    said = str(exc).replace("then continue with --resume", "then run the same command again")
    exc.args = (
        f"{said}; the run had saved no checkpoint, so nothing of it was kept: the same command (with "
        "what is to change) starts it again",
    )


def _train(run: Run, resume: bool, overwrite: bool, progress: bool, stop_after: int | None) -> Path:
    from accelerate import Accelerator
    from accelerate.utils import set_seed

    cfg = run.cfg
    precision = str(cfg.mixed_precision)
    if cfg.mixed_precision is MixedPrecision.auto:
        precision = "bf16" if torch.cuda.is_available() else "no"
    trackers = ["tensorboard"] + (["wandb"] if cfg.wandb else [])
    # accelerate joins a torchrun / `accelerate launch` group on CPU only when asked to stay on CPU.
    cpu_group = not torch.cuda.is_available() and int(os.environ.get("WORLD_SIZE", "1")) > 1
    accelerator = Accelerator(
        mixed_precision=precision, log_with=trackers, project_dir=str(run.dir), cpu=cpu_group
    )
    accelerator.wait_for_everyone()  # every process has checked the run directory before one writes it
    if accelerator.is_main_process:
        write_run(run, resume, overwrite)
    accelerator.wait_for_everyone()
    accelerator.init_trackers("logs", config=_flat(cfg.to_dict()))
    set_seed(cfg.seed)

    policy = backbone_module(cfg.policy.backbone).build_policy(cfg.policy, run.info.stats)
    policy = policy.to(accelerator.device)
    kl_fix = BACKBONES[cfg.policy.backbone].fit_fix  # None: every parameter trains, nothing to check
    optimizer = build_optimizer(policy, cfg)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, cfg.warmup_steps, cfg.schedule_steps, cfg.lr_floor)
    )
    start = 0
    ckpt = last_checkpoint(run.dir) if resume else None
    state = None
    if ckpt is None and cfg.init_from:  # the forked design: this run starts where another stopped
        # `resolve` named the checkpoint directory itself (a run given is resolved there once)
        load_weights(policy, Path(cfg.init_from), f"this run's policy (--init-from {cfg.init_from})")
    saved = None
    if ckpt is not None:
        state = load_training_state(ckpt)
        saved = read_weights(ckpt)  # the average when the run keeps one: the optimiser's are in the state
        policy.load_state_dict(state.get(TRAINED_WEIGHTS, saved))
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        start = int(state["step"])
    if start > cfg.steps:
        raise RunError(
            f"{run.dir}: the run is at step {start}; --steps {cfg.steps} would go back (use >= {start})"
        )
    if accelerator.is_main_process and resume:
        trim_metrics(run.dir / METRICS, start)
        changed = "; ".join(run.changes) if run.changes else "no settings changed"
        accelerator.print(f"resume: {run.dir} from step {start}; {changed}")
    policy, optimizer = accelerator.prepare(policy, optimizer)
    model = accelerator.unwrap_model(policy)
    average = WeightAverage(model, cfg.ema_decay) if cfg.ema_decay > 0 else None
    if average is not None and saved is not None:
        average.policy.load_state_dict(saved)
    evaluated = model if average is None else average.policy  # what checkpoints hold and val measures

    train_set = TrainSet(item_spec(cfg, cfg.train_episodes_list), run.info.reader, cfg.cache_frames)
    val_set = None
    if cfg.val_episodes_list:
        val_set = TrainSet(item_spec(cfg, cfg.val_episodes_list), run.info.reader, cfg.cache_frames)
    world, rank = accelerator.num_processes, accelerator.process_index
    sampler = StreamBatches(len(train_set), cfg.batch_size, cfg.seed, start * world + rank, stride=world)
    batches = iter(make_loader(train_set, sampler, cfg.num_workers))
    if state is not None:  # restored last, so that nothing above draws from the restored streams
        torch.set_rng_state(state["torch_rng"])
        if torch.cuda.is_available() and "cuda_rng" in state:
            torch.cuda.set_rng_state(state["cuda_rng"])

    end = cfg.steps if stop_after is None else min(cfg.steps, stop_after)
    metrics_file = (run.dir / METRICS).open("a") if accelerator.is_main_process else None
    bar = _progress(progress and accelerator.is_main_process)
    task = bar.add_task("fit", total=cfg.steps, completed=start, loss="-", rate="-")
    tick, tick_step = time.perf_counter(), start
    config_saved = False
    policy.train()
    with bar:
        for step in range(start, end):
            try:
                batch = to_device(next(batches), accelerator.device)
            except RunError as exc:  # from a DataLoader worker, its line comes after the worker's traceback
                raise RunError(str(exc).strip().splitlines()[-1].split("RunError: ", 1)[-1]) from None
            lam = cfg.lambda_at(step)
            losses = step_losses(policy, batch, cfg, lam, accelerator.autocast)
            check_finite(losses, step, batch, accelerator, run.dir, Updates(step - start, lam, cfg))
            if step == start and lam > 0 and "kl" in losses and kl_fix is not None:
                check_kl_reaches(losses["kl"], model.named_parameters(), kl_fix)
            optimizer.zero_grad(set_to_none=True)
            accelerator.backward(losses["loss"])
            if cfg.grad_clip > 0:
                accelerator.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
            optimizer.step()
            scheduler.step()
            if average is not None:
                average.update(model)

            done = step + 1
            if done % cfg.log_every == 0 or done == end:
                now = time.perf_counter()
                rate = (done - tick_step) / max(now - tick, 1e-9)
                tick, tick_step = now, done
                values = {k: float(v.detach()) for k, v in losses.items()}
                values |= {"lambda": lam, "lr": float(scheduler.get_last_lr()[0]), "steps_per_s": rate}
                _log(accelerator, metrics_file, done, "train", values)
                bar.update(task, completed=done, loss=f"{values['loss']:.4f}", rate=f"{rate:.2f}")
            else:
                bar.update(task, completed=done)
            if (
                val_set is not None
                and (done % cfg.eval_every == 0 or done == end)
                and accelerator.is_main_process
            ):
                _log(
                    accelerator,
                    metrics_file,
                    done,
                    "val",
                    held_out_metrics(evaluated, val_set, cfg, accelerator.device, accelerator.autocast),
                )
            if done % cfg.save_every == 0 or done == end:
                check_gaze_unchanged(cfg, done, accelerator, run.dir)
                accelerator.wait_for_everyone()
                if accelerator.is_main_process:
                    training_state = {
                        "step": done,
                        "optimizer": optimizer.state_dict(),
                        "scheduler": scheduler.state_dict(),
                        "torch_rng": torch.get_rng_state(),
                    }
                    if torch.cuda.is_available():
                        training_state["cuda_rng"] = torch.cuda.get_rng_state()
                    if average is not None:
                        training_state[TRAINED_WEIGHTS] = {
                            k: v.detach().cpu() for k, v in model.state_dict().items()
                        }
                    save_checkpoint(run.dir, done, evaluated, training_state, cfg.keep_checkpoints)
                    if resume and not config_saved:  # its settings are now those of a checkpoint
                        cfg.save(run.dir / CONFIG)
                        config_saved = True
    if metrics_file is not None:
        metrics_file.close()
    accelerator.end_training()
    return run.dir


def check_gaze_unchanged(cfg: FitConfig, done: int, accelerator: Any, run: Path) -> None:
    """Before a checkpoint is saved: the sidecar must still hold the gaze the run started on (one
    re-annotated or edited while the run trained would have fed its rows to the steps since the last
    checkpoint). Stops in one line, before anything of this checkpoint is written (on every process);
    the last good checkpoint stays. Cheap while the files are unchanged (checksums cached on size and
    mtime)."""
    path = cfg.gaze.sidecar_path
    if path is None or not cfg.gaze_identity:
        return
    why = gaze_changed(path, cfg.gaze_identity, "when the run started")
    bad = torch.tensor(float(bool(why)), device=accelerator.device)
    if accelerator.num_processes > 1:
        bad = accelerator.reduce(bad, reduction="sum")
    if bad.item() == 0:
        return
    why = why or "another process found it changed"
    last = last_checkpoint(run)
    again = "continue with --resume" if last else "run again"
    raise RunError(
        f"step {done}: the sidecar {path} changed while the run trained ({why}); training stopped "
        f"before saving step {done} (last good checkpoint: {last.name if last else 'none'}); put the "
        f"sidecar the run trained on back and {again}, or train a new run on the new gaze"
    )


@dataclass(frozen=True)
class Updates:
    """What the step that `check_finite` checks came after: `done` updates of this process (each with a
    finite loss) from the weights it started with, and the settings that scale the loss and the steps."""

    done: int
    lam: float
    cfg: FitConfig


def check_finite(
    losses: dict[str, torch.Tensor],
    step: int,
    batch: dict[str, Any],
    accelerator: Any,
    run: Path,
    updates: Updates,
) -> None:
    """Stop before the update when the loss is NaN or infinite (on any process): one NaN step turns
    every weight NaN, and a run that went on would save and report a broken policy."""
    bad = torch.tensor(float(not torch.isfinite(losses["loss"].detach()).all()), device=accelerator.device)
    if accelerator.num_processes > 1:
        bad = accelerator.reduce(bad, reduction="sum")
    if bad.item() == 0:
        return
    numbers = {k: float(v.detach()) for k, v in losses.items()}
    values = ", ".join(f"{k} {v:.4g}" for k, v in numbers.items())
    frames = batch["index"].tolist() if isinstance(batch.get("index"), torch.Tensor) else []
    last = last_checkpoint(run)
    raise RunError(
        f"step {step + 1}: the loss is not finite ({values}) on a batch of frames "
        f"{frames[:4]}{'...' if len(frames) > 4 else ''}; training stopped before the update, nothing "
        f"of this step was saved (last good checkpoint: {last.name if last else 'none'}); "
        f"{non_finite_cause(numbers, updates)}"
    )


def non_finite_cause(losses: dict[str, float], updates: Updates) -> str:
    """What most plausibly made the loss (action_loss + lambda * kl, in float32) not finite, and what to
    change: the KL term when the action loss is finite, else the data when no update came before, else
    the updates (the learning rate, or a weight decay that flips the weights)."""
    action, kl, lam, cfg = losses["action_loss"], losses.get("kl"), updates.lam, updates.cfg
    if math.isfinite(action) and kl is not None:
        if math.isfinite(kl):
            return (
                f"the KL term overflows: lambda * kl = {lam:g} * {kl:.4g} = {lam * kl:.4g} against "
                f"action_loss {action:.4g} (float32 holds at most 3.4e38); lower --lambda"
            )
        return (
            f"the KL is not finite while action_loss {action:.4g} is: look for NaN in the gaze "
            "(gaze-prep validate), or the attention gives no weight to tokens the gaze falls on"
        )
    data = "look for NaN or infinite values in the dataset's state/actions on these frames"
    if updates.done == 0:
        return f"the action loss is not finite before any update from this run's weights: {data}"
    decay = cfg.lr * cfg.weight_decay
    if decay >= 1:
        return (
            f"after {updates.done} update(s) with a finite loss the weights diverged: lr * weight_decay "
            f"= {cfg.lr:g} * {cfg.weight_decay:g} = {decay:.4g} >= 1 flips the weights' sign each step; "
            f"lower weight_decay (config field), or {data}"
        )
    return (
        f"after {updates.done} update(s) with a finite loss the weights diverged: lower --lr "
        f"(now {cfg.lr:g}), or {data}"
    )


def _log(
    accelerator: Any, metrics_file: IO[str] | None, step: int, split: str, values: dict[str, float]
) -> None:
    accelerator.log({f"{split}/{k}": v for k, v in values.items()}, step=step)
    if metrics_file is not None:
        metrics_file.write(json.dumps({"step": step, "split": split, **values}) + "\n")
        metrics_file.flush()


def _flat(d: dict, prefix: str = "") -> dict[str, float | int | str | bool]:
    """TensorBoard's hparams take scalars only: nest with dots, lists as strings."""
    out: dict = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out |= _flat(v, f"{prefix}{k}.")
        elif isinstance(v, list):
            out[f"{prefix}{k}"] = str(v)[:200]
        elif v is None:
            out[f"{prefix}{k}"] = "none"
        else:
            out[f"{prefix}{k}"] = v
    return out


def _progress(enabled: bool) -> Progress:
    from gaze_common.progress import progress_bar

    return progress_bar("fit", enabled, "loss {task.fields[loss]}", "{task.fields[rate]} steps/s")
