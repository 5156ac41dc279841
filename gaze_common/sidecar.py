"""The gaze sidecar on disk, read: the format's constants, the reader and its checks.

`data_specs/gaze-sidecar.md` is the contract. This module is all a trainer needs (`gaze_train`, the
lerobot plugin): `GazeSidecar` opens a complete sidecar, returns rows by global dataset `index`, and
`GazeSidecar.check_fits` is the one answer to "does this sidecar fit this policy and this dataset?".
Writing lives in `sidecar_write` (staging of finished episodes, consolidation), the full spec check of
`gaze-prep validate` in `sidecar_validate`; neither is imported here.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from gaze_common.backbones import annotate_flags
from gaze_common.episodes import format_episodes
from gaze_common.errors import SidecarError, SidecarMismatchError
from gaze_common.lerobot_io import fingerprint_digest

if TYPE_CHECKING:
    import zarr

    from gaze_common.lerobot_io import LeRobotReader

SPEC_VERSION = "1.3"
MANIFEST = "manifest.json"
ZARR = "gaze.zarr"
FRAMES = "frames.parquet"
EPISODES = "episodes.parquet"
WORK = ".work"
ROWS_PER_CHUNK = 4096


# ---------------------------------------------------------------------------------------------- reader
class GazeSidecar:
    """A complete sidecar opened for reading.

    Rows are fetched by global dataset `index`. Small sidecars (under `cache_bytes`) are read into memory
    once, at the first `rows` call; larger ones are read chunk-wise through zarr.
    """

    def __init__(self, path: str | Path, cache_bytes: int = 1 << 30):
        self.path = Path(path)
        manifest_path = self.path / MANIFEST
        if not manifest_path.is_file():
            if (self.path / WORK).exists():
                raise SidecarError(
                    f"{self.path}: incomplete sidecar (a job is running or was interrupted); "
                    "rerun the same annotate command to finish it"
                )
            raise SidecarError(f"{self.path}: not a gaze sidecar (no {MANIFEST})")
        try:
            self.manifest: dict[str, Any] = json.loads(manifest_path.read_text())
        except json.JSONDecodeError as exc:
            raise SidecarError(f"{manifest_path}: invalid JSON ({exc})")
        if not isinstance(self.manifest, dict):
            raise SidecarError(f"{manifest_path}: not a JSON object; re-run gaze-prep annotate --overwrite")
        version = str(self.manifest.get("spec_version", "?"))
        if version.split(".")[0] != SPEC_VERSION.split(".")[0]:
            raise SidecarError(
                f"{manifest_path}: spec version {version}, this reader supports {SPEC_VERSION}"
            )
        import zarr

        try:
            self._group = zarr.open_group(str(self.path / ZARR), mode="r")
            self._patches = _open_array(self._group, "patches")
            self._valid = _open_array(self._group, "valid")
        except Exception as exc:  # zarr raises several types for a missing or broken store
            raise SidecarError(f"{self.path / ZARR}: cannot open the gaze arrays ({exc})")
        try:
            self.cameras: list[str] = [c["key"] for c in self.manifest["cameras"]]
            self.grid: int = int(self.manifest["patches"]["grid"])
            self.geometry: str = self.manifest["patches"]["geometry"]
            total = int(self.manifest["dataset"]["total_frames"])
        except (KeyError, TypeError, ValueError) as exc:
            raise SidecarError(
                f"{manifest_path}: a required field is missing or malformed ({exc}); "
                "gaze-prep validate names it; re-run gaze-prep annotate --overwrite"
            )
        self._check_shapes(total)
        # Read into memory on the first `rows` call, not here: opening a sidecar to check its manifest
        # (the trainer does that before it reads any row) must not load the arrays.
        self._cache_wanted = self._patches.nbytes <= cache_bytes
        self._cache: tuple[np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return self._patches.shape[0]

    def _check_shapes(self, total: int) -> None:
        """The arrays must have the shape the manifest describes: an edited grid, camera list or frame
        count would otherwise surface as a shape error deep inside a trainer."""
        expected = {
            "patches": ((total, len(self.cameras), self.grid**2), np.float32),
            "valid": ((total, len(self.cameras)), np.bool_),
        }
        for name, array in (("patches", self._patches), ("valid", self._valid)):
            shape, dtype = expected[name]
            if array.shape != shape or array.dtype != dtype:
                raise SidecarError(
                    f"{self.path / ZARR}: array {name} is {array.shape} {array.dtype}, the manifest "
                    f"describes {shape} {np.dtype(dtype)} ({len(self.cameras)} cameras, grid "
                    f"{self.grid}, {total} frames); the manifest or the arrays were edited; re-run "
                    "gaze-prep annotate --overwrite"
                )

    def read(self, name: str, selection: Any) -> np.ndarray:
        """Rows of one stored array, a damaged chunk (a codec error from zarr) as one line naming it."""
        array = {"patches": self._patches, "valid": self._valid}.get(name) or _open_array(self._group, name)
        try:
            if isinstance(selection, slice):
                return np.asarray(array[selection])
            return np.asarray(array.oindex[np.asarray(selection, dtype=np.int64)])
        except Exception as exc:  # zarr / numcodecs raise RuntimeError, ValueError... for a bad chunk
            raise SidecarError(self._damaged_message(name, selection, exc)) from exc

    def _damaged_message(self, name: str, selection: Any, exc: Exception) -> str:
        rows = np.arange(len(self))[selection] if isinstance(selection, slice) else np.asarray(selection)
        where = ""
        if len(rows):
            episode, _ = self.locate(int(rows.min()))
            last, _ = self.locate(int(rows.max()))
            episodes = f"episode {episode}" if episode == last else f"episodes {episode}..{last}"
            where = f" rows {int(rows.min())}..{int(rows.max())} ({episodes})"
        return (
            f"{self.path / ZARR / name}:{where} cannot be read, a chunk is damaged "
            f"({type(exc).__name__}: {exc}); re-run gaze-prep annotate --overwrite"
        )

    def check_has_valid(
        self, cameras: list[str] | None = None, index_ranges: list[tuple[int, int]] | None = None
    ) -> dict[str, float]:
        """Refuse the sidecar if one of `cameras` (default: all) has no valid frame in the `[from, to)`
        ranges (default: all rows); else return each camera's valid fraction there.

        A sidecar with no valid frame is all uniform rows: training on it is training without gaze,
        and an overlap over it is undefined. Reads `valid` chunk by chunk (it is small)."""
        keys = list(cameras or self.cameras)
        unknown = [k for k in keys if k not in self.cameras]
        if unknown:
            raise SidecarError(
                f"{self.path}: no gaze for camera(s) {', '.join(unknown)} (it has {', '.join(self.cameras)})"
            )
        columns = [self.cameras.index(k) for k in keys]
        counts = np.zeros(len(columns), np.int64)
        rows = 0
        for lo, hi in index_ranges or [(0, len(self))]:
            for start in range(lo, hi, ROWS_PER_CHUNK):
                block = self.read("valid", slice(start, min(hi, start + ROWS_PER_CHUNK)))
                counts += block[:, columns].sum(axis=0)
                rows += len(block)
        empty = [k for k, n in zip(keys, counts, strict=True) if n == 0]
        if empty:
            scope = "in the frames used" if index_ranges else f"in its {rows} frames"
            raise SidecarError(
                f"{self.path}: camera(s) {', '.join(empty)} have no valid gaze frame {scope} (every row "
                "is the uniform fallback: the source found no gaze, or the valid array was lost); "
                "re-annotate with a source or options that give gaze (gaze-prep inspect shows coverage), "
                "or leave those cameras out"
            )
        return {k: float(n / rows) if rows else 0.0 for k, n in zip(keys, counts, strict=True)}

    def check_dataset(self, fingerprint: dict[str, Any]) -> None:
        """Refuse a dataset this sidecar was not computed for, naming what differs.

        Spec 1.0 manifests have no `episode_ranges`; their ranges are read from episodes.parquet, which
        has always recorded them, so older sidecars get the same check."""
        mine = dict(self.manifest["dataset"])
        recorded = "episode_ranges" in mine
        if not recorded:
            table = self.episodes()
            mine["episode_ranges"] = [
                [int(a), int(b)]
                for a, b in zip(table["from_index"].to_pylist(), table["to_index"].to_pylist(), strict=True)
            ]
        for field, what in [
            ("codebase_version", "LeRobot format version"),
            ("fps", "fps"),
            ("total_frames", "number of frames"),
            ("total_episodes", "number of episodes"),
            ("episode_lengths", "episode lengths"),
            ("episode_ranges", "episode index ranges"),
            ("cameras", "cameras or frame sizes"),
        ]:
            if mine.get(field) != fingerprint.get(field):
                detail = _first_difference(mine.get(field), fingerprint.get(field))
                raise SidecarMismatchError(
                    f"{self.path}: sidecar does not match the dataset: {what} differ ({detail}); it was "
                    "made for another dataset, or this one changed since annotation; annotate this "
                    "dataset (gaze-prep annotate --overwrite) or pass the sidecar of this dataset"
                )
        # The digest covers the fields the writer recorded (a 1.0 digest has no ranges in it).
        body = {k: v for k, v in fingerprint.items() if k in mine and (recorded or k != "episode_ranges")}
        if mine.get("digest") != fingerprint_digest(body):
            raise SidecarMismatchError(
                f"{self.path}: sidecar does not match the dataset (fingerprint digest differs)"
            )

    def check_fits(
        self,
        dataset: LeRobotReader,
        cameras: Sequence[str],
        grid: int,
        geometry: str,
        frames: Sequence[tuple[int, int]] | None = None,
        instead: str = "",
        policy: str | None = None,
    ) -> dict[str, float]:
        """The one answer to "does this sidecar fit this policy and this dataset?", asked by every
        trainer (`gaze-train fit`, `gaze-train overlap`, the lerobot plugin) before it reads a row.

        Refuses, naming the sidecar and the dataset: a sidecar of another dataset (its fingerprint:
        frames, episode ranges, cameras...), a policy camera the dataset lacks (a run of another
        dataset: no annotation can add it), no gaze for one of the policy's `cameras` (dataset keys),
        patches on another token grid or geometry than the policy's `grid` x `grid` `geometry` (with
        the `gaze-prep annotate` command that makes the right ones; `instead`, when given, is the
        trainer's own alternative, e.g. "or train with --grid 8"; `policy`, the backbone's name, lets it
        say `--for-policy NAME`), a row that is not a distribution
        (NaN, negative, not summing to 1: it would train NaN weights), and a camera without one valid
        gaze frame in `frames` (`[from, to)` index ranges, default all: its KL would be a constant).
        Returns each camera's valid fraction in `frames`."""
        root = dataset.root
        try:
            self.check_dataset(dataset.fingerprint())
        except SidecarMismatchError as exc:
            raise SidecarMismatchError(f"{exc} (the dataset: {root})") from None
        has = [cam.key for cam in dataset.cameras]
        absent = [c for c in cameras if c not in has]
        if absent:  # no annotation can add them: the policy came from another dataset, or renamed keys
            raise SidecarMismatchError(
                f"{root}: the policy reads camera(s) {', '.join(absent)}, which this dataset does not have "
                f"(it has {', '.join(has)}); give the dataset the policy was "
                "trained on, or train with this dataset's cameras"
            )
        missing = [c for c in cameras if c not in self.cameras]
        if missing:
            raise SidecarMismatchError(
                f"{self.path}: no gaze for camera(s) {', '.join(missing)} of the policy (the sidecar has "
                f"{', '.join(self.cameras)}); annotate them: gaze-prep annotate {root} --cameras "
                f"{','.join(cameras)} --overwrite"
            )
        if self.grid != grid or str(self.geometry) != str(geometry):
            raise SidecarMismatchError(
                f"{self.path}: gaze patches are {self.grid}x{self.grid} {self.geometry}, the policy "
                f"tokenises each camera as {grid}x{grid} {geometry}; re-run gaze-prep annotate {root} "
                f"{annotate_flags(grid, geometry, policy)} (with the same --source) --overwrite"
                + (f", {instead}" if instead else "")
            )
        self.check_rows()
        return self.check_has_valid(list(cameras), None if frames is None else list(frames))

    def rows(self, indices: np.ndarray | list[int] | slice) -> tuple[np.ndarray, np.ndarray]:
        """(patches `[k, C, P*P]`, valid `[k, C]`) for global dataset indices.

        Rows that are not distributions (NaN, negative, not summing to 1) are refused, never returned:
        a trainer fed one would learn NaN weights."""
        if self._cache is None and self._cache_wanted:
            self._cache = (self.read("patches", slice(None)), self.read("valid", slice(None)))
        if self._cache is not None:
            patches, valid = self._cache[0][indices], self._cache[1][indices]
        else:
            patches, valid = self.read("patches", indices), self.read("valid", indices)
        bad = not_distributions(patches)
        if bad.any():
            row, cam = np.argwhere(bad)[0]
            at = np.arange(len(self))[indices][row] if isinstance(indices, slice) else indices[row]
            raise SidecarError(self._bad_row_message(int(at), int(cam), patches[row, cam]))
        return patches, valid

    def check_rows(self, index_ranges: list[tuple[int, int]] | None = None) -> None:
        """Refuse the sidecar if any row in `[from, to)` ranges (default: all) is not a distribution,
        naming the first one. Reads chunk by chunk, so it works on sidecars larger than memory."""
        for lo, hi in index_ranges or [(0, len(self))]:
            for start in range(lo, hi, ROWS_PER_CHUNK):
                block = self.read("patches", slice(start, min(hi, start + ROWS_PER_CHUNK)))
                bad = not_distributions(block)
                if bad.any():
                    row, cam = np.argwhere(bad)[0]
                    count = int(bad.any(axis=1).sum())
                    message = self._bad_row_message(start + int(row), int(cam), block[row, cam])
                    raise SidecarError(f"{message} ({count} such rows in frames {start}..)")

    def locate(self, index: int) -> tuple[int, int]:
        """(episode_index, frame_index) of a global dataset index, from episodes.parquet."""
        table = self.table(EPISODES, ["episode_index", "from_index", "to_index"])
        for ep, lo, hi in zip(*(table[c].to_pylist() for c in table.column_names), strict=True):
            if lo <= index < hi:
                return int(ep), index - int(lo)
        return -1, -1

    def _bad_row_message(self, index: int, cam: int, row: np.ndarray) -> str:
        episode, frame = self.locate(index)
        where = f"episode {episode} frame {frame} (index {index})" if episode >= 0 else f"index {index}"
        return (
            f"{self.path}: gaze of {where}, camera {self.cameras[cam]} is not a distribution "
            f"({describe_row(row)}); re-run gaze-prep annotate --overwrite (gaze-prep validate lists "
            "every bad row)"
        )

    def identity(self) -> str:
        """The gaze this sidecar holds, as one digest (`"sha256:..."` of its `patches` and `valid`
        checksums), checked first against the arrays (`verify_checksums`). A run records it and refuses
        to resume, measure or export against a sidecar with another (the path alone says nothing: a
        sidecar can be re-annotated in place)."""
        checksums = self.verify_checksums()
        text = ";".join(f"{name}={checksums[name]}" for name in IDENTITY_ARRAYS)
        return "sha256:" + hashlib.sha256(text.encode()).hexdigest()

    def check_identity(self, recorded: str | None, where: str | Path) -> str:
        """This sidecar's identity, refused if a run recorded another one (`recorded`, from `where`):
        the one line of resume, overlap, export and the plugin for gaze that is not what a run trained
        on. An empty `recorded` (a run from before identities were recorded) accepts any."""
        found = self.identity()
        if recorded and recorded != found:
            raise SidecarMismatchError(
                f"{self.path}: not the gaze the run trained on ({identity_change(recorded, found, f'in {where}')}); "
                "use the sidecar it trained on, or train a new run on this one"
            )
        return found

    def verify_checksums(self) -> dict[str, str]:
        """The checksums of `patches` and `valid`, recomputed and compared with the manifest's (spec 1.2;
        a sidecar from before records none and gets the recomputed ones). A mismatch (rows reordered or
        rolled, cameras swapped, values edited) is refused in one line. Verified once per process: the
        result is cached keyed on the size and mtime of the manifest and every file of the arrays."""
        key = self._files_key()
        cached = _VERIFIED.get(key)
        if cached is not None:
            return cached
        digests = ArrayDigests(list(IDENTITY_ARRAYS))
        for start in range(0, len(self), ROWS_PER_CHUNK):
            for name in IDENTITY_ARRAYS:
                digests.update(name, self.read(name, slice(start, start + ROWS_PER_CHUNK)))
        computed = digests.as_dict()
        recorded = self.manifest.get("checksums") or {}
        changed = [n for n in IDENTITY_ARRAYS if n in recorded and recorded[n] != computed[n]]
        if changed:
            raise SidecarError(
                f"{self.path}: {' and '.join(changed)} differ from the checksums in {MANIFEST} (rows "
                "reordered, cameras swapped or values changed since annotation); re-run gaze-prep "
                "annotate --overwrite (gaze-prep validate says more)"
            )
        _VERIFIED[key] = computed
        return computed

    def _files_key(self) -> tuple[Any, ...]:
        files = [self.path / MANIFEST, *sorted(p for p in (self.path / ZARR).rglob("*") if p.is_file())]
        stats = [(str(p.relative_to(self.path)), *_size_mtime(p)) for p in files]
        return (str(self.path.resolve()), tuple(stats))

    def heatmaps(self, indices: slice) -> np.ndarray | None:
        if "heatmaps" not in self._group:
            return None
        return self.read("heatmaps", indices)

    def frames(self) -> pa.Table:
        return self.table(FRAMES)

    def episodes(self) -> pa.Table:
        return self.table(EPISODES)

    def annotated(self) -> list[int]:
        """The episodes this sidecar holds gaze for (status ok: not left out by --episodes, not failed)."""
        table = self.episodes()
        return [
            e
            for e, st in zip(table["episode_index"].to_pylist(), table["status"].to_pylist(), strict=True)
            if st == "ok"
        ]

    def check_annotated(self, episodes: list[int]) -> None:
        """Refuse, in one line, episodes this sidecar holds no gaze for (drawn, they show no gaze at all)."""
        have = set(self.annotated())
        missing = [e for e in episodes if e not in have]
        if missing:
            more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
            raise SidecarError(
                f"{self.path}: episode {missing[0]}{more} was not annotated here (it holds gaze for episodes "
                f"{format_episodes(sorted(have))}); choose among those, or annotate again with that episode"
            )

    def table(self, name: str, columns: list[str] | None = None) -> pa.Table:
        """One of the sidecar's Parquet tables; a missing or damaged file is one SidecarError line."""
        try:
            return pq.read_table(self.path / name, columns=columns)
        except (OSError, pa.ArrowException) as exc:
            raise SidecarError(
                f"{self.path / name}: cannot be read ({str(exc).splitlines()[0][:200]}); the sidecar is "
                "damaged: re-run gaze-prep annotate --overwrite"
            ) from exc


