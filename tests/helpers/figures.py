"""What a reader of a matplotlib figure sees: the data points a legend box hides (tests/tools, tests/campaign).

A legend hides a trace where its box, drawn, lies over the trace's points on the canvas: every legend's
window extent (matplotlib's Legend.get_window_extent, in display pixels) is tested against every point of
every line and scatter of every axes of the figure, each taken to display pixels by its own transform
(Artist.get_transform, which for axhline is blended: x in axes, y in data coordinates). Lines are also
sampled between their vertices, so a legend that covers a straight stretch of a limit line is found.
"""

from __future__ import annotations

import numpy as np

SAMPLES_PER_SEGMENT = 20


def _line_pixels(line) -> np.ndarray:
    # Line2D.get_path: the vertices as drawn, in data coordinates (ax.step's stairs included)
    xy_px = line.get_transform().transform(np.asarray(line.get_path().vertices, float))
    xy_px = xy_px[np.isfinite(xy_px).all(axis=1)]
    if len(xy_px) < 2:
        return xy_px
    a, b = xy_px[:-1], xy_px[1:]
    f = np.linspace(0.0, 1.0, SAMPLES_PER_SEGMENT, endpoint=False)[None, :, None]
    return np.concatenate([(a[:, None, :] + f * (b - a)[:, None, :]).reshape(-1, 2), xy_px[-1:]])


def data_pixels(fig) -> list[tuple[str, np.ndarray]]:
    """(label, the points in display pixels) of every line and scatter of the figure, drawn once first."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    if not isinstance(fig.canvas, FigureCanvasAgg):  # a figure closed after saving: drawn again on Agg
        FigureCanvasAgg(fig)
    fig.canvas.draw()
    out = []
    for ax in fig.axes:
        for line in ax.lines:
            if len(line.get_xydata()):
                out.append((f"{ax.get_title()!r}: line {line.get_label()!r}", _line_pixels(line)))
        for c in ax.collections:
            offsets = np.asarray(c.get_offsets(), float)
            if len(offsets):
                px = c.get_offset_transform().transform(offsets)
                out.append((f"{ax.get_title()!r}: scatter {c.get_label()!r}", px[np.isfinite(px).all(axis=1)]))
    return out


def legends(fig) -> list:
    return [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None] + list(fig.legends)


def hidden_points(fig) -> list[str]:
    """Per legend and trace, how many of the trace's points the legend's box covers (empty: none hidden)."""
    traces = data_pixels(fig)
    renderer = fig.canvas.get_renderer()
    found = []
    for legend in legends(fig):
        box = legend.get_window_extent(renderer)
        for label, px in traces:
            inside = ((px[:, 0] >= box.x0) & (px[:, 0] <= box.x1) & (px[:, 1] >= box.y0) & (px[:, 1] <= box.y1))
            if inside.any():
                found.append(f"the legend at {box.bounds} covers {int(inside.sum())} points of {label}")
    return found
