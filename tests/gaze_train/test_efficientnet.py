"""The ImageNet-pretrained EfficientNet-Lite0 trunk: strict loading, right weights, right grid, frozen or not."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from gaze_train.errors import ConfigError
from gaze_train.model.efficientnet import EfficientNetLiteTrunk, pretrained_lite0, weights_file
from tests.support.train import tiny_policy

MILITARY_UNIFORM = 652  # ImageNet class of matplotlib's sample photograph of Grace Hopper


def test_pretrained_weights_recognise_a_photograph():
    """Architecture, padding, renaming and input scaling all have to be right for this: a wrong padding
    or a mis-mapped block still loads but no longer names the picture."""
    from matplotlib import cbook
    from PIL import Image

    with cbook.get_sample_data("grace_hopper.jpg") as f:
        photo = np.asarray(Image.open(f).convert("RGB").resize((224, 224)), dtype=np.float32) / 255
    x = torch.from_numpy(photo.copy()).permute(2, 0, 1)[None]
    with torch.no_grad():
        p = pretrained_lite0()(x * 2 - 1).softmax(-1)[0]
    assert int(p.argmax()) == MILITARY_UNIFORM and float(p[MILITARY_UNIFORM]) > 0.3


def test_loading_is_strict(tmp_path):
    state = torch.load(weights_file(), map_location="cpu", weights_only=True)
    del state["_blocks.3._expand_conv.weight"]
    missing = tmp_path / "missing.pth"
    torch.save(state, missing)
    with pytest.raises(
        ConfigError,
        match=r"missing\.pth: not EfficientNet-Lite0 weights .*Missing key.*blocks\.2\.0\.conv_pw",
    ):
        pretrained_lite0(str(missing))
    state = torch.load(weights_file(), map_location="cpu", weights_only=True)
    state["_conv_head.weight"] = state["_conv_head.weight"][:10]
    torch.save(state, tmp_path / "shape.pth")
    with pytest.raises(ConfigError, match="size mismatch for conv_head.weight"):
        pretrained_lite0(str(tmp_path / "shape.pth"))


@pytest.mark.parametrize("frozen", [True, False])
def test_frozen_or_fine_tuned_with_imagenet_batch_norms(frozen):
    trunk = EfficientNetLiteTrunk(dim=32, grid=8, frozen=frozen).train()
    assert all(p.requires_grad is not frozen for p in trunk.body.parameters())
    assert trunk.proj.weight.requires_grad
    norms = [m for m in trunk.body.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    before = norms[0].running_mean.clone()
    out = trunk(torch.rand(3, 3, 64, 64))
    assert out.shape == (3, 32, 8, 8)
    assert not any(m.training for m in norms) and torch.equal(norms[0].running_mean, before)


def test_token_sees_its_own_canvas_cell():
    """Token (r, c) of the trunk is centred on canvas cell (r, c), where gaze-prep puts that cell's mass."""
    torch.manual_seed(0)
    trunk = EfficientNetLiteTrunk(dim=8, grid=8, frozen=True).eval()
    for r, c in [(0, 0), (1, 6), (5, 2), (7, 7)]:
        x = torch.rand(4, 3, 64, 64, requires_grad=True)
        trunk(x)[:, :, r, c].sum().backward()
        # how strongly each 8 x 8 canvas cell moves the token (the receptive field is wider than a cell)
        cells = x.grad.abs().sum(dim=(0, 1)).reshape(8, 8, 8, 8).sum(dim=(1, 3))
        assert divmod(int(cells.argmax()), 8) == (r, c)


def test_lean_policy_trains_on_the_pretrained_trunk():
    from gaze_train.model.policy import GazePolicy

    torch.manual_seed(0)
    cfg = tiny_policy(
        cameras=["a", "b"], state_dim=3, action_dim=2, vocab=["pick"], vision="efficientnet_lite0", grid=8
    )
    policy = GazePolicy(cfg)
    trainable = {n for n, p in policy.named_parameters() if p.requires_grad}
    assert not any(n.startswith("vision.trunk.body.") for n in trainable)  # frozen by default
    assert "vision.trunk.proj.weight" in trainable
    _, attn = policy.encode(torch.rand(2, 2, 3, 64, 64), torch.randn(2, 3), ["pick", "pick"])
    assert attn.shape[-1] == 64
