"""Training items: a LeRobot dataset joined with its gaze sidecar on the global frame `index`.

Each item is
    images        [V, 3, S, S] float in [0, 1]   cameras in the sidecar's order, placed by the token geometry
    state         [D]                            raw (the policy normalises with the dataset's stats)
    action        [H, A], action_is_pad [H]      lerobot's `delta_timestamps` chunk and its padding mask
    task          str
    gaze          [V, P*P], gaze_valid [V]       sidecar rows (or uniform), present unless gaze is none
    index         int                            the global frame index

Two ways to get the same items:
- streaming (default): `LeRobotDataset.__getitem__`, which decodes the frames it needs; scales to any
  dataset size and to many DataLoader workers;
- `cache_frames=True`: every frame decoded once, sequentially, into RAM at the policy's resolution (uint8).
  For small datasets on CPU, where random-access decoding would dominate the step time. The test suite
  checks that both give the same items.

DataLoader workers are spawned, never forked: zarr's event loop and the video decoders do not survive a
fork. `TrainSet` therefore pickles as plain data and opens the dataset and sidecar lazily in each process.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from gaze_common.hub import stay_offline
from gaze_common.lerobot_io import EpisodeInfo, LeRobotReader
from gaze_common.patches import Geometry, uniform_patches
from gaze_common.process import loader_worker_init
from gaze_common.sidecar import GazeSidecar
from gaze_train.backbone_registry import BACKBONES
from gaze_train.config import ACTION_KEY, NO_GAZE, STATE_KEY, GazeSpec, PolicyConfig
from gaze_train.errors import ConfigError, RunError
from gaze_train.model.vision import to_canvas


@dataclass(frozen=True)
class DatasetInfo:
    """What the trainer needs to know about a dataset before building a policy for it."""

    reader: LeRobotReader
    tasks: dict[int, str]  # task_index -> instruction
    stats: dict[str, dict[str, np.ndarray]]
    state_dim: int
    action_dim: int
    keys: FeatureKeys

    @property
    def episodes(self) -> list[int]:
        return [ep.index for ep in self.reader.episodes]


def task_table(meta: Any) -> dict[int, str]:
    """task_index -> instruction, from lerobot's metadata (its `tasks` frame is indexed by the text)."""
    return {int(meta.tasks.loc[t, "task_index"]): str(t) for t in meta.tasks.index}


@dataclass(frozen=True)
class FeatureKeys:
    """The dataset's own names of the state and action features (`FitConfig.rename_map` applied)."""

    state: str = STATE_KEY
    action: str = ACTION_KEY

    @classmethod
    def of(cls, rename_map: dict[str, str]) -> FeatureKeys:
        source = {target: key for key, target in rename_map.items()}
        return cls(source.get(STATE_KEY, STATE_KEY), source.get(ACTION_KEY, ACTION_KEY))


# Other names recorders give state and action (LeRobot datasets converted from elsewhere), most common
# first; a dataset that uses one is refused with the --rename-map that reads it.
ALTERNATIVE_NAMES = {
    STATE_KEY: ("state", "observation.states", "states", "observation.joint_state", "observation.qpos",
                "qpos", "observation.proprio", "proprio", "robot_state", "observation.robot_state"),
    ACTION_KEY: ("actions", "action.joints", "joint_actions", "commands"),
}  # fmt: skip
_BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def feature_keys(root: str | Path, features: dict[str, Any], rename_map: dict[str, str]) -> FeatureKeys:
    """Where the dataset keeps state and action; a dataset without them is refused in one line that
    names the `--rename-map` to pass (or the dataset's features, when no common name is there)."""
    keys = FeatureKeys.of(rename_map)
    wanted = {STATE_KEY: keys.state, ACTION_KEY: keys.action}
    for target, key in wanted.items():
        if key != target and key not in features:
            raise ConfigError(f"--rename-map {key!r}: {root} has no such feature ({_own_features(features)})")
    missing = [t for t, key in wanted.items() if key not in features]
    if not missing:
        return keys
    names = " or ".join(repr(t) for t in missing)
    found = {t: next((a for a in ALTERNATIVE_NAMES[t] if a in features), None) for t in missing}
    if all(found.values()):
        fix = json.dumps({**rename_map, **{found[t]: t for t in missing}})
        theirs = " and ".join(repr(found[t]) for t in missing)
        raise ConfigError(
            f"{root}: the dataset has no {names} feature (it calls {'them' if len(missing) > 1 else 'it'} "
            f"{theirs}): pass --rename-map '{fix}'"
        )
    raise ConfigError(
        f"{root}: the dataset has no {names} feature ({_own_features(features)}); name its "
        f'own with --rename-map \'{{"DATASET_KEY": "{missing[0]}"}}\''
    )


