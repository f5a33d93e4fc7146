"""Non-finite input values, per channel (the host side of the NaN policy, docs/robustness.md).

The stages take a *pixel* as one sample: a sample with any non-finite channel is unusable as a
whole (stage 2b's usability test), and a pixel with no usable sample in any frame of its window
comes out 0. So a pixel such as (1.0, NaN, 1.0) in every frame of a static shot would lose its
finite channels and turn black. Validity per channel is known here, on the host, before upload:

* every NaN, +Inf or -Inf value of a channel being denoised is replaced, in its own frame, by the
  mean of the *finite* values of the same channel in the smallest square around it (3x3, 5x5,
  then 7x7) that holds one; the pixel then stays a sample, its finite channels denoised as usual
  and the filled channel denoised from its neighbourhood;
* a value with no finite neighbour within ``MAX_RADIUS`` pixels stays non-finite: its pixel is a
  missing sample for the stages (rebuilt from the other frames' samples; 0 where no frame of the
  window has one, which the log says);
* channels not denoised (alpha, ids, data passes) are copied as read, non-finite or not.

Every frame's counts (NaN, +Inf, -Inf, filled, left) are logged by the pipeline.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_RADIUS = 3


@dataclass
class Report:
    nan: int = 0
    posinf: int = 0
    neginf: int = 0
    filled: int = 0
    left: int = 0               # no finite neighbour within MAX_RADIUS: a missing sample
    channels: tuple = ()        # indices of the channels that had a non-finite value

    @property
    def total(self) -> int:
        return self.nan + self.posinf + self.neginf


def fill_nonfinite(values: np.ndarray, max_radius: int = MAX_RADIUS) -> tuple[np.ndarray, Report]:
    """``values`` (C, H, W) with every non-finite value replaced as the module says (a new
    array when something changed, else ``values`` itself), and what was found."""
    v = np.asarray(values)
    finite = np.isfinite(v)
    report = Report()
    if finite.all():
        return v, report
    report.nan = int(np.isnan(v).sum())
    report.posinf = int(np.isposinf(v).sum())
    report.neginf = int(np.isneginf(v).sum())
    out = np.array(v, dtype=np.float32, copy=True)
    _, h, w = v.shape
    chans = []
    for c in range(v.shape[0]):
        ys, xs = np.nonzero(~finite[c])
        if ys.size == 0:
            continue
        chans.append(c)
        todo = np.ones(ys.size, bool)
        plane, ok = v[c].astype(np.float64), finite[c]
        for r in range(1, max_radius + 1):
            total = np.zeros(ys.size)
            count = np.zeros(ys.size)
            for dy in range(-r, r + 1):
                for dx in range(-r, r + 1):
                    yy, xx = ys + dy, xs + dx
                    inside = (yy >= 0) & (yy < h) & (xx >= 0) & (xx < w)
                    yc, xc = np.clip(yy, 0, h - 1), np.clip(xx, 0, w - 1)
                    use = inside & ok[yc, xc]
                    total += np.where(use, plane[yc, xc], 0.0)
                    count += use
            now = todo & (count > 0)
            out[c, ys[now], xs[now]] = (total[now] / count[now]).astype(np.float32)
            todo &= ~now
            if not todo.any():
                break
        report.filled += int((~todo).sum())
        report.left += int(todo.sum())
    report.channels = tuple(chans)
    return out, report


def describe(report: Report, channel_names: list[str]) -> str:
    """One log line's worth: counts by kind, the channels, what was done."""
    kinds = ", ".join(f"{n} {k}" for n, k in ((report.nan, "NaN"), (report.posinf, "+Inf"),
                                              (report.neginf, "-Inf")) if n)
    names = ", ".join(channel_names[c] for c in report.channels)
    text = (f"{report.total} non-finite input value(s) ({kinds}) in channel(s) {names}: "
            f"{report.filled} filled from the finite neighbours of their channel, the pixels' "
            "other channels kept as samples")
    if report.left:
        text += (f"; {report.left} with no finite neighbour within {MAX_RADIUS} px left as "
                 "missing samples (rebuilt from the other frames; 0 where no frame has one)")
    return text
