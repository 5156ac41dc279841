"""What an evaluation runs with: `EvalSettings`, completed from the policy's training dataset."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from gaze_common import settings_cli
from gaze_common.settings_cli import bounded, flag, integer
from gaze_train.choices import EvalPolicy, Perturbation, RenderQuality, choose
from gaze_train.errors import ConfigError
from gaze_train.sim.meta import SIM_META, SimMeta

DEFAULT_SIZE = 128  # image size when the policy's dataset was not recorded here
NEEDS_CHECKPOINT = "give a run directory or checkpoint, or --policy scripted / replay"
NEEDS_DATASET = "--policy replay needs --dataset DIR"


@dataclass
class EvalSettings:
    """What `gaze-train eval` runs with, each flagged field an option (`gaze_common.settings_cli`).

    Args:
        suite: what --suite said (labels the result).
        tasks: task names (`gaze_train.sim.tasks.parse_suite`).
        rotate: the first seed moves by the run's training seed x episodes_per_task.
        size: image size [default: the training dataset's, else 128].
        render_quality: [default: the training dataset's, else full].
        cameras: dataset key -> scene camera (the training dataset's).
        allow_overlap: evaluate scenes a training episode started from (the result is marked).
        render_every_step: render frames the policy does not read too (same results, slower).
    """

    suite: str = field(
        default="",
        metadata=flag(
            "A LIBERO suite (libero_spatial, libero_object, libero_goal or libero_10) or robosuite "
            "scenes, e.g. robosuite:lift,stack,pickplace:milk.",
            show_default=False,
        ),
    )
    policy: EvalPolicy = field(
        default=EvalPolicy.checkpoint,
        metadata=flag("checkpoint (TARGET), scripted (the experts) or replay (--dataset's actions)."),
    )
    checkpoint: str | None = field(  # run directory or checkpoint directory
        default=None,
        metadata=flag(
            "Run directory or checkpoint (omit with --policy scripted/replay).",
            argument=True,
            metavar="TARGET",
        ),
    )
    dataset: str | None = field(
        default=None, metadata=flag("replay: a dataset from `gaze-train sim record`.", path=True)
    )
    tasks: list[str] = field(default_factory=list)
    episodes_per_task: int = field(
        default=5,
        metadata=flag(
            "Episodes (seeds / init states) per task.",
            range=integer(0, note="replay: 0 = every recorded episode"),
        ),
    )
    workers: int = field(default=1, metadata=flag("Processes, each with its own renderer.", range=integer(1)))
    seed: int | None = field(
        default=None,
        metadata=flag("First seed (LIBERO: 0 = init state 0; robosuite: 100000).", range=integer(0)),
    )
    rotate: bool = field(
        default=False,
        metadata=flag(
            "Each training seed gets its own block of scenes: the first seed moves by the run's "
            "--seed x --episodes-per-task, so a recipe's seeds together cover more init states."
        ),
    )
    size: int | None = field(
        default=None, metadata=flag("Image size (the training dataset's).", range=integer(1))
    )
    render_quality: RenderQuality | None = field(
        default=None,
        metadata=flag("full or fast (the training dataset's; a trained policy is refused any other)."),
    )
    cameras: dict[str, str] | None = None
    control_freq: int = field(default=20, metadata=bounded(integer(1)))
    max_steps: int | None = field(
        default=None, metadata=flag("Step limit (scene default).", range=integer(1))
    )
    missing_view: str | None = field(
        default=None,
        metadata=flag("Blank this camera (scene name, e.g. robot0_eye_in_hand, or dataset key)."),
    )
    paraphrase: bool = field(default=False, metadata=flag("Rewrite instructions with verb substitutions."))
    perturb: Perturbation | None = field(
        default=None,
        metadata=flag("Dim and tint the scene's lights, or add Gaussian sensor noise (neither)."),
    )
    video_dir: str | None = field(
        default=None, metadata=flag("Write videos (attention overlaid) here.", path=True)
    )
    videos_per_task: int = field(
        default=1, metadata=flag("Episodes per task with a video.", range=integer(0))
    )
    device: str = "cpu"
    allow_overlap: bool = field(
        default=False,
        metadata=flag(
            "Evaluate even scenes the policy was trained on (refused otherwise; the result is marked)."
        ),
    )
    render_every_step: bool = field(
        default=False,
        metadata=flag(
            "Render the cameras on every step, also the frames the policy does not read (by default "
            "only the steps whose images it reads are rendered; the results are the same, only slower)."
        ),
    )

    def __post_init__(self) -> None:  # settings rebuilt from a dict (workers) or given as strings
        self.policy = choose(EvalPolicy, self.policy, "--policy")
        if self.perturb is not None:
            self.perturb = choose(Perturbation, self.perturb, "--perturb")
        if self.render_quality is not None:
            self.render_quality = choose(RenderQuality, self.render_quality, "--render-quality")

    def checked(self) -> EvalSettings:
        """These settings with the suite's tasks parsed, refused before anything runs when the policy
        lacks what it needs (what `gaze-train eval` runs)."""
        from gaze_train.sim.tasks import parse_suite

        self.check()
        if self.suite and not self.tasks:
            self.tasks = [str(t) for t in parse_suite(self.suite)]
        return self

    def check(self) -> None:
        """A trained policy needs its checkpoint, replay its dataset, the others a suite (replay runs the
        dataset's own tasks); a number out of its field's range is refused naming the flag."""
        settings_cli.check(self, ConfigError)
        if self.policy is EvalPolicy.checkpoint and self.checkpoint is None:
            raise ConfigError(NEEDS_CHECKPOINT)
        if self.policy is EvalPolicy.replay and self.dataset is None:
            raise ConfigError(NEEDS_DATASET)
        if self.policy is not EvalPolicy.replay and not self.suite:
            raise ConfigError("--suite is required (e.g. libero_spatial or robosuite:lift)")
        if self.video_dir and Path(self.video_dir).exists() and not Path(self.video_dir).is_dir():
            raise ConfigError(f"--video-dir {self.video_dir}: is a file; pass a folder for the videos")

    @property
    def checkpoint_dir(self) -> str:
        if self.checkpoint is None:
            raise ConfigError(NEEDS_CHECKPOINT)
        return self.checkpoint

    @property
    def dataset_dir(self) -> str:
        if self.dataset is None:
            raise ConfigError(NEEDS_DATASET)
        return self.dataset

    @property
    def renders(self) -> bool:
        """Whether scenes render images: a trained policy sees them, videos show them."""
        return self.policy is EvalPolicy.checkpoint or bool(self.video_dir)

    @property
    def protocol(self) -> str:
        parts = []
        if self.missing_view:
            parts.append(f"missing-{self.missing_view.split('.')[-1]}")
        if self.paraphrase:
            parts.append("paraphrase")
        if self.perturb:
            parts.append(self.perturb)
        return "+".join(parts) or "standard"

    @property
    def key(self) -> str:
        """Names the result file: one per suite and protocol, so other evaluations never overwrite it."""
        suite = self.suite or (f"replay-{Path(self.dataset).name}" if self.dataset else self.policy)
        return f"{re.sub(r'[^A-Za-z0-9_.]+', '-', suite).strip('-')}-{self.protocol}"


@dataclass
class EvalRun:
    """`gaze-train eval`'s options that are not evaluation settings: where the result goes, resuming."""

    output: Path | None = field(
        default=None, metadata=flag("Result folder (RUN_DIR/eval, else eval/).", show_default=False)
    )
    resume: bool = field(
        default=False,
        metadata=flag("Keep the finished episodes of an interrupted run of the same settings."),
    )
    stop_after: int | None = field(  # tests: interrupt after this many new episodes
        default=None, metadata=flag("Stop after this many new episodes.", hidden=True)
    )


def training_dataset(s: EvalSettings) -> str | None:
    """The dataset the policy learned from (replay: the replayed one)."""
    if s.policy is EvalPolicy.checkpoint and s.dataset is None:
        from gaze_train.checkpoint import run_config_of

        cfg = run_config_of(Path(s.checkpoint_dir))
        return cfg.dataset if cfg else None
    return s.dataset


def scene_defaults(s: EvalSettings) -> EvalSettings:
    """Image size, render quality, cameras and control rate of the dataset the policy learned from (when it
    was recorded here). A trained policy is never shown images rendered another way than its dataset's."""
    dataset = training_dataset(s)
    meta = SimMeta.read(dataset) if dataset is not None and SimMeta.exists(dataset) else None
    recorded_quality = meta.render_quality if meta is not None else RenderQuality.full
    if s.render_quality is None:
        s.render_quality = recorded_quality
    elif meta is not None and s.policy is EvalPolicy.checkpoint and s.render_quality != recorded_quality:
        raise ConfigError(
            f"--render-quality {s.render_quality}: the policy's dataset {dataset} was recorded with "
            f"{recorded_quality} rendering ({dataset}/meta/{SIM_META}); leave --render-quality out"
        )
    if s.size is None:
        s.size = DEFAULT_SIZE if meta is None else meta.size
    if s.cameras is None and meta is not None and meta.cameras:
        s.cameras = dict(meta.cameras)
    if meta is not None:
        s.control_freq = meta.control_freq
    return s
