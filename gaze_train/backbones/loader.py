"""A backbone's module, imported when it is used: the one place that names the backbone modules.

Apart from `registry.py` on purpose: the adapters read their facts from the registry, so the registry
must not name them back (that was an import cycle); this module sits above both and no adapter imports it.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, cast

from gaze_train.backbone_registry import Backbone, entry

if TYPE_CHECKING:
    from gaze_train.backbones import lean, pi0, pi05, smolvla
    from gaze_train.backbones.base import BackboneModule

    # mypy checks each backbone's module against the interface here (modules implement protocols).
    _MODULES: tuple[BackboneModule, ...] = (lean, smolvla, pi0, pi05)


def backbone_module(name: Backbone | str) -> BackboneModule:
    # The modules are checked against the Protocol above (the TYPE_CHECKING block).
    return cast("BackboneModule", importlib.import_module(entry(name).module))
