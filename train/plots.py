"""Figures drawn with PIL: the embedding figure of a pretrained DuSkill
(:func:`draw_embedding_figure`), learning curves (:func:`draw_curves`: Table 2 and the
few-shot curve), and PNG encoding (:func:`png_bytes`)."""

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


# ---- learning curves (Table 2, the few-shot curve) ----------------------------------------

_COLORS = {"BC+SAC": (214, 39, 40), "SPiRL-c": (31, 119, 180), "DuSkill": (44, 160, 44),
           "SPiRL-c*": (255, 127, 14), "FIST*": (148, 103, 189)}


def draw_curves(series, titles, levels, max_steps: int, width: int = 900,
                height: int = 380, x_label: str = "env steps", x_ticks=None) -> bytes:
    """PNG (bytes) of learning curves: one panel per level, stages completed (0..4)
    against ``x_label`` (env steps; few-shot trajectories for the few-shot curve), a line
    per method with a band of +- std over seeds. Every band is drawn before every line,
    so that no method's band hides another's line, and the legend sits above the plot.

    ``series``: [(method column, level, [(env_steps, mean, std), ...]), ...].
    ``x_ticks``: the x values to mark (None: 7 evenly spaced from 0 to ``max_steps``).
    """
    img = Image.new("RGB", (width, height), "white")
    d = ImageDraw.Draw(img)
    n = len(levels)
    pw = width // n
    for p, (lv, title) in enumerate(zip(levels, titles)):
        x0, x1 = p * pw + 55, (p + 1) * pw - 15
        y0, y1 = 46, height - 50

        def xy(s, v):
            return (x0 + (x1 - x0) * s / max(max_steps, 1), y1 - (y1 - y0) * v / 4.0)

        d.rectangle([x0, y0, x1, y1], outline=(0, 0, 0))
        for v in range(5):
            y = xy(0, v)[1]
            d.line([x0, y, x1, y], fill=(225, 225, 225))
            d.text((x0 - 18, y - 6), str(v), fill=(0, 0, 0))
        ticks = [max_steps * k / 6 for k in range(7)] if x_ticks is None else x_ticks
        for s in ticks:
            x = xy(s, 0)[0]
            d.line([x, y1, x, y1 + 4], fill=(0, 0, 0))
            d.text((x - 12, y1 + 8), f"{s / 1000:.0f}k" if max_steps >= 6000 else f"{s:.3g}",
                   fill=(0, 0, 0))
        d.text(((x0 + x1) // 2 - 30, 10), f"{title} ({lv})", fill=(0, 0, 0))
        d.text(((x0 + x1) // 2 - 25, height - 22), x_label, fill=(0, 0, 0))
        d.text((p * pw + 2, (y0 + y1) // 2), "stages", fill=(0, 0, 0))
        shown = [(col, pts, _COLORS.get(col, (90, 90, 90))) for col, slv, pts in series
                 if slv == lv and pts]
        for col, pts, color in shown:
            light = tuple(int(c + (255 - c) * 0.75) for c in color)
            band = [xy(s, min(4, m + sd)) for s, m, sd in pts] + \
                   [xy(s, max(0, m - sd)) for s, m, sd in reversed(pts)]
            if len(pts) > 1:
                d.polygon(band, fill=light)
        legend_x = x0
        for col, pts, color in shown:
            line = [xy(s, m) for s, m, _ in pts]
            if len(line) > 1:
                d.line(line, fill=color, width=2)
            for q in line:
                d.ellipse([q[0] - 2, q[1] - 2, q[0] + 2, q[1] + 2], fill=color)
            d.line([legend_x, 32, legend_x + 20, 32], fill=color, width=2)  # one row above
            d.text((legend_x + 25, 26), col, fill=(0, 0, 0))
            legend_x += 40 + 7 * len(col)
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return buf.getvalue()


__all__ = ["OMEGA_COLORS", "SUBTASK_COLORS", "draw_curves", "draw_embedding_figure", "png_bytes"]