def _own_features(features: dict[str, Any]) -> str:
    """The features a user could mean: not videos or images, not lerobot's bookkeeping columns."""
    own = [
        k for k, f in features.items() if k not in _BOOKKEEPING and f.get("dtype") not in ("video", "image")
    ]
    return f"its features: {', '.join(own)}" if own else "it has no feature but videos and indices"


def read_dataset(root: str | Path, rename_map: dict[str, str] | None = None) -> DatasetInfo:
    reader = LeRobotReader.open(root)
    # total_frames and fps against the data, and the data files read (their index columns): a damaged
    # parquet is named by `check_episode` before a run writes anything, not blamed on its videos mid-run.
    reader.check_data()
    meta = reader.meta
    keys = feature_keys(root, meta.features, rename_map or {})
    stats = {k: {s: np.asarray(v) for s, v in d.items()} for k, d in (meta.stats or {}).items()}
    for target, key in ((STATE_KEY, keys.state), (ACTION_KEY, keys.action)):
        if key in stats:  # the policy normalises by gaze-train's names
            stats[target] = stats[key]
    return DatasetInfo(
        reader=reader,
        tasks=task_table(meta),
        stats=stats,
        state_dim=int(np.prod(meta.features[keys.state]["shape"])),
        action_dim=int(np.prod(meta.features[keys.action]["shape"])),
        keys=keys,
    )


def split_episodes(
    episodes: list[int], n_val: int, seed: int, tasks: dict[int, tuple[str, ...]] | None = None
) -> tuple[list[int], list[int]]:
    """(train, held-out) episodes, stratified by task; n_val < 0 holds out about 10 % (at least 1 of 2+).

    `seed` is the split's own seed (`--split-seed`), not the training seed: every training seed and every
    arm of a comparison then trains on the same demonstrations, so the seed-to-seed spread of a recipe is
    the training's alone. The held-out count is shared out over the tasks (`tasks`: episode -> its
    instructions) in proportion to their sizes, the remainders by the seed; a task gives up its last
    demonstration only when more are asked to be held out than there are tasks with two or more.
    """
    if n_val < 0:
        n_val = max(1, round(0.1 * len(episodes))) if len(episodes) >= 2 else 0
    if n_val >= len(episodes):
        raise ConfigError(f"cannot hold out {n_val} of {len(episodes)} episodes and still train")
    rng = np.random.default_rng(seed)
    strata: dict[tuple[str, ...], list[int]] = {}
    for e in episodes:
        strata.setdefault((tasks or {}).get(e, ()), []).append(e)
    groups = list(strata.values())
    share = [n_val * len(g) / len(episodes) for g in groups]
    # the remainders one at a time: largest first, ties in the seed's order
    order = sorted(range(len(groups)), key=lambda i: (-(share[i] - int(share[i])), rng.random()))
    # Each task keeps at least one training demonstration; only when more are asked to be held out than
    # that allows (one demonstration per task, say) does the rest come from any task.
    counts = [min(int(x), len(g) - 1) for x, g in zip(share, groups, strict=True)]
    for keep in (1, 0):
        while sum(counts) < n_val and any(c < len(g) - keep for c, g in zip(counts, groups, strict=True)):
            for i in order:
                if sum(counts) < n_val and counts[i] < len(groups[i]) - keep:
                    counts[i] += 1
    val = sorted(
        e
        for group, k in zip(groups, counts, strict=True)
        for e in (group[i] for i in rng.permutation(len(group))[:k])
    )
    return [e for e in episodes if e not in val], val


@dataclass(frozen=True)
class ItemSpec:
    """Plain data that fully describes a `TrainSet` (what spawned workers receive)."""

    root: str
    episodes: tuple[int, ...]
    cameras: tuple[str, ...]
    chunk: int
    image_size: int
    grid: int
    geometry: Geometry
    gaze: GazeSpec = NO_GAZE
    video_backend: str = "pyav"
    antialias: bool = True  # the backbone's resize filter (registry.BackboneEntry.antialias)
    keys: FeatureKeys = FeatureKeys()  # the dataset's names of state and action

    def __post_init__(self) -> None:
        object.__setattr__(self, "gaze", GazeSpec.parse(self.gaze))  # frozen; a string is parsed once

    @classmethod
    def of(
        cls,
        policy: PolicyConfig,
        root: str | Path,
        episodes: list[int],
        gaze: GazeSpec | str | Path = NO_GAZE,
        video_backend: str = "pyav",
        keys: FeatureKeys = FeatureKeys(),
    ) -> ItemSpec:
        """The items `policy` trains on or is measured on: its cameras, chunk and token grid."""
        return cls(
            root=str(root),
            episodes=tuple(episodes),
            cameras=tuple(policy.cameras),
            chunk=policy.chunk,
            image_size=policy.image_size,
            grid=policy.grid,
            geometry=policy.geometry,
            gaze=GazeSpec.parse(gaze),
            video_backend=video_backend,
            antialias=BACKBONES[policy.backbone].antialias,
            keys=keys,
        )


