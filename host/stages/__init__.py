"""The device side of each stage: its program, its launches and what it asks of a band.

Each stage class declares ``needs(plan, p, motion_y) -> Needs``: the device bytes per pixel of
the work buffers it owns and the rows of halo a band must carry for its rows to come out as in
a whole frame. The pipeline's memory plan and band halo are sums over the stages of a shot.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Needs:
    bytes_per_pixel: int = 0
    halo_rows: int = 0


def motion_rows(plan, motion_y: float) -> int:
    """Rows one motion step may cross (0 when the shot is not traced)."""
    return int(math.ceil(motion_y)) if plan.trace else 0
