"""Object-centred crops: the assessor's input (paper: mask bounding box, resized to 224x224)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from PIL import Image


#: the assessor's input size (paper: the crop resized to 224 x 224)
CROP_SIZE = 224


def object_crop(rgb: NDArray[np.uint8], mask: NDArray, size: int = CROP_SIZE, margin: float = 0.15) -> NDArray[np.uint8]:
    """Square crop around the mask's bounding box (``margin`` of its size on each side),
    resized to ``size x size``. Parts of the square outside the image are black.

    Raises ``ValueError`` for an empty mask or mismatched shapes.
    """
    rgb = np.asarray(rgb)
    m = np.asarray(mask).astype(bool)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be (H, W, 3), got {rgb.shape}")
    if m.shape != rgb.shape[:2]:
        raise ValueError(f"mask {m.shape} and rgb {rgb.shape[:2]} must have the same size")
    vs, us = np.nonzero(m)
    if len(vs) == 0:
        raise ValueError("the object mask is empty: there is nothing to crop")
    v0, v1, u0, u1 = vs.min(), vs.max() + 1, us.min(), us.max() + 1
    side = max(v1 - v0, u1 - u0)
    side = int(np.ceil(side * (1 + 2 * margin)))
    cv, cu = (v0 + v1) / 2, (u0 + u1) / 2
    top, left = int(round(cv - side / 2)), int(round(cu - side / 2))
    H, W = m.shape
    canvas = np.zeros((side, side, 3), dtype=np.uint8)
    sv0, su0 = max(0, top), max(0, left)
    sv1, su1 = min(H, top + side), min(W, left + side)
    canvas[sv0 - top: sv1 - top, su0 - left: su1 - left] = rgb[sv0:sv1, su0:su1]
    return np.asarray(Image.fromarray(canvas).resize((size, size), Image.BILINEAR))