class TrainSet(Dataset):
    def __init__(self, spec: ItemSpec, reader: LeRobotReader, cache_frames: bool = False):
        self.spec = spec
        self.reader_dict = reader.to_dict()
        self.fps = reader.fps
        eps = [reader.episode(e) for e in sorted(spec.episodes)]
        self.indices = np.concatenate([np.arange(ep.from_index, ep.to_index) for ep in eps])
        # (first item, episode, its video files): what a decoding failure names
        self._episode_files = [
            (int(start), ep.index, [ep.video_files[c] for c in spec.cameras if c in ep.video_files])
            for start, ep in zip(np.cumsum([0] + [ep.length for ep in eps[:-1]]), eps, strict=True)
        ]
        self._uniform = None
        if spec.gaze.is_uniform:
            self._uniform = np.stack(
                [
                    uniform_patches((c.height, c.width), spec.grid, spec.geometry)
                    for c in map(reader.camera, spec.cameras)
                ]
            )
        self._lerobot: Any = None  # lerobot's LeRobotDataset, opened in the process that reads
        self._sidecar: GazeSidecar | None = None
        self._sidecar_order: list[int] = []
        self._cache: dict[str, Any] | None = self._decode_all(reader, eps) if cache_frames else None

    def __len__(self) -> int:
        return len(self.indices)

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_lerobot"] = state["_sidecar"] = None  # reopened lazily in the worker
        return state

    # --- items ------------------------------------------------------------------------------------------

    def __getitem__(self, i: int) -> dict[str, Any]:
        item = self._cached_item(self._cache, i) if self._cache is not None else self._streamed_item(i)
        if self.spec.gaze.is_uniform:
            item["gaze"] = torch.from_numpy(self._uniform)
            item["gaze_valid"] = torch.ones(len(self.spec.cameras), dtype=torch.bool)
        elif self.spec.gaze.sidecar_path is not None:
            patches, valid = self.sidecar.rows([int(item["index"])])
            order = self._sidecar_order
            item["gaze"] = torch.from_numpy(np.ascontiguousarray(patches[0, order]))
            item["gaze_valid"] = torch.from_numpy(np.ascontiguousarray(valid[0, order]))
        return item

    def _streamed_item(self, i: int) -> dict[str, Any]:
        try:
            raw = self.lerobot[i]
        except Exception as exc:  # lerobot's decoders raise av / torchcodec / FrameTimestampError types
            start, episode, files = next(e for e in reversed(self._episode_files) if e[0] <= i)
            detail = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            raise RunError(
                f"episode {episode} (frame {i - start}) cannot be read from {', '.join(files) or 'its data'}"
                f" ({type(exc).__name__}: {detail[:200]}); the file is damaged or truncated: re-encode or "
                "restore it (gaze-prep annotate decodes every frame and names the episodes it cannot), "
                "then continue with --resume"
            ) from exc
        size, geometry = self.spec.image_size, self.spec.geometry
        return {
            "images": torch.stack(
                [to_canvas(raw[c], size, geometry, self.spec.antialias) for c in self.spec.cameras]
            ),
            "state": raw[self.spec.keys.state].float(),
            "action": raw[self.spec.keys.action].float(),
            "action_is_pad": raw[f"{self.spec.keys.action}_is_pad"],
            "task": raw["task"],
            "index": int(raw["index"]),
        }

    def _cached_item(self, c: dict[str, Any], i: int) -> dict[str, Any]:
        # lerobot's rule for a chunk past the episode's end: repeat the last frame, mark it padded.
        steps = i + np.arange(self.spec.chunk)
        last = c["episode_end"][i] - 1
        return {
            "images": torch.from_numpy(c["images"][i]).float() / 255.0,
            "state": torch.from_numpy(c["state"][i]),
            "action": torch.from_numpy(c["action"][np.minimum(steps, last)]),
            "action_is_pad": torch.from_numpy(steps > last),
            "task": c["tasks"][c["task_index"][i]],
            "index": int(self.indices[i]),
        }

    # --- lazily opened resources ------------------------------------------------------------------------

    @property
    def lerobot(self) -> Any:
        if self._lerobot is None:
            stay_offline()
            from lerobot.datasets.lerobot_dataset import LeRobotDataset

            root = Path(self.spec.root)
            self._lerobot = LeRobotDataset(
                f"local/{root.name}",
                root=root,
                episodes=sorted(self.spec.episodes),
                delta_timestamps={self.spec.keys.action: [k / self.fps for k in range(self.spec.chunk)]},
                video_backend=self.spec.video_backend,
            )
        return self._lerobot

    @property
    def sidecar(self) -> GazeSidecar:
        if self._sidecar is None:
            path = self.spec.gaze.sidecar_path
            if path is None:
                raise ConfigError(f"items with gaze {self.spec.gaze} have no sidecar")
            sidecar = GazeSidecar(path)
            self._sidecar, self._sidecar_order = (
                sidecar,
                [sidecar.cameras.index(c) for c in self.spec.cameras],
            )
        return self._sidecar

    def _decode_all(self, reader: LeRobotReader, eps: list[EpisodeInfo]) -> dict[str, Any]:
        tasks = task_table(reader.meta)
        images, state, action, task_index, episode_end = [], [], [], [], []
        offset = 0
        for ep in eps:
            table = reader.episode_table(ep)
            state.append(
                np.stack(table[self.spec.keys.state].to_numpy(zero_copy_only=False)).astype(np.float32)
            )
            actions = table[self.spec.keys.action].to_numpy(zero_copy_only=False)
            action.append(np.stack(actions).astype(np.float32))
            task_index.append(table["task_index"].to_numpy())
            views = []
            for cam in self.spec.cameras:
                frames = np.concatenate(list(reader.iter_frames(ep, cam)))
                x = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0
                canvas = to_canvas(x, self.spec.image_size, self.spec.geometry, self.spec.antialias)
                views.append((canvas * 255.0).round().clamp(0, 255).to(torch.uint8).numpy())
            images.append(np.stack(views, axis=1))
            offset += ep.length
            episode_end.append(np.full(ep.length, offset))
        return {
            "images": np.concatenate(images),
            "state": np.concatenate(state),
            "action": np.concatenate(action),
            "task_index": np.concatenate(task_index),
            "episode_end": np.concatenate(episode_end),
            "tasks": tasks,
        }


