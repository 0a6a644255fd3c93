"""Line charts as images, drawn with Pillow (imageio's own image library): no plotting package
needed, so that every run can draw its training curves.

A chart is a column of panels; each panel has a title, series of (x, y) points drawn as lines
(or as dots, for sparse series), an optional log-scaled y axis, ticks at round numbers and a
legend.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

COLORS = ((31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14))


@dataclass
class Series:
    label: str
    x: list
    y: list
    dots: bool = False  # markers at the points, no line (a sparse series)


@dataclass
class Panel:
    title: str
    series: list
    log_y: bool = False
    x_label: str = ""
    vlines: list = field(default_factory=list)  # x positions of dashed vertical lines


def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """Round numbers (1, 2 or 5 times a power of ten apart) spanning [lo, hi], about ``n``."""
    if not hi > lo:
        return [lo]
    raw = (hi - lo) / max(n, 1)
    power = 10 ** math.floor(math.log10(raw))
    step = next(m * power for m in (1, 2, 5, 10) if m * power >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    return [first + k * step for k in range(int((hi - first) / step + 1e-9) + 1)]


def log_ticks(lo: float, hi: float) -> list[float]:
    """log10 of round numbers spanning [10^lo, 10^hi]: decades (with 2x and 5x where there
    are few), or round numbers of one decade."""
    if hi - lo < 1:
        return [math.log10(t) for t in nice_ticks(10 ** lo, 10 ** hi) if t > 0]
    for steps in ((1,), (1, 2, 5)):
        ticks = [math.log10(m) + k for k in range(math.floor(lo), math.ceil(hi) + 1) for m in steps
                 if lo <= math.log10(m) + k <= hi]
        if len(ticks) >= 3:
            break
    return ticks


def _label(value: float) -> str:
    return f"{value:.3g}" if abs(value) < 1e5 else f"{value:.2e}"


def chart(panels: list[Panel], width: int = 900, panel_height: int = 280) -> np.ndarray:
    """The panels one under the other, as an (H, W, 3) uint8 image on white."""
    from PIL import Image, ImageDraw, ImageFont

    image = Image.new("RGB", (width, panel_height * len(panels)), "white")
    draw = ImageDraw.Draw(image)
    font = ImageFont.load_default()
    for p, panel in enumerate(panels):
        top = p * panel_height
        x0, x1, y0, y1 = 64, width - 16, top + 26, top + panel_height - 34  # the plot area
        draw.text((x0, top + 6), panel.title, fill="black", font=font)
        points = []
        for s in panel.series:
            pts = [(float(a), float(b)) for a, b in zip(s.x, s.y)
                   if math.isfinite(float(a)) and math.isfinite(float(b)) and (not panel.log_y or b > 0)]
            points.append([(a, math.log10(b) if panel.log_y else b) for a, b in pts])
        every = [q for pts in points for q in pts]
        draw.rectangle((x0, y0, x1, y1), outline=(120, 120, 120))
        if not every:
            draw.text((x0 + 8, y0 + 8), "no data yet", fill=(120, 120, 120), font=font)
            continue
        xlo, xhi = min(q[0] for q in every), max(q[0] for q in every)
        ylo, yhi = min(q[1] for q in every), max(q[1] for q in every)
        xhi, yhi = (xhi if xhi > xlo else xlo + 1), (yhi if yhi > ylo else ylo + 1)
        pad = 0.05 * (yhi - ylo)
        ylo, yhi = ylo - pad, yhi + pad

        def px(x, y):
            return (x0 + (x - xlo) / (xhi - xlo) * (x1 - x0), y1 - (y - ylo) / (yhi - ylo) * (y1 - y0))

        for t in nice_ticks(xlo, xhi, 8):
            u = px(t, ylo)[0]
            draw.line((u, y0, u, y1), fill=(235, 235, 235))
            draw.text((u - 3 * len(_label(t)), y1 + 4), _label(t), fill="black", font=font)
        for t in (log_ticks(ylo, yhi) if panel.log_y else nice_ticks(ylo, yhi, 5)):
            v = px(xlo, t)[1]
            draw.line((x0, v, x1, v), fill=(235, 235, 235))
            text = _label(10 ** t if panel.log_y else t)
            draw.text((x0 - 6 - 6 * len(text), v - 6), text, fill="black", font=font)
        if panel.x_label:
            draw.text(((x0 + x1) // 2 - 3 * len(panel.x_label), y1 + 18), panel.x_label,
                      fill="black", font=font)
        for x in panel.vlines:
            if xlo <= x <= xhi:
                u = px(x, ylo)[0]
                for v in range(y0, y1, 8):
                    draw.line((u, v, u, min(v + 4, y1)), fill=(120, 120, 120))
        for k, (s, pts) in enumerate(zip(panel.series, points)):
            color = COLORS[k % len(COLORS)]
            xy = [px(a, b) for a, b in pts]
            if s.dots or len(xy) == 1:
                for u, v in xy:
                    draw.ellipse((u - 3, v - 3, u + 3, v + 3), fill=color)
            elif xy:
                draw.line(xy, fill=color, width=2)
            # the legend, top right
            lx, ly = x1 - 150, y0 + 6 + 14 * k
            draw.line((lx, ly + 6, lx + 18, ly + 6), fill=color, width=3)
            draw.text((lx + 24, ly), s.label, fill="black", font=font)
    return np.asarray(image)
