"""Stage 3 on the device: median-weighted Gaussian blend and the statistics stage 4 needs.

Rules and width options: quieten.reference.temporal_blend (the float64 reference this kernel is
tested against). Device layout: samples (S, C, H, W) float32, valid (S, H, W) uint8, blend
(C, H, W) float32, stats one (5, C, H, W) float32 buffer with planes STAT_FIELDS
(count, mean, var, min, max).
"""
from __future__ import annotations

import numpy as np
import pyopencl as cl

from quieten.method import DEFAULT_SCALE, DEFAULT_WIDTH, STAT_FIELDS, WIDTH_RULES, Stats
from quieten.stages import Needs

_WIDTH_CODE = {"mad": 0, "std": 1, "mad_std": 2}


def check_aov_map(aov_map, C: int) -> tuple[int, ...]:
    """The light AOVs' channel map as a tuple: each entry the index of a weighting channel
    (the first C - len(aov_map) channels); ValueError otherwise."""
    m = tuple(int(v) for v in (aov_map or ()))
    cw = C - len(m)
    if m and (cw < 1 or any(not 0 <= v < cw for v in m)):
        raise ValueError(f"aov_map {m} does not map into the {cw} weighting channel(s) of {C}")
    return m


def stats_from_array(a: np.ndarray) -> Stats:
    """(5, C, H, W) -> Stats of views."""
    return Stats(*(a[i] for i in range(len(STAT_FIELDS))))


def stats_to_array(stats) -> np.ndarray:
    """Stats (or a (5, C, H, W) array) -> contiguous (5, C, H, W) float32."""
    if isinstance(stats, np.ndarray) and stats.ndim == 4:
        return np.ascontiguousarray(stats, np.float32)
    return np.ascontiguousarray(np.stack([np.asarray(f, np.float32) for f in stats]))


class TemporalBlend:
    """``TemporalBlend(device, rules='normal', width=..., width_scale=..., time_sigma=None,
    vector_width=16)``.

    ``vector_width`` (1, 2, 4, 8 or 16): in normal mode each work-item of kernel
    temporal_blend blends that many x-adjacent pixels of one channel as lanes (-DVW): one kernel
    body for every width, 1 building it as a scalar kernel (kernels/lanes.h;
    tests/test_temporal_blend.py holds the widths to the reference and to each other). Reference
    mode (the author's rules) builds its own scalar kernel, and its vector_width is 1.
    """

    def __init__(self, device, rules: str = "normal", width: str = DEFAULT_WIDTH,
                 width_scale: float = DEFAULT_SCALE, time_sigma: float | None = None,
                 vector_width: int = 16):
        if rules not in ("normal", "goddard"):
            raise ValueError(f"rules must be 'normal' or 'goddard', not {rules!r}")
        if width not in WIDTH_RULES:
            raise ValueError(f"width must be one of {WIDTH_RULES}, not {width!r}")
        if int(vector_width) not in (1, 2, 4, 8, 16):
            raise ValueError(f"vector_width must be 1, 2, 4, 8 or 16, not {vector_width}")
        # the Goddard rules keep the scalar kernel (the Goddard match)
        self.vector_width = 1 if rules == "goddard" else int(vector_width)
        self.device = device
        self.rules = rules
        self.width = width
        self.width_scale = float(width_scale)
        self.time_sigma = float(time_sigma) if time_sigma else 0.0  # <= 0: no time falloff
        self._dummy = device.empty(4)

    def _kernel(self, S: int, weighted: bool = False, aov_map=(), aov_stats: bool = False):
        defines = {"NS": int(S), "GODDARD": int(self.rules == "goddard"),
                   "WIDTH_RULE": _WIDTH_CODE[self.width], "WEIGHTED": int(weighted)}
        if self.rules == "normal":
            defines["VW"] = self.vector_width
        if aov_map:  # light AOVs (kernels/temporal_blend.cl: NA, AMAP); none: today's build
            defines["NA"] = len(aov_map)
            defines["AMAP"] = ",".join(str(int(m)) for m in aov_map)
            if aov_stats:  # the AOVs' own count and var, for stage 4's joint distance
                defines["AOV_STATS"] = 1
        prog = self.device.program("temporal_blend.cl", defines)
        return self.device.kernel(prog, "temporal_blend")

    @staticmethod
    def needs(plan, p, motion_y: float = 0.0) -> Needs:
        """The blend (C float32) and its five statistics planes; per pixel, no halo."""
        return Needs(len(p.channels) * 4 * (1 + len(STAT_FIELDS)))

    def enqueue(self, samples: cl.Buffer, valid: cl.Buffer, blend: cl.Buffer, stats: cl.Buffer,
                shape: tuple[int, int, int, int], wait_for=None, *, weights=None, centre=None,
                noise_var=None, aov_map=(), aov_stats: bool = False) -> cl.Event:
        """Launch on buffers; ``shape`` = (S, C, H, W). ``stats`` holds 5 * C * H * W floats.

        With ``weights`` (S,H,W), ``centre`` (C,H,W) and ``noise_var`` (C,H,W) from
        quieten.stages.acceptance (normal mode only), the blend follows
        quieten.reference.temporal_blend.temporal_blend_weighted and rewrites ``valid`` to the
        accepted mask and the centre slot of ``samples`` to the repaired centre.

        ``aov_map`` (light AOVs, normal mode only): for each of the last ``len(aov_map)`` of the
        C channels, the weighting channel (one of the first C - len(aov_map)) whose weights it
        takes (quieten.reference.temporal_blend.apply_to_aovs); ``aov_stats``: their own count
        and var planes written too (stage 4's joint distance).
        """
        S, C, H, W = (int(v) for v in shape)
        weighted = weights is not None
        if weighted and self.rules == "goddard":
            raise ValueError("weighted blending is the normal mode's; the Goddard rules have no weights")
        aov_map = check_aov_map(aov_map, C)
        if aov_map and self.rules == "goddard":
            raise ValueError("light AOVs are the normal mode's; the Goddard rules have none")
        k = self._kernel(S, weighted, aov_map, aov_stats)
        d = self._dummy
        k.set_args(samples, valid, blend, stats, np.int32(C), np.int32(H), np.int32(W),
                   np.float32(self.width_scale), np.float32(self.time_sigma),
                   weights if weighted else d, centre if weighted else d,
                   noise_var if weighted else d)
        if self.rules == "goddard":
            return cl.enqueue_nd_range_kernel(self.device.queue, k,
                                              *self.device.items_ndrange(W, H, C),
                                              wait_for=wait_for)
        glob, local = self.device.lanes_ndrange(W, self.vector_width, H, C - len(aov_map))
        return cl.enqueue_nd_range_kernel(self.device.queue, k, glob, local, wait_for=wait_for)

    def run_weighted(self, samples, weights, centre, noise_var, aov_map=(), aov_stats=False):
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
            self.enqueue(bx, bm, bb, bs, x.shape, weights=bw, centre=bc, noise_var=bn,
                         aov_map=aov_map, aov_stats=aov_stats)
        return (d.read(bb, (C, H, W)), stats_from_array(d.read(bs, (5, C, H, W))),
                d.read(bm, (S, H, W), np.uint8), d.read(bx, (S, C, H, W)))

    def run(self, samples: np.ndarray, valid: np.ndarray, aov_map=(),
            aov_stats: bool = False) -> tuple[np.ndarray, Stats]:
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
            self.enqueue(bx, bm, bb, bs, x.shape, aov_map=aov_map, aov_stats=aov_stats)
        blend = d.read(bb, (C, H, W))
        stats = d.read(bs, (5, C, H, W))
        return blend, stats_from_array(stats)
