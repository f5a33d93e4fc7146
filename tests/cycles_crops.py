"""Crops of the Blender Cycles shots in ../shared for tests that run whole shots: small frames
with every part and channel of a real render and Blender's header attributes."""
import numpy as np
import OpenEXR

from quieten.frames import FramePattern


def crop_shot(src_pattern, dst_pattern, frames, x0, y0, w, h, widen_half=False):
    """Copy ``frames`` of a multi-part shot cropped to (x0, y0, w, h). ``widen_half``: half
    channels are written as float (exact), for tests that bound float32 rounding, which
    half's 2^-11 would swamp; otherwise each channel keeps its pixel type."""
    src, dst = FramePattern(src_pattern), FramePattern(dst_pattern)
    dst.directory.mkdir(parents=True, exist_ok=True)
    for f in frames:
        fin = OpenEXR.File(str(src.path(f)), separate_channels=True)
        parts = []
        for p in fin.parts:
            hdr = {k: v for k, v in p.header.items() if k not in ("channels", "chunkCount")}
            (dx0, dy0), _ = p.header["dataWindow"]
            box = (np.array([x0, y0], np.int32), np.array([x0 + w - 1, y0 + h - 1], np.int32))
            hdr["dataWindow"] = hdr["displayWindow"] = box
            chans = {}
            for n, c in p.channels.items():
                widen = widen_half and c.pixels.dtype == np.float16
                chans[n] = np.ascontiguousarray(
                    c.pixels[y0 - dy0:y0 - dy0 + h, x0 - dx0:x0 - dx0 + w],
                    np.float32 if widen else None)
            parts.append(OpenEXR.Part(hdr, chans, p.name()))
        OpenEXR.File(parts).write(str(dst.path(f)))
