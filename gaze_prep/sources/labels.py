"""GLC-style gaze labels: a cut-off Gaussian around a gaze point, at GLC's label scale.

GLC resizes a frame's shorter side to 256 pixels, centre-crops 256 x 256 and draws its label on a 64 x 64
map of that crop: a Gaussian of kernel 19 (sigma from OpenCV's rule, 3.2) around the gaze pixel. One
label pixel is therefore 1/64 of the frame's shorter side. The labels here use that pixel on a canvas
over the whole frame (64 pixels on the shorter side, the longer side in proportion), so the middle
64 x 64 of the canvas is GLC's map of its crop and gaze outside the crop is kept, not dropped.
"""

from __future__ import annotations

import numpy as np

from gaze_common.lerobot_io import CameraInfo

GLC_LABEL_SIZE = 64  # GLC's label map: a quarter of its 256-pixel input crop
GLC_KERNEL = 19


def label_shape(camera: CameraInfo, short_side: int = GLC_LABEL_SIZE) -> tuple[int, int]:
    """Canvas `(h, w)` with `short_side` pixels on the frame's shorter side and the frame's aspect."""
    scale = short_side / min(camera.height, camera.width)
    return max(1, round(camera.height * scale)), max(1, round(camera.width * scale))


def opencv_sigma(kernel: int) -> float:
    """The sigma OpenCV's getGaussianKernel derives for a k-tap kernel (3.2 for GLC's 19)."""
    return 0.3 * ((kernel - 1) * 0.5 - 1) + 0.8


def gaussian_label(
    shape: tuple[int, int], cx: float, cy: float, kernel: int = GLC_KERNEL, sigma: float = 0.0
) -> np.ndarray:
    """A k-tap Gaussian centred on the canvas pixel that holds (cx, cy) (canvas pixel units), zero
    beyond the kernel, as GLC draws its labels. `sigma = 0` takes OpenCV's rule for the kernel."""
    sigma = sigma or opencv_sigma(kernel)
    cy_px, cx_px = min(int(cy), shape[0] - 1), min(int(cx), shape[1] - 1)
    dy = np.arange(shape[0]) - cy_px
    dx = np.arange(shape[1]) - cx_px
    gy = np.where(np.abs(dy) <= kernel // 2, np.exp(-(dy**2) / (2 * sigma**2)), 0.0)
    gx = np.where(np.abs(dx) <= kernel // 2, np.exp(-(dx**2) / (2 * sigma**2)), 0.0)
    return np.outer(gy, gx).astype(np.float32)
