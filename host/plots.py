"""Small matplotlib helpers shared by ``quieten report`` and scripts/frontier.py, so that every
figure the project draws is readable at a glance: log axes labelled with plain numbers at a few
ticks, point labels placed where they overlap neither each other nor a marker, and a check that
finds overlapping text (used by the tests).

matplotlib is an optional dependency (``pip install 'quieten[report]'``); :func:`pyplot` gives a
clear error when it is missing.
"""
from __future__ import annotations

import math

from quieten.errors import BadInputError

MISSING = "this needs matplotlib: pip install 'quieten[report]' (or pip install matplotlib)"


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend; ``BadInputError`` (exit 2) if
    matplotlib is not installed."""
    try:
        import matplotlib
    except ImportError:
        raise BadInputError(MISSING) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _plain(value: float) -> str:
    """0.002 -> '0.002', 3e-05 -> '3e-05', 20 -> '20': short, no mathtext."""
    return f"{value:.3g}"


def readable_log_axis(ax, which: str = "y", fontsize: float = 7) -> None:
    """Log scale on ``which`` ('x' or 'y') with labels a reader can take in at once: at decades
    when the data span 1.5 decades or more, at 1-2-5 steps below that (plain numbers, same font
    size as the other tick labels); unlabelled minor ticks at 2..9."""
    from matplotlib import ticker
    axis = ax.xaxis if which == "x" else ax.yaxis
    (ax.set_xscale if which == "x" else ax.set_yscale)("log")
    lo, hi = (ax.get_xlim() if which == "x" else ax.get_ylim())
    span = math.log10(hi / lo) if lo > 0 and hi > lo else 0.0
    if span >= 4.5:
        subs = None  # matplotlib thins decade labels itself
    elif span >= 1.5:
        subs = (1.0,)
    elif span >= 0.6:
        subs = (1.0, 2.0, 5.0)
    else:
        subs = (1.0, 1.5, 2.0, 3.0, 5.0, 7.0)
    axis.set_major_locator(ticker.LogLocator(base=10, subs=subs, numticks=12) if subs
                           else ticker.LogLocator(base=10, numticks=6))
    axis.set_major_formatter(ticker.FuncFormatter(lambda v, _: _plain(v)))
    axis.set_minor_locator(ticker.LogLocator(base=10, subs=tuple(range(2, 10)), numticks=12))
    axis.set_minor_formatter(ticker.NullFormatter())
    ax.tick_params(axis=which, which="both", labelsize=fontsize)


# Offsets (points) tried in turn for a point label: beside the marker first, then further out
# (with a thin leader line).
_OFFSETS = [(4, 3), (4, -9), (-4, 3), (-4, -9), (0, 8), (0, -14),
            (10, 12), (10, -18), (-10, 12), (-10, -18), (18, 2), (-18, 2),
            (14, 22), (14, -28), (-14, 22), (-14, -28), (26, 12), (26, -18), (-26, 12),
            (-26, -18), (0, 30), (0, -36), (34, 2), (-34, 2)]


def place_labels(ax, xs, ys, labels, fontsize: float = 6, marker_px: float = 5.0) -> list:
    """Annotate points (data coordinates) so that no label overlaps another label, a marker of
    these points or the axes' edge, trying the offsets of ``_OFFSETS`` in turn (the first free
    one wins; a label set off further gets a leader line). Returns the text artists."""
    from matplotlib.transforms import Bbox
    fig = ax.figure
    renderer = fig.canvas.get_renderer()
    pts = [ax.transData.transform((x, y)) for x, y in zip(xs, ys)]
    r = marker_px * fig.dpi / 72.0
    taken = [Bbox.from_extents(px - r, py - r, px + r, py + r) for px, py in pts]
    frame = ax.get_window_extent(renderer)
    texts = []
    for (x, y), label in zip(zip(xs, ys), labels):
        best = None
        for k, (dx, dy) in enumerate(_OFFSETS):
            ha = "left" if dx > 0 else ("right" if dx < 0 else "center")
            t = ax.annotate(label, (x, y), xytext=(dx, dy), textcoords="offset points",
                            fontsize=fontsize, ha=ha, va="bottom", zorder=4)
            box = t.get_window_extent(renderer).expanded(1.04, 1.1)
            hits = sum(box.overlaps(b) for b in taken)
            inside = (box.x0 >= frame.x0 and box.x1 <= frame.x1 and box.y0 >= frame.y0
                      and box.y1 <= frame.y1)
            score = hits + (0 if inside else 0.5)
            if best is None or score < best[0]:
                if best is not None:
                    best[1].remove()
                best = (score, t, box, k)
            else:
                t.remove()
            if score == 0:
                break
        _, t, box, k = best
        if k >= 6:  # set off from its marker: a leader line says whose label it is
            t.remove()
            dx, dy = _OFFSETS[k]
            t = ax.annotate(label, (x, y), xytext=(dx, dy), textcoords="offset points",
                            fontsize=fontsize, ha="left" if dx > 0 else ("right" if dx < 0 else "center"),
                            va="bottom", zorder=4,
                            arrowprops=dict(arrowstyle="-", lw=0.4, color="0.4", shrinkA=0,
                                            shrinkB=2))
        taken.append(box)
        texts.append(t)
    return texts


def overlapping_texts(fig) -> list[tuple[str, str]]:
    """Pairs of visible, non-empty text artists of ``fig`` whose boxes overlap (tick labels,
    axis labels, titles, annotations, legends), after a draw. Empty when the figure is clean."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    tick_labels, drawn = set(), []
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            for tick in axis.get_major_ticks() + axis.get_minor_ticks():
                tick_labels.update((tick.label1, tick.label2))
            if ax.get_visible() and axis.get_visible():
                for tick in axis._update_ticks():  # the ticks inside the view: those drawn
                    drawn += [lab for lab in (tick.label1, tick.label2) if lab.get_visible()]
    others = [t for t in fig.findobj(lambda a: isinstance(a, Text)) if t not in tick_labels]
    boxes = []
    for t in drawn + others:
        text = t.get_text()
        if not text.strip() or not t.get_visible():
            continue
        if t.axes is not None and not t.axes.get_visible():
            continue
        box = t.get_window_extent(renderer)
        if box.width <= 0 or box.height <= 0:
            continue
        boxes.append((text, box))
    out = []
    for i in range(len(boxes)):
        for j in range(i + 1, len(boxes)):
            a, b = boxes[i][1], boxes[j][1]
            # overlap of more than a pixel each way (touching boxes are fine)
            if min(a.x1, b.x1) - max(a.x0, b.x0) > 1 and min(a.y1, b.y1) - max(a.y0, b.y0) > 1:
                out.append((boxes[i][0], boxes[j][0]))
    return out
