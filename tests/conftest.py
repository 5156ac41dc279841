"""Fixtures: real LeRobot v3.0 datasets only (their builders are in `tests/support/datasets.py`).

- `tiny_dataset`: a private copy of the tiny four-episode, two-camera dataset.
- `lingzu`: a writable copy of ../shared/datasets/lingzu-teleop-5ep.
- `pick_recording`: two scripted `pick` episodes, only read (modules annotate copies of it).
- `libero_recording`: a scripted LIBERO-Spatial task-1 demonstration, only read.

The two read-only ones are built once per test run, also under `make test`'s two xdist workers
(`built_once`). With `--dist loadgroup` (pyproject.toml) the hook below decides which tests share a
worker and in what order the workers take them.
"""

from __future__ import annotations

import fcntl
import logging
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from gaze_common.hub import stay_offline
from gaze_common.process import normal_scheduling
from tests.support.datasets import LINGZU, build_tiny_dataset, record_libero_args
from tests.support.rendering import require_gl

stay_offline()  # no test may download weights or data

SLOW_COST, OTHER_COST = 60, 5  # rough seconds, for the order only (slow tests take 30-170 s)


def pytest_collection_modifyitems(config, items):
    """On xdist workers: the tests of a module that use one of its module-scoped fixtures form one group,
    so that `--dist loadgroup` sends them to one worker and the fixture is built once (otherwise a
    module's tests alternate between the workers and both build it). Groups and single tests are then
    ordered by cost, largest first, so that the two workers finish together instead of one running a
    2-minute test alone at the end."""
    if not hasattr(config, "workerinput"):  # only the workers' collection order feeds the scheduler
        return
    units: dict[str, list[int]] = {}
    cost: dict[str, int] = {}
    for index, item in enumerate(items):
        defs = item._fixtureinfo.name2fixturedefs.values()
        if any(d and d[-1].scope in ("module", "package") for d in defs):
            unit = item.nodeid.split("::")[0]
            item.add_marker(pytest.mark.xdist_group(unit))
        else:
            unit = item.nodeid
        units.setdefault(unit, []).append(index)
        cost[unit] = cost.get(unit, 0) + (SLOW_COST if item.get_closest_marker("slow") else OTHER_COST)
    order = sorted(units, key=lambda unit: (-cost[unit], units[unit][0]))
    items[:] = [items[index] for unit in order for index in units[unit]]


def built_once(tmp_path_factory, name: str, build: Callable[[Path], object]) -> Path:
    """`build(path)` once per test run, for a fixture that tests only read: xdist workers share the
    run's temporary folder, and the first worker to get here builds while the other waits for it."""
    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    out, done = shared / "built-once" / name, shared / "built-once" / f"{name}.done"
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(shared / "built-once" / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes, also if build raises
        if not done.exists():
            shutil.rmtree(out, ignore_errors=True)  # what a failed build left
            build(out)
            normal_scheduling()  # building wrote videos (see _normal_scheduling)
            done.touch()
    return out


@pytest.fixture(autouse=True)
def _normal_scheduling():
    """A test that writes a LeRobot dataset as root leaves this worker SCHED_FIFO (lerobot's AV1
    encoder raises the calling thread's priority); the processes later tests start would inherit it,
    and two polling real-time workers on 2 cores starve what they wait for (gaze_common.process)."""
    yield
    normal_scheduling()


@pytest.fixture(autouse=True)
def _no_leaked_log_handlers():
    """A test that runs lerobot's scripts in-process gets `init_logging`'s handlers on the root logger,
    bound to that test's captured stream; later tests in the worker would log to the closed stream
    ("--- Logging error ---" on stderr). Each test leaves the root logger's handlers as it found them."""
    before = list(logging.root.handlers)
    yield
    for handler in [h for h in logging.root.handlers if h not in before]:
        logging.root.removeHandler(handler)


@pytest.fixture(scope="session")
def tiny_dataset_master(tmp_path_factory) -> Path:
    return built_once(tmp_path_factory, "tiny", build_tiny_dataset)


@pytest.fixture
def tiny_dataset(tiny_dataset_master, tmp_path) -> Path:
    """A private copy: tests write sidecars into it and may break it on purpose."""
    dst = tmp_path / "tiny"
    shutil.copytree(tiny_dataset_master, dst)
    return dst


@pytest.fixture
def lingzu(tmp_path) -> Path:
    if not LINGZU.is_dir():
        pytest.fail(f"the shared test dataset is missing: {LINGZU}")
    dst = tmp_path / "lingzu"
    shutil.copytree(LINGZU, dst)
    for path in [dst, *dst.rglob("*")]:
        path.chmod(path.stat().st_mode | 0o200)  # the shared copy is read-only
    return dst


@pytest.fixture(scope="session")
def pick_recording(tmp_path_factory) -> Path:
    """Two scripted `pick` episodes at 64 px (seed 0: red cube, seed 1: green cube), as `gaze-train sim
    record` writes them. Read only: a module that annotates it works on its own copy."""
    require_gl()
    from typer.testing import CliRunner

    from gaze_train.cli import app

    def record(out: Path) -> None:
        args = ["sim", "record", "--task", "pick", "--episodes", "2", "--size", "64", "--out", str(out)]
        result = CliRunner().invoke(app, [*args, "--no-progress"])
        assert result.exit_code == 0, result.output

    return built_once(tmp_path_factory, "pick", record)


@pytest.fixture(scope="session")
def libero_recording(tmp_path_factory) -> Path:
    """A scripted LIBERO-Spatial task-1 demonstration at 64 px in a sampled scene, rendered fast (what
    `make libero` records on CPU), from seed 1: the expert fails seed 0's scene after all its steps and
    solves seed 1's in 116. Read only: a module that annotates it works on its own copy."""
    require_gl()
    os.environ.setdefault("LIBERO_CONFIG_PATH", str(tmp_path_factory.getbasetemp() / "libero-config"))
    from typer.testing import CliRunner

    from gaze_train.cli import app

    def record(out: Path) -> None:
        result = CliRunner().invoke(app, [*record_libero_args(out, episodes=1), "--no-progress"])
        assert result.exit_code == 0, result.stdout + result.stderr
        assert "Svt[info]" not in result.stdout + result.stderr  # the encoder's banners go to record.log
        assert "using task orders" not in result.stdout  # hf-libero's print on building a suite

    return built_once(tmp_path_factory, "libero-spatial-1", record)


@pytest.fixture
def reset_accelerate():
    """For a test that trains (gaze-train fit or lerobot-train) in mixed precision: accelerate keeps its
    precision process-wide, so an in-process run in another precision than the one before it is refused ("AcceleratorState has already been initialized"). Reset it before and after,
    as accelerate's own tests do."""
    from accelerate.state import AcceleratorState

    AcceleratorState._reset_state(reset_partial_state=True)
    yield
    AcceleratorState._reset_state(reset_partial_state=True)
