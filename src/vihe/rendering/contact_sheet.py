"""Contact sheets: the views of a render as one titled PNG people can read."""

from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw, ImageFont

# Anchor colours of a perceptually ordered map (near = yellow, far = dark blue).
_DEPTH_ANCHORS = np.array([[253, 231, 37], [94, 201, 98], [33, 145, 140], [59, 82, 139], [68, 1, 84]], dtype=np.float32)


def colorize_depth(depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Map depth to colours, normalised over the filled pixels. ``(H, W) -> (H, W, 3)`` uint8."""
    out = np.full(depth.shape + (3,), 40, dtype=np.uint8)
    if not mask.any():
        return out
    d = depth[mask]
    lo, hi = float(d.min()), float(d.max())
    t = (d - lo) / max(hi - lo, 1e-9) * (len(_DEPTH_ANCHORS) - 1)
    i = np.clip(np.floor(t).astype(int), 0, len(_DEPTH_ANCHORS) - 2)
    frac = (t - i)[:, None]
    out[mask] = ((1 - frac) * _DEPTH_ANCHORS[i] + frac * _DEPTH_ANCHORS[i + 1]).astype(np.uint8)
    return out


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has one bitmap size
        return ImageFont.load_default()


def contact_sheet(
    rows: list[list[np.ndarray]],
    column_titles: list[str],
    row_titles: list[str],
    title: str = "",
    tile: int = 220,
) -> Image.Image:
    """Lay out ``rows x columns`` uint8 RGB tiles with titles. Each tile ``(H, W, 3)``."""
    font, small = _font(18), _font(15)
    left, top, pad = 90, 56 if title else 30, 6
    width = left + len(column_titles) * (tile + pad)
    height = top + len(rows) * (tile + pad)
    sheet = Image.new("RGB", (width, height), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    if title:
        draw.text((pad, 4), title, fill=(0, 0, 0), font=font)
    for c, name in enumerate(column_titles):
        draw.text((left + c * (tile + pad) + 4, top - 22), name, fill=(0, 0, 0), font=small)
    for r, (row, name) in enumerate(zip(rows, row_titles)):
        y = top + r * (tile + pad)
        draw.text((pad, y + tile // 2 - 8), name, fill=(0, 0, 0), font=small)
        for c, image in enumerate(row):
            tile_image = Image.fromarray(image).resize((tile, tile), Image.NEAREST)
            sheet.paste(tile_image, (left + c * (tile + pad), y))
    return sheet


def render_sheet(images: np.ndarray, mask: np.ndarray, view_names: list[str], title: str = "") -> Image.Image:
    """RGB and depth rows of one render. ``images (V, 7, H, W)``, ``mask (V, H, W)``."""
    rgb_row, depth_row = [], []
    for v in range(images.shape[0]):
        rgb = (np.clip(images[v, 0:3].transpose(1, 2, 0), 0, 1) * 255).astype(np.uint8)
        rgb[~mask[v]] = 40
        rgb_row.append(rgb)
        depth_row.append(colorize_depth(images[v, 3], mask[v]))
    return contact_sheet([rgb_row, depth_row], list(view_names), ["RGB", "depth"], title)