class StreamBatches(Sampler[list[int]]):
    """An endless, seeded stream of batches: epoch permutations laid end to end, cut every `batch_size`.

    Global batch k depends only on (seed, k). A process yields global batches start, start + stride,
    ...; with `start = step * world + rank` and `stride = world`, the processes of a DDP run split the
    stream and a resumed run sees exactly the batches the uninterrupted run would have seen.
    """

    def __init__(self, n: int, batch_size: int, seed: int, start: int = 0, stride: int = 1):
        if n == 0:
            raise ConfigError("no training frames (empty episode selection)")
        self.n, self.batch_size, self.seed, self.start, self.stride = n, batch_size, seed, start, stride
        self._epoch: tuple[int, np.ndarray] | None = None

    def _perm(self, epoch: int) -> np.ndarray:
        if self._epoch is None or self._epoch[0] != epoch:
            self._epoch = (epoch, np.random.default_rng([self.seed, epoch]).permutation(self.n))
        return self._epoch[1]

    def batch(self, k: int) -> list[int]:
        """Global batch k."""
        out: list[int] = []
        pos = k * self.batch_size
        while len(out) < self.batch_size:
            epoch, offset = divmod(pos, self.n)
            take = self._perm(epoch)[offset : offset + self.batch_size - len(out)]
            out.extend(int(i) for i in take)
            pos += len(take)
        return out

    def __iter__(self) -> Iterator[list[int]]:
        k = self.start
        while True:
            yield self.batch(k)
            k += self.stride

    def __len__(self) -> int:  # endless; DataLoader only needs a number for its bookkeeping
        return 1 << 62


def make_loader(dataset: TrainSet, sampler: Sampler, num_workers: int) -> DataLoader:
    return DataLoader(
        dataset,
        batch_sampler=sampler,
        num_workers=num_workers,
        multiprocessing_context="spawn" if num_workers > 0 else None,
        persistent_workers=num_workers > 0,
        pin_memory=torch.cuda.is_available(),
        prefetch_factor=4 if num_workers > 0 else None,
        worker_init_fn=loader_worker_init if num_workers > 0 else None,  # workers end with a killed fit
        # Its own generator: iterating the loader must not draw from the global RNG a resume restores.
        generator=torch.Generator(),
    )


def fixed_batches(n: int, batch_size: int, count: int, seed: int) -> list[list[int]]:
    """The same `count` batches every time (held-out metrics comparable across steps and runs)."""
    order = np.random.default_rng([seed, 7919]).permutation(n)
    return [order[i : i + batch_size].tolist() for i in range(0, min(n, count * batch_size), batch_size)]


def check_gaze_option(gaze: GazeSpec) -> None:
    path = gaze.sidecar_path
    if path is not None and not path.exists():
        raise ConfigError(f"--gaze {gaze}: expected none, uniform or a sidecar directory (no such path)")
