"""Which package may import which: the plugin builds on gaze_train, gaze_prep and gaze_common, never the
other way round; trainers read sidecars through the reader alone (writing and validation are gaze-prep's).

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


def test_trainers_import_the_sidecar_reader_only():
    forbidden = (
        "gaze_prep.sidecar_write",
        "gaze_prep.sidecar_validate",
        "gaze_prep.steps",
        "gaze_prep.runner",
    )
    assert offenders(["gaze_train", "lerobot_policy_gaze"], forbidden) == []
    reader = imported_modules("gaze_prep")["gaze_prep/sidecar.py"]
    assert not {n for n in reader if n.startswith(("gaze_prep.sidecar_", "jsonschema", "gaze_common.io"))}
    source = (ROOT / "gaze_prep" / "sidecar.py").read_text()
    assert "def consolidate(" not in source and "def validate(" not in source
