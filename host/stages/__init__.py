"""The device side of each stage: its program, its launches and what it asks of a band.

Each stage class declares ``needs(plan, p, motion_y) -> Needs``: the device bytes per pixel of
the work buffers it owns and the rows of halo a band must carry for its rows to come out as in
a whole frame. The pipeline's memory plan and band halo are sums over the stages of a shot.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Needs:
    bytes_per_pixel: int = 0
    halo_rows: int = 0


# Rows per launch strip on CPU devices of a stage whose passes hand each other whole planes
# (stage 4's distances and sums, when run as passes: tiles=False; CPU devices tile by default):
# a strip's planes are still in the cores' caches when the next pass reads them (git show
# 5dd71a4:docs/benchmarks.md, "Launch strips": best on the AVX-512 machine's 2 MiB L2, slower than one strip
# on the AVX2 one's 512 KiB). Strips are not the pipeline's bands (quieten.shot.window.
# denoise_in_bands, for memory): they need no halo of their own.
CPU_STRIP_ROWS = 128


def check_strip_rows(rows):
    """A stage's ``strip_rows`` argument: an integer >= 1, or None for the device's choice."""
    if rows is not None and not (isinstance(rows, int) and not isinstance(rows, bool)
                                 and rows >= 1):
        raise ValueError(f"strip_rows must be an integer >= 1 or None, not {rows!r}")
    return rows


def row_strips(device, H: int, rows: int | None = None) -> list[tuple[int, int]]:
    """The (first, end) rows of a stage's launch strips: ``rows`` rows each (None:
    CPU_STRIP_ROWS on CPU devices); GPU-type devices, whose grids are padded to whole groups of
    rows (quieten.device.Device.lanes_rows), take the frame as one strip."""
    gpu = device.shape.group is not None
    if rows is None:
        rows = H if gpu else CPU_STRIP_ROWS
    if gpu and rows < H:
        raise ValueError("launch strips need a CPU device (exact row counts per launch)")
    rows = max(1, int(rows))
    return [(y0, min(H, y0 + rows)) for y0 in range(0, H, rows)]


def motion_rows(plan, motion_y: float) -> int:
    """Rows one motion step may cross (0 when the shot is not traced)."""
    return int(math.ceil(motion_y)) if plan.trace else 0


class GuideArguments:
    """Stage 4's guide arguments (both filters): the guide ring and its bandwidths, or a
    placeholder buffer when there are none (an NG=0 program never reads it, but OpenCL wants a
    buffer). The bandwidths change per frame (quieten.guides.window_scales): the last set is kept
    on the device and uploaded again only when it changes."""

    def __init__(self, device):
        self.device = device
        self._dummy = None
        self._key, self._scale = None, None

    def __call__(self, guides, guide_scale):
        """(NG, guide buffer, scale buffer) for one launch."""
        NG = 0 if guides is None or guide_scale is None else int(np.size(guide_scale))
        if NG:
            key = np.asarray(guide_scale, np.float32).tobytes()
            if key != self._key:
                self._scale = self.device.to_device(np.frombuffer(key, np.float32).copy())
                self._key = key
            return NG, guides, self._scale
        if self._dummy is None:
            self._dummy = self.device.to_device(np.zeros(1, np.float32))
        return 0, self._dummy, self._dummy
