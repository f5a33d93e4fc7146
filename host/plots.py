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


# Label sets tried in turn on a log axis (multiples of each decade): the first that puts at
# least three labels in view wins, and decades are thinned when there are more than eight.
_LOG_LABEL_SUBS = ((1.0,), (1.0, 2.0, 5.0), (1.0, 1.5, 2.0, 3.0, 5.0, 7.0),
                   (1.0, 1.2, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0))


def _log_label_ticks(vmin: float, vmax: float) -> list[float]:
    if not (vmin > 0 and vmax > vmin and math.isfinite(vmin) and math.isfinite(vmax)):
        return []
    lo, hi = math.floor(math.log10(vmin)), math.ceil(math.log10(vmax))
    eps = 1e-9 * (vmax - vmin)
    for subs in _LOG_LABEL_SUBS:
        ticks = [m * 10.0 ** k for k in range(lo - 1, hi + 1) for m in subs]
        ticks = [t for t in ticks if vmin - eps <= t <= vmax + eps]
        if len(ticks) >= 3:
            break
    if len(ticks) > 8:  # many decades: every n-th decade
        n = math.ceil(len(ticks) / 8)
        ticks = [t for t in ticks if round(math.log10(t)) % n == 0]
    return ticks


def readable_log_axis(ax, which: str = "y", fontsize: float = 7) -> None:
    """Log scale on ``which`` ('x' or 'y') with labels a reader can take in at once: three to
    eight plain numbers (decades, else 1-2-5 steps, else finer), chosen from the limits at draw
    time, in the same font size as the other tick labels; unlabelled minor ticks at 2..9."""
    from matplotlib import ticker

    class _Labels(ticker.Locator):
        def __call__(self):
            return self.tick_values(*self.axis.get_view_interval())

        def tick_values(self, vmin, vmax):
            return _log_label_ticks(min(vmin, vmax), max(vmin, vmax))

    axis = ax.xaxis if which == "x" else ax.yaxis
    (ax.set_xscale if which == "x" else ax.set_yscale)("log")
    axis.set_major_locator(_Labels())
    axis.set_major_formatter(ticker.FuncFormatter(lambda v, _: _plain(v)))
    axis.set_minor_locator(ticker.LogLocator(base=10, subs=tuple(range(2, 10)), numticks=30))
    axis.set_minor_formatter(ticker.NullFormatter())
    ax.tick_params(axis=which, which="both", labelsize=fontsize)


# Offsets (points) tried in turn for a point label: beside the marker first, then further out
# (with a thin leader line).
_OFFSETS = [(4, 3), (4, -9), (-4, 3), (-4, -9), (0, 8), (0, -14),
            (10, 12), (10, -18), (-10, 12), (-10, -18), (18, 2), (-18, 2),
            (14, 22), (14, -28), (-14, 22), (-14, -28), (26, 12), (26, -18), (-26, 12),
            (-26, -18), (0, 30), (0, -36), (34, 2), (-34, 2)]


def place_labels(ax, xs, ys, labels, fontsize: float = 6, marker_px: float = 5.0,
                 avoid=()) -> list:
    """Annotate points (data coordinates) so that no label overlaps another label, a marker of
    these points (or of the (x, y) points in ``avoid``) or the axes' edge, trying the offsets of
    ``_OFFSETS`` in turn (the first free one wins; a label set off further gets a leader line).
    Returns the text artists."""
    from matplotlib.transforms import Bbox
    fig = ax.figure
    renderer = fig.canvas.get_renderer()
    pts = [ax.transData.transform((x, y)) for x, y in zip(xs, ys)]
    r = marker_px * fig.dpi / 72.0
    pts += [ax.transData.transform(p) for p in avoid]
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
    from matplotlib.text import Text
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
        box = Text.get_window_extent(t, renderer)  # the text, not an annotation's arrow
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
