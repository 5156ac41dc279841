"""GLC, the paper's video gaze network, as a gaze source: `--source glc --checkpoint PATH`."""

from gaze_prep.sources.glc.checkpoint import load_glc, save_glc
from gaze_prep.sources.glc.model import GLC, GLCConfig, heatmaps_from_logits

__all__ = ["GLC", "GLCConfig", "heatmaps_from_logits", "load_glc", "save_glc"]