# The arrays a trainer reads, whose checksums make a sidecar's identity (heatmaps are for figures only).
IDENTITY_ARRAYS = ("patches", "valid")
# sidecar files' (path, sizes, mtimes) -> verified checksums, for this process (GazeSidecar.verify_checksums)
_VERIFIED: dict[tuple[Any, ...], dict[str, str]] = {}


def short_identity(identity: str) -> str:
    """A gaze identity as refusals print it: the first 12 hex digits."""
    return identity.removeprefix("sha256:")[:12]


def identity_change(recorded: str, found: str, where: str) -> str:
    """The words every refusal uses for a sidecar holding other gaze than a run recorded (`where`: where
    the recorded identity comes from, e.g. "in RUN/config.json")."""
    was, now = short_identity(recorded), short_identity(found)
    return f"gaze identity {was} {where}, the sidecar's {now}: re-annotated or edited since"


def gaze_changed(path: Path, recorded: str, where: str) -> str:
    """Why the sidecar at `path` no longer holds the gaze `recorded` ("" while it does): its identity
    differs (`identity_change`), or it cannot be read: removed, half rewritten, edited against its own
    checksums, or a file gone between listing and reading it (a sidecar being replaced)."""
    try:
        found = GazeSidecar(path).identity()
    except SidecarError as exc:
        return str(exc).removeprefix(f"{path}: ")
    except OSError as exc:
        return f"{type(exc).__name__}: {exc}"
    return "" if found == recorded else identity_change(recorded, found, where)


