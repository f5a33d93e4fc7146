"""Stage 3 on the device: median-weighted Gaussian blend and the statistics stage 4 needs.

Rules and width options: quieten.reference.temporal_blend (the float64 reference this kernel is
tested against). Device layout: samples (S, C, H, W) float32, valid (S, H, W) uint8, blend
(C, H, W) float32, stats one (5, C, H, W) float32 buffer with planes STAT_FIELDS
(count, mean, var, min, max).
"""
from __future__ import annotations

import numpy as np
import pyopencl as cl

from quieten.reference.temporal_blend import (DEFAULT_SCALE, DEFAULT_WIDTH, STAT_FIELDS,
                                              WIDTH_RULES, Stats)

_WIDTH_CODE = {"mad": 0, "std": 1, "mad_std": 2}


def stats_from_array(a: np.ndarray) -> Stats:
    """(5, C, H, W) -> Stats of views."""
    return Stats(*(a[i] for i in range(len(STAT_FIELDS))))


def stats_to_array(stats) -> np.ndarray:
    """Stats (or a (5, C, H, W) array) -> contiguous (5, C, H, W) float32."""
    if isinstance(stats, np.ndarray) and stats.ndim == 4:
        return np.ascontiguousarray(stats, np.float32)
    return np.ascontiguousarray(np.stack([np.asarray(f, np.float32) for f in stats]))


class TemporalBlend:
    """``TemporalBlend(device, stats_mode='normal', width=..., width_scale=..., time_sigma=None,
    vector_width=16)``.

    ``vector_width`` (1, 2, 4, 8 or 16): in normal mode each work-item of kernel
    temporal_blend_vec blends that many x-adjacent pixels of one channel as floatN lanes, the
    scalar kernel's operations per lane (tests/test_temporal_blend.py holds both to the reference
    and to each other); 1 selects the scalar kernel, which reference mode always uses.
    """

    def __init__(self, device, stats_mode: str = "normal", width: str = DEFAULT_WIDTH,
                 width_scale: float = DEFAULT_SCALE, time_sigma: float | None = None,
                 vector_width: int = 16):
        if stats_mode not in ("normal", "reference"):
            raise ValueError(f"stats_mode must be 'normal' or 'reference', not {stats_mode!r}")
        if width not in WIDTH_RULES:
            raise ValueError(f"width must be one of {WIDTH_RULES}, not {width!r}")
        if int(vector_width) not in (1, 2, 4, 8, 16):
            raise ValueError(f"vector_width must be 1, 2, 4, 8 or 16, not {vector_width}")
        # reference mode keeps the scalar kernel (the Goddard match)
        self.vector_width = 1 if stats_mode == "reference" else int(vector_width)
        self.device = device
        self.stats_mode = stats_mode
        self.width = width
        self.width_scale = float(width_scale)
        self.time_sigma = float(time_sigma) if time_sigma else 0.0  # <= 0: no time falloff
        self._dummy = device.empty(4)

    def _kernel(self, S: int, weighted: bool = False):
        defines = {"NS": int(S), "REFERENCE": int(self.stats_mode == "reference"),
                   "WIDTH_RULE": _WIDTH_CODE[self.width], "WEIGHTED": int(weighted)}
        if self.vector_width > 1:
            defines["VW"] = self.vector_width
            return cl.Kernel(self.device.program("temporal_blend.cl", defines), "temporal_blend_vec")
        return cl.Kernel(self.device.program("temporal_blend.cl", defines), "temporal_blend")

    def enqueue(self, samples: cl.Buffer, valid: cl.Buffer, blend: cl.Buffer, stats: cl.Buffer,
                shape: tuple[int, int, int, int], wait_for=None, *, weights=None, centre=None,
                noise_var=None) -> cl.Event:
        """Launch on buffers; ``shape`` = (S, C, H, W). ``stats`` holds 5 * C * H * W floats.

        With ``weights`` (S,H,W), ``centre`` (C,H,W) and ``noise_var`` (C,H,W) from
        quieten.stages.sample_weights (normal mode only), the blend follows
        quieten.reference.temporal_blend.temporal_blend_weighted and rewrites ``valid`` to the
        accepted mask and the centre slot of ``samples`` to the repaired centre.
        """
        S, C, H, W = (int(v) for v in shape)
        weighted = weights is not None
        if weighted and self.stats_mode == "reference":
            raise ValueError("weighted blending is the normal mode's; reference mode has no weights")
        k = self._kernel(S, weighted)
        d = self._dummy
        k.set_args(samples, valid, blend, stats, np.int32(C), np.int32(H), np.int32(W),
                   np.float32(self.width_scale), np.float32(self.time_sigma),
                   weights if weighted else d, centre if weighted else d,
                   noise_var if weighted else d)
        vw = self.vector_width  # vw = 1: the scalar kernel, same launch rule (quieten.device)
        glob, local = self.device.lanes_ndrange(W, vw, H, C)
        return cl.enqueue_nd_range_kernel(self.device.queue, k, glob, local, wait_for=wait_for)

    def run_weighted(self, samples, weights, centre, noise_var):
        """numpy in/out for tests: -> (blend, Stats, accept (S,H,W) uint8, samples (S,C,H,W))."""
        x = np.ascontiguousarray(samples, np.float32)
        S, C, H, W = x.shape
        d = self.device
        bx = d.to_device(x)
        bm = d.to_device(np.zeros((S, H, W), np.uint8))
        bb, bs = d.empty(4 * C * H * W), d.empty(4 * 5 * C * H * W)
        bw = d.to_device(np.ascontiguousarray(weights, np.float32))
        bc = d.to_device(np.ascontiguousarray(centre, np.float32))
        bn = d.to_device(np.ascontiguousarray(noise_var, np.float32))
        if C * H * W:
            self.enqueue(bx, bm, bb, bs, x.shape, weights=bw, centre=bc, noise_var=bn)
        return (d.read(bb, (C, H, W)), stats_from_array(d.read(bs, (5, C, H, W))),
                d.read(bm, (S, H, W), np.uint8), d.read(bx, (S, C, H, W)))

    def run(self, samples: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, Stats]:
        """numpy in, numpy out: -> (blend (C, H, W) float32, Stats of (C, H, W) float32)."""
        x = np.ascontiguousarray(samples, np.float32)
        m = np.ascontiguousarray(valid, np.uint8)
        S, C, H, W = x.shape
        if m.shape != (S, H, W):
            raise ValueError(f"valid must be {(S, H, W)}, not {m.shape}")
        d = self.device
        bx, bm = d.to_device(x), d.to_device(m)
        bb, bs = d.empty(4 * C * H * W), d.empty(4 * 5 * C * H * W)
        if C * H * W:
            self.enqueue(bx, bm, bb, bs, x.shape)
        blend = d.read(bb, (C, H, W))
        stats = d.read(bs, (5, C, H, W))
        return blend, stats_from_array(stats)
