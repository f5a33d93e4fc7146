"""Provenance in each output's header (docs/farm.md, Provenance): the ``quieten`` attribute
(quieten.exr: the version and the settings record) and ``quieten.inputs``, the input files of
the frame's own window (frame, file name, bytes). Only facts of the frame's window: any
chunking, resume or retry writes the same bytes (the farm contract); no time, host or path
prefix. The input's colour attributes (``chromaticities``, ``colorInteropID``) are kept as read:
the pixels stay in the input's colour space.
"""
from __future__ import annotations

import json

from quieten.errors import BadInputError
from quieten.frames import FramePattern

INPUTS_ATTRIBUTE = "quieten.inputs"


def input_sizes(inp: FramePattern, frames: list[int]) -> dict[int, int]:
    """Each input frame's size in bytes, taken before the run writes anything (with
    --overwrite-input a later look would see an output)."""
    sizes = {}
    for g in frames:
        try:
            sizes[g] = inp.path(g).stat().st_size
        except OSError as exc:
            raise BadInputError(f"{inp.path(g)}: cannot read ({exc.strerror or exc})") from None
    return sizes


def inputs_attribute(inp: FramePattern, window: list[int], sizes: dict[int, int]) -> str:
    """``quieten.inputs``: compact JSON, one entry per frame of the window, in frame order."""
    return json.dumps([{"frame": g, "file": inp.path(g).name, "bytes": sizes[g]}
                       for g in sorted(window)], separators=(",", ":"))