def _size_mtime(path: Path) -> tuple[int, int]:
    st = path.stat()
    return st.st_size, st.st_mtime_ns


def _open_array(group: zarr.Group, name: str) -> zarr.Array:
    import zarr

    node = group[name]
    if not isinstance(node, zarr.Array):
        raise SidecarError(f"{name} is a group, not an array")
    return node


def not_distributions(patches: np.ndarray) -> np.ndarray:
    """`[..., C]` mask of rows of `patches [..., C, P*P]` that break the spec: non-finite, negative, or
    not summing to 1 within 1e-4."""
    sums = patches.sum(axis=-1, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return ~np.isfinite(sums) | (np.abs(sums - 1) > 1e-4) | (patches.min(axis=-1, initial=0.0) < 0)


def describe_row(row: np.ndarray) -> str:
    if not np.isfinite(row).all():
        return f"{int((~np.isfinite(row)).sum())} non-finite values"
    if row.min() < 0:
        return f"negative values, min {row.min():.3g}"
    return f"sum {row.sum(dtype=np.float64):.6f}"


def _first_difference(a: Any, b: Any) -> str:
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            if x != y:
                return f"episode {i}: sidecar {x}, dataset {y}"
    return f"sidecar {a}, dataset {b}"


class ArrayDigests:
    """SHA-256 of arrays fed row block by row block, in row order: the same digest however the
    array is chunked (the bytes are little-endian C order, as the spec defines)."""

    def __init__(self, names: list[str]):
        self.hashes = {name: hashlib.sha256() for name in names}

    def update(self, name: str, block: np.ndarray) -> None:
        data = np.ascontiguousarray(block, dtype=block.dtype.newbyteorder("<"))
        self.hashes[name].update(data.view(np.uint8).reshape(-1))

    def hexdigest(self, name: str) -> str:
        return "sha256:" + self.hashes[name].hexdigest()

    def as_dict(self) -> dict[str, str]:
        return {name: self.hexdigest(name) for name in self.hashes}
