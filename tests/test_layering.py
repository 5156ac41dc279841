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


# The layers of gaze_train, lowest first: a module (or sub-package: `model/`, `backbones/`, `sim/`,
# `evaluation/`) may import its own layer and the ones below, never one above. The backbone facts sit
# below `config` (which reads them) and the adapters above it (which read `PolicyConfig`); the split
# check lives in `evaluation/`, whose jobs it reads.
GAZE_TRAIN_LAYERS: tuple[tuple[str, ...], ...] = (
    ("gaze_train", "gaze_train.errors"),  # the package's version, the error types
    ("gaze_train.choices",),
    (
        "gaze_train.backbone_registry",
        "gaze_train.gaze_settings",
        "gaze_train.attention",
        "gaze_train.averaging",
        "gaze_train.foveate",
        "gaze_train.sim",
    ),
    ("gaze_train.config", "gaze_train.kl", "gaze_train.command_settings"),
    ("gaze_train.model",),
    ("gaze_train.backbones",),
    ("gaze_train.checkpoint", "gaze_train.data"),
    ("gaze_train.resume", "gaze_train.overlap", "gaze_train.export", "gaze_train.evaluation"),
    ("gaze_train.trainer", "gaze_train.paired", "gaze_train.seed_level"),
    ("gaze_train.report",),
    ("gaze_train.cli",),
)


def layer_unit(module: str) -> str:
    """A top-level module of gaze_train, or its first-level sub-package."""
    return ".".join(module.split(".")[:2])


def module_name(file: str) -> str:
    name = file.removesuffix(".py").replace("/", ".")
    return name.removesuffix(".__init__")


def test_gaze_train_imports_only_its_own_layer_and_below():
    layer = {unit: i for i, units in enumerate(GAZE_TRAIN_LAYERS) for unit in units}
    found = imported_modules("gaze_train")
    modules = {module_name(f) for f in found}
    unplaced = sorted({layer_unit(m) for m in modules} - layer.keys())
    assert unplaced == [], f"give these a layer in GAZE_TRAIN_LAYERS: {unplaced}"
    upward = []
    for file, names in found.items():
        here = layer[layer_unit(module_name(file))]
        for name in names:
            while name not in modules and "." in name:  # `from gaze_train.x import attr` names attr
                name = name.rsplit(".", 1)[0]
            if name in modules and layer[layer_unit(name)] > here:
                upward.append(f"{file}: {name}")
    assert upward == []


def test_the_closed_folder_loops_stay_closed():
    """config <-> backbones/ and splits <-> evaluation/ imported each other; the facts config reads moved
    to `backbone_registry` and the split check into `evaluation/`."""
    found = imported_modules("gaze_train")
    assert not {n for n in found["gaze_train/config.py"] if n.startswith("gaze_train.backbones")}
    assert not (ROOT / "gaze_train" / "splits.py").exists()
    assert not (ROOT / "gaze_train" / "backbones" / "registry.py").exists()
