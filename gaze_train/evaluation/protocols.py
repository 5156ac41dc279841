"""Robustness protocols (the paper's appendix D), applied at inference only:

- `missing_view`: one camera's frames replaced by a black image;
- `paraphrase`: instructions rewritten by verb substitution (table in `gaze_train/paraphrases.json`);
- `perturb="lighting"`: the scene's lights dimmed and tinted; `perturb="noise"`: Gaussian sensor noise.
"""

from __future__ import annotations

import json
import re
from importlib.resources import files

import numpy as np

from gaze_train.choices import Perturbation
from gaze_train.errors import ConfigError
from gaze_train.evaluation.settings import EvalSettings

PARAPHRASES = files("gaze_train") / "paraphrases.json"
NOISE_STD = 0.05  # sensor noise, in units of the full intensity range
LIGHT_SCALE = (0.45, 0.4, 0.3)  # diffuse light multipliers per channel: dimmer and warmer


def paraphrase(instruction: str, seed: int, table: dict[str, list[str]] | None = None) -> str:
    """Replace each verb phrase of the table by one of its substitutes (the choice follows the seed).

    One regex pass over all phrases, longest first ("pick up" before "pick"), so substituted words are
    never substituted again.
    """
    table = table if table is not None else json.loads(PARAPHRASES.read_text())["verbs"]
    rng = np.random.default_rng(seed)
    phrases = sorted(table, key=len, reverse=True)
    pattern = re.compile(r"\b(" + "|".join(re.escape(p) for p in phrases) + r")\b")
    return pattern.sub(lambda m: table[m.group(1)][int(rng.integers(len(table[m.group(1)])))], instruction)


def resolve_view(view: str, cameras: dict[str, str]) -> str:
    """A dataset key or a scene camera name -> the dataset key."""
    if view in cameras:
        return view
    for key, scene in cameras.items():
        if scene == view:
            return key
    raise ConfigError(
        f"--missing-view {view}: cameras are {', '.join(f'{k} ({v})' for k, v in cameras.items())}"
    )


def perturb_observation(obs: dict, s: EvalSettings, cameras: list[str], rng: np.random.Generator) -> dict:
    """What the policy sees: sensor noise and the missing view applied to a copy of the observation."""
    out = dict(obs)
    for key in cameras:
        if key not in out:
            continue
        if s.perturb is Perturbation.noise:
            noisy = out[key].astype(np.float32) + rng.normal(0, NOISE_STD * 255, out[key].shape)
            out[key] = noisy.clip(0, 255).astype(np.uint8)
        if s.missing_view and key == s.missing_view:
            out[key] = np.zeros_like(out[key])
    return out
