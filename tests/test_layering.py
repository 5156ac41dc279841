"""Which package may import which. gaze_common is the bottom layer: the sidecar reader and its spec, the
LeRobot reader, the token geometry and each policy's tokens (`gaze_common.backbones`). gaze_prep (the
offline stage) and gaze_train (the trainer) build on it and not on each other; the plugin builds on
gaze_train and gaze_common, and nothing builds on the plugin.

Read from the source (the import statements), so a lazy import inside a function counts too.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def imported_modules(package: str) -> dict[str, set[str]]:
    """file (relative to the repository) -> every module its import statements name."""
    found: dict[str, set[str]] = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        names: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                names.update(alias.name for alias in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module)
                names.update(f"{node.module}.{alias.name}" for alias in node.names)
        found[str(path.relative_to(ROOT))] = names
    return found


def offenders(packages: list[str], forbidden: tuple[str, ...]) -> list[str]:
    return [
        f"{file}: {name}"
        for package in packages
        for file, names in imported_modules(package).items()
        for name in sorted(names)
        if name.startswith(forbidden)
    ]


def test_only_the_plugin_imports_the_plugin():
    forbidden = ("lerobot_policy_gaze",)
    assert offenders(["gaze_common", "gaze_prep", "gaze_train"], forbidden) == []


def test_the_shared_layer_imports_no_stage():
    forbidden = ("gaze_prep", "gaze_train", "lerobot_policy_gaze")
    assert offenders(["gaze_common"], forbidden) == []


def test_the_two_stages_do_not_import_each_other():
    assert offenders(["gaze_train", "lerobot_policy_gaze"], ("gaze_prep",)) == []
    # One lazy exception: `gaze-prep view --run RUN` draws a trained run's attention, which only the
    # trainer can compute (the same function as `gaze-train overlap`); imported when --run is given.
    viewer = {
        "gaze_prep/view.py: gaze_train.overlap",
        "gaze_prep/view.py: gaze_train.overlap.measure_overlap",
    }
    assert set(offenders(["gaze_prep"], ("gaze_train",))) == viewer


def test_the_sidecar_reader_holds_no_writer():
    reader = imported_modules("gaze_common")["gaze_common/sidecar.py"]
    assert not {n for n in reader if n.startswith(("jsonschema", "gaze_common.io"))}
    source = (ROOT / "gaze_common" / "sidecar.py").read_text()
    assert "def consolidate(" not in source and "def validate(" not in source
