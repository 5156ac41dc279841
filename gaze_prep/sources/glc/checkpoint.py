"""Loading and saving GLC weights: official PySlowFast `.pyth` / `.pt` files and safetensors.

Loading is strict on purpose. The official loader skips keys it cannot match, which turns a wrong
checkpoint into a silently random network; here any missing, unexpected or mis-shaped key is an error
that lists them. Pickled files are read with `weights_only=True`: tensors and plain containers only.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from gaze_common.errors import load_refusal
from gaze_common.io import atomic_path
from gaze_prep.errors import SourceConfigError
from gaze_prep.sources.glc.model import GLC, GLCConfig

CONFIG_KEY = "gaze_vla.glc_config"


def read_state_dict(path: str | Path) -> tuple[dict[str, torch.Tensor], GLCConfig | None]:
    """The tensors of a checkpoint file (wrappers and `module.` prefixes removed) and, for files we
    wrote, the architecture stored with them."""
    path = Path(path)
    if not path.is_file():
        raise SourceConfigError(f"{path}: GLC checkpoint not found")
    config = None
    if path.suffix == ".safetensors":
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            state = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 - safe_open is not a dict
            meta = f.metadata() or {}
        if CONFIG_KEY in meta:
            config = GLCConfig.from_dict(json.loads(meta[CONFIG_KEY]))
    else:
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # unpickling errors come in many types
            raise SourceConfigError(f"{path}: not a loadable checkpoint: {load_refusal(exc)}")
        state = blob
        if isinstance(blob, dict):
            for key in ("model_state", "state_dict", "model"):
                if isinstance(blob.get(key), dict):
                    state = blob[key]
                    break
            if isinstance(blob.get(CONFIG_KEY), str):
                config = GLCConfig.from_dict(json.loads(blob[CONFIG_KEY]))
        if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
            raise SourceConfigError(
                f"{path}: no state dict of tensors found (expected 'model_state', "
                "'state_dict' or a plain dict)"
            )
    state = {k.removeprefix("module."): v for k, v in state.items()}
    return state, config


def config_from_state_dict(state: dict[str, torch.Tensor]) -> GLCConfig:
    """The architecture that matches a state dict's shapes (official files carry no usable config)."""
    default = GLCConfig()
    try:
        embed = state["patch_embed.proj.weight"].shape[0]
        depth = 1 + max(int(k.split(".")[1]) for k in state if k.startswith("blocks."))
        size = round(state["pos_embed_spatial"].shape[1] ** 0.5) * default.patch_stride[1]
        stages = tuple(i for i in range(depth) if f"blocks.{i}.attn.pool_q.weight" in state)
        heads = state["blocks.0.norm1.weight"].shape[0] // state["blocks.0.attn.pool_k.weight"].shape[0]
        decoder_heads = tuple(
            state[f"decode_block{j}.norm1.weight"].shape[0]
            // state[f"decode_block{j}.attn.pool_k.weight"].shape[0]
            for j in range(1, len(stages) + 2)
        )
        frames = state["pos_embed_temporal"].shape[1] * default.patch_stride[0]
    except (KeyError, ValueError) as exc:
        raise SourceConfigError(f"not a GLC state dict (cannot read the architecture: missing {exc})")
    return GLCConfig(
        frames=frames,
        size=size,
        embed_dim=embed,
        heads=heads,
        depth=depth,
        stage_starts=stages,
        decoder_heads=decoder_heads,
    )


def check_keys(model: torch.nn.Module, state: dict[str, torch.Tensor], path: Path | str) -> None:
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    shapes = sorted(
        f"{k} {tuple(state[k].shape)} != {tuple(expected[k].shape)}"
        for k in set(state) & set(expected)
        if state[k].shape != expected[k].shape
    )
    if missing or unexpected or shapes:

        def show(items: list[str]) -> str:
            return ", ".join(items[:5]) + (f" (+{len(items) - 5} more)" if len(items) > 5 else "")

        parts = [
            f"{len(missing)} missing: {show(missing)}" if missing else "",
            f"{len(unexpected)} unexpected: {show(unexpected)}" if unexpected else "",
            f"{len(shapes)} with another shape: {show(shapes)}" if shapes else "",
        ]
        raise SourceConfigError(
            f"{path}: checkpoint does not fit the GLC network; " + "; ".join(p for p in parts if p)
        )


def load_glc(path: str | Path, device: str | torch.device = "cpu", config: GLCConfig | None = None) -> GLC:
    """A GLC network with the checkpoint's weights, in eval mode, on `device`.

    Accepts official `.pyth` / `.pt` files (a dict with `model_state`, else `state_dict`, else the raw
    state dict; `module.` prefixes stripped) and safetensors. The architecture comes from `config`, else
    from the file's own metadata (files saved by `save_glc`), else from the tensor shapes.
    """
    state, stored = read_state_dict(path)
    config = config or stored or config_from_state_dict(state)
    model = GLC(config)
    check_keys(model, state, path)
    model.load_state_dict(state, strict=True)
    return model.to(device).eval()


def save_glc(model: GLC, path: str | Path) -> None:
    """Weights as safetensors with the architecture in the metadata (atomic write)."""
    from safetensors.torch import save_file

    path = Path(path)
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    with atomic_path(path) as tmp:
        save_file(state, str(tmp), metadata={CONFIG_KEY: json.dumps(model.config.to_dict())})


def save_official_format(model: GLC, path: str | Path, epoch: int = 0) -> None:
    """A `.pyth` laid out like PySlowFast's (`epoch`, `model_state`, `optimizer_state`, `cfg`)."""
    torch.save({"epoch": epoch, "model_state": model.state_dict(), "optimizer_state": {}, "cfg": ""}, path)
