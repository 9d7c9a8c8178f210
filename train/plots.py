"""Figures drawn with PIL: the embedding figure of a pretrained DuSkill
(:func:`draw_embedding_figure`), and PNG encoding (:func:`png_bytes`)."""

from __future__ import annotations

import io
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from duskill_mjx import probes
from envs.tasks import SUBTASKS

SUBTASK_COLORS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40))
OMEGA_COLORS = ((68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (222, 196, 16))


def png_bytes(image: np.ndarray) -> bytes:
    """An (H, W, 3) uint8 image as PNG bytes."""
    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return buf.getvalue()


def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has one bitmap size
        return ImageFont.load_default()


def _panel(xy: np.ndarray, labels: np.ndarray, names: Sequence[str],
           colors: Sequence[tuple], caption: str, size: int = 460):
    """One scatter panel: (size + margins) RGB PIL image of points ``xy`` coloured by label."""
    pad, cap_h, row_h = 12, 50, 20
    font = _font(13)
    measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    # Legend entries wrap onto as many rows as the panel's width needs.
    entries, rows, x = [], 0, pad
    for k, name in enumerate(names):
        n_k = int(np.sum(labels == k))
        if n_k == 0:
            continue
        text = f"{name} ({n_k})"
        width = 16 + int(measure.textlength(text, font=font)) + 16
        if x + width > size + pad and x > pad:
            rows, x = rows + 1, pad
        entries.append((k, text, x, rows))
        x += width
    legend_h = 10 + (rows + 1) * row_h
    img = Image.new("RGBA", (size + 2 * pad, cap_h + size + legend_h + pad), "white")
    draw = ImageDraw.Draw(img)
    draw.multiline_text((pad, 6), caption, fill=(0, 0, 0), font=_font(15), spacing=4)
    x0, y0 = pad, cap_h
    draw.rectangle([x0, y0, x0 + size, y0 + size], outline=(90, 90, 90))
    lo, hi = xy.min(0), xy.max(0)
    span = np.where(hi - lo > 0, hi - lo, 1.0)
    uv = 6 + (xy - lo) / span * (size - 12)  # 6 px inset keeps dots inside the frame
    layer = Image.new("RGBA", img.size, (0, 0, 0, 0))
    dots = ImageDraw.Draw(layer)
    r = 3 if len(xy) <= 1000 else 2
    # A fixed shuffle, so no class is always drawn on top of the others.
    for i in np.random.default_rng(0).permutation(len(xy)):
        u, v = x0 + uv[i, 0], y0 + size - uv[i, 1]
        dots.ellipse([u - r, v - r, u + r, v + r], fill=colors[labels[i]] + (170,))
    img = Image.alpha_composite(img, layer)
    draw = ImageDraw.Draw(img)
    for k, text, x, row in entries:
        y = y0 + size + 10 + row * row_h
        draw.rectangle([x, y + 2, x + 11, y + 13], fill=colors[k])
        draw.text((x + 16, y), text, fill=(0, 0, 0), font=font)
    return img.convert("RGB")


def draw_embedding_figure(xy_rho: np.ndarray, subtask: np.ndarray, xy_sigma: np.ndarray,
                          omega_class: np.ndarray, title: str, captions: Sequence[str] = ("", "")
                          ) -> np.ndarray:
    """Two panels side by side, z_rho by sub-task and z_sigma by omega, under a title.

    Args:
      xy_rho, xy_sigma: (M, 2) projected embeddings.
      subtask: (M,) int in [0, 4); omega_class: (M,) int in [0, 5) (probes.OMEGA_CLASSES).
      title: top line; captions: one extra line per panel (e.g. probe accuracies).

    Returns:
      (H, W, 3) uint8 image.
    """
    left = _panel(np.asarray(xy_rho), np.asarray(subtask), SUBTASKS, SUBTASK_COLORS,
                  "z_rho (domain-invariant), by sub-task" + (f"\n{captions[0]}" if captions[0]
                                                              else ""))
    right = _panel(np.asarray(xy_sigma), np.asarray(omega_class),
                   [f"omega {o:g}" for o in probes.OMEGA_CLASSES], OMEGA_COLORS,
                   "z_sigma (domain-variant), by omega" + (f"\n{captions[1]}" if captions[1]
                                                           else ""))
    top = 36
    img = Image.new("RGB", (left.width + right.width, top + max(left.height, right.height)),
                    "white")
    img.paste(left, (0, top))
    img.paste(right, (left.width, top))
    ImageDraw.Draw(img).text((12, 8), title, fill=(0, 0, 0), font=_font(18))
    return np.asarray(img)



__all__ = ["OMEGA_COLORS", "SUBTASK_COLORS", "draw_embedding_figure", "png_bytes"]
