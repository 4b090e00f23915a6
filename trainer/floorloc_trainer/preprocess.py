"""Preprocessing exactly as docs/model-bundle.md states it; the Rust service
implements the same steps."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image


def to_rgb(img: Image.Image) -> Image.Image:
    """8-bit RGB; grey expanded, alpha composited over white."""
    if img.mode in ("RGBA", "LA") or (img.mode == "P" and "transparency" in img.info):
        rgba = img.convert("RGBA")
        white = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
        return Image.alpha_composite(white, rgba).convert("RGB")
    return img.convert("RGB")


@dataclass(frozen=True)
class Letterbox:
    scale: float  # preprocessed pixels per original pixel
    width: int  # resized width inside the square
    height: int


def letterbox_geometry(w: int, h: int, size: int) -> Letterbox:
    scale = size / max(w, h)
    rw = max(1, min(size, int(round(w * scale))))
    rh = max(1, min(size, int(round(h * scale))))
    return Letterbox(scale, rw, rh)


def preprocess(img: Image.Image | np.ndarray, size: int, mean, std) -> tuple[np.ndarray, Letterbox]:
    """Returns a float32 [3, size, size] tensor and the letterbox geometry."""
    if isinstance(img, np.ndarray):
        img = Image.fromarray(img)
    img = to_rgb(img)
    geo = letterbox_geometry(img.width, img.height, size)
    if (geo.width, geo.height) != (img.width, img.height):
        img = img.resize((geo.width, geo.height), Image.BILINEAR)
    arr = np.asarray(img, dtype=np.float32) / 255.0
    arr = (arr - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    out = np.zeros((3, size, size), np.float32)
    out[:, : geo.height, : geo.width] = arr.transpose(2, 0, 1)
    return out, geo


def heatmap_valid_mask(geo: Letterbox, size: int) -> np.ndarray:
    """True on heatmap cells inside the resized floorplan (not padding)."""
    m = np.zeros((size, size), bool)
    m[: geo.height, : geo.width] = True
    return m


def decode_pose(heatmap: np.ndarray, orientation: np.ndarray, geo: Letterbox) -> dict:
    """Peak of the valid heatmap cells mapped back to original floorplan pixels."""
    size = heatmap.shape[-1]
    h = np.where(heatmap_valid_mask(geo, size), heatmap.reshape(size, size), -np.inf)
    i, j = np.unravel_index(int(np.argmax(h)), h.shape)
    yaw = float(np.degrees(np.arctan2(orientation[1], orientation[0])))
    if yaw <= -180.0:
        yaw += 360.0
    return {"x_px": (j + 0.5) / geo.scale, "y_px": (i + 0.5) / geo.scale, "yaw_deg": yaw}
